"""The analysis for machines of n = 1, 2 and 6 axes (random well-conditioned dense maps,
unequal axes and gains), against independent references:

- the loop without estimator on an exact model: poles and frequency response (the exported
  model, `LinearModel.to_control`, evaluated by python-control) against the per-coordinate
  closed form of `fsmc.analysis.compare.eq7_sampled_model`, and its margins against
  python-control's `stability_margins` of the closed form;
- a coupled loop (DOB, true masses off the nominal ones, viscous friction, a gravity load):
  the frequency response against the steady-state response of `fsmc.simulate` to sinusoidal
  axis disturbances (least squares, 1e-6);
- names, size checks, the figures (n = 1 and 6) and the analyze job (n = 2).

One compiled linearisation per n and controller (the module's fixtures are shared).
"""

from __future__ import annotations

import json
import types

import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an
from fsmc.app import analyze

DT = 1e-4
NS = (1, 2, 6)
T_SETTLE, T_FIT = 0.12, 0.08  # s; the slowest pole is checked to have decayed by e^-18
AMPLITUDE = 1e-3  # N: the smooth saturation (limit 200 N) is linear to ~1e-11 here


def machine(n: int):
    """A random machine of n axes: a dense map with singular values in [1, 2] (condition
    number <= 2), masses 1 .. 3 kg, unequal gains per coordinate."""
    rng = np.random.default_rng(10 + n)
    u, _ = np.linalg.qr(rng.normal(size=(n, n)))
    v, _ = np.linalg.qr(rng.normal(size=(n, n)))
    J = u @ np.diag(rng.uniform(1.0, 2.0, n)) @ v.T
    mass = rng.uniform(1.0, 3.0, n)
    gains = fsmc.Gains.create(n, C=rng.uniform(300.0, 500.0, n), D=rng.uniform(400.0, 700.0, n),
                              g=rng.uniform(800.0, 2000.0, n))
    return J, mass, gains, rng


@pytest.fixture(scope="module")
def exact():
    """Per n: (the linearised loop without estimator on an exact plant, its closed form)."""
    out = {}
    for n in NS:
        J, mass, gains, _ = machine(n)
        plant = fsmc.Plant.create(mass=mass, force_limit=200.0)  # mass_nominal = mass
        ctrl = fsmc.Controller(estimator="none", ideal_sensor=True,
                               function_map=fsmc.FunctionMap.linear(J))
        lin = an.linearize(plant, gains, ctrl)
        out[n] = lin, an.compare.eq7_sampled_model(gains, DT, lin.coordinates), (plant, gains, ctrl)
    return out


@pytest.mark.parametrize("n", NS)
def test_no_estimator_loop_is_the_closed_form_per_coordinate(exact, n):
    control = pytest.importorskip("control")
    lin, ref, _ = exact[n]
    assert lin.coordinates == tuple(f"phi{i + 1}" for i in range(n))
    assert lin.axes == tuple(str(i) for i in range(n)) and lin.n_axes == n
    assert lin.n_states == 2 * n and len(lin.names("f_dis")) == n
    # poles: the closed form's, every coordinate with its own gains
    p = an.poles(lin)
    assert not np.any(np.asarray(p.delay))
    expected = np.sort_complex(np.log(np.linalg.eigvals(np.asarray(ref.A)).astype(complex)) / DT)
    np.testing.assert_allclose(np.sort_complex(np.asarray(p.s)), expected, rtol=1e-9)
    # the exported model and the closed form, both evaluated by python-control: d_phi to
    # error and u, the full (2n, n) matrix (the coordinates decouple: zero off the diagonal)
    f = np.array([0.3, 7.0, 60.0, 450.0, 3100.0])
    w = 2 * np.pi * f
    sys_ = lin.to_control()
    rows = [lin.output_index(k) for k in ref.outputs]
    cols = [lin.input_index(k) for k in ref.inputs]
    ours = sys_.frequency_response(w).complex[np.ix_(rows, cols)]  # (2n, n, n_f)
    theirs = control.ss(*(np.asarray(x) for x in (ref.A, ref.B, ref.C, ref.D)), DT
                        ).frequency_response(w).complex
    scale = np.max(np.abs(theirs), axis=(1, 2), keepdims=True)  # per output
    np.testing.assert_array_less(np.abs(ours - theirs) / scale, 1e-9)
    # fsmc's own frequency response of the same transfers
    h = np.moveaxis(np.asarray(an.frequency_response(lin, f, inputs=ref.inputs,
                                                     outputs=ref.outputs)), 0, -1)
    np.testing.assert_array_less(np.abs(h - theirs) / scale, 1e-9)
    # the per-coordinate transfers: T_c = u[c]/d_phi[c] (n_f, n), S = 1 - T
    T = np.asarray(an.complementary_sensitivity(lin, f))
    assert T.shape == (f.size, n)
    np.testing.assert_allclose(T, np.stack([theirs[n + c, c] for c in range(n)], axis=-1),
                               rtol=1e-9)


@pytest.mark.parametrize("n", NS)
def test_margins_of_each_coordinate_equal_python_control_on_the_closed_form(exact, n):
    control = pytest.importorskip("control")
    lin, ref, (plant, gains, ctrl) = exact[n]
    r = an.loop_report(lin)
    assert r.pm.shape == (n,) and r.ms.shape == (n,)
    f = np.geomspace(1.0, 4999.0, 20000)
    S = np.abs(1.0 - control.ss(*(np.asarray(x) for x in (ref.A, ref.B, ref.C, ref.D)), DT
                                ).frequency_response(2 * np.pi * f).complex)
    C, Q, D = (np.asarray(getattr(gains, k)) for k in ("C", "Q", "D"))
    for c in range(n):
        # coordinate c's loop broken at the plant input, in closed form: the sampled double
        # integrator (ZOH) and the state feedback of eqs. 3, 6, 7, L = K (zI - A0)^-1 B0
        k, lam = D[c] * C[c] / Q[c], C[c] / Q[c] + D[c]
        L = control.ss([[1.0, DT], [0.0, 1.0]], [[0.5 * DT * DT], [DT]], [[k, lam]], [[0.0]], DT)
        gms, pms, _, wpcs, wgcs, _ = control.stability_margins(control.ss2tf(L), returnall=True)
        np.testing.assert_allclose(float(r.pm[c]), pms[np.argmin(np.abs(pms))], rtol=1e-7)
        np.testing.assert_allclose(2 * np.pi * float(r.f_gc[c]), wgcs[np.argmin(np.abs(pms))],
                                   rtol=1e-7)
        # the phase crossovers: python-control's, less the spurious ones at w ~ 0 (the double
        # pole at z = 1), and the Nyquist frequency, where L is real and negative
        real = wpcs > 1e-2
        at_nyquist = complex(np.squeeze(L(-1.0)))
        assert abs(at_nyquist.imag) < 1e-9 * abs(at_nyquist) and at_nyquist.real < 0
        gm = np.append(gms[real], 1.0 / abs(at_nyquist))
        np.testing.assert_allclose(float(r.gm[c]), gm[np.argmin(np.abs(np.log(gm)))], rtol=1e-7)
        # the peak of |S| = |1 - T| against a dense grid (the peak lies above 1 Hz)
        np.testing.assert_allclose(float(r.ms[c]), S[n + c, c].max(), rtol=1e-7)
    # the criteria: the worst of the n coordinates, or all n
    pm = float(an.phase_margin(plant, gains, ctrl))
    assert pm == pytest.approx(float(np.min(r.pm)), rel=1e-12)
    assert an.peak_sensitivity(plant, gains, ctrl, per_coordinate=True).shape == (n,)


def sine_fit(t, y, freqs):
    """Complex gains (p, k) of y (N, p) = c + sum_i Re(G_i e^{j w_i t}) after the transient,
    per unit amplitude."""
    keep = t >= T_SETTLE
    cols = [np.ones(keep.sum())]
    for wi in 2 * np.pi * np.asarray(freqs):
        cols += [np.cos(wi * t[keep]), -np.sin(wi * t[keep])]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1), y[keep], rcond=None)
    return (coef[1::2] + 1j * coef[2::2]).T / AMPLITUDE


@pytest.mark.parametrize("n", NS)
def test_coupled_loop_response_is_the_simulated_steady_state(n):
    """A DOB in function space on a plant whose true masses are off the nominal ones (the
    coordinates couple), with viscous friction and a gravity load: axis i is driven at its
    own frequency; error, force, the DOB's estimate and u = J F / mass_nominal follow the
    linearisation's frequency response."""
    J, mass, gains, rng = machine(n)
    plant = fsmc.Plant.create(mass=mass * rng.uniform(0.8, 1.25, n), mass_nominal=mass,
                              force_limit=200.0, viscous=rng.uniform(0.0, 20.0, n),
                              gravity_load=rng.uniform(-0.5, 0.5, n))
    ctrl = fsmc.Controller(estimator="dob_function", ideal_sensor=True,
                           function_map=fsmc.FunctionMap.linear(J))
    lin = an.linearize(plant, gains, ctrl)
    p = an.poles(lin)
    slowest = -np.max(np.real(np.asarray(p.s)[~np.asarray(p.delay)]))
    assert slowest * T_SETTLE > 18  # the start-up transient has decayed below 1e-8
    freqs = 23.0 * 1.7 ** np.arange(n)  # Hz, axis i at freqs[i]

    N = int(round((T_SETTLE + T_FIT) / DT))
    t = np.arange(N) * DT
    f_dis = AMPLITUDE * np.cos(2 * np.pi * freqs[None, :] * t[:, None])
    z = np.zeros((N, n))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, f_dis, q0=jnp.zeros(n), qd0=jnp.zeros(n))
    traj = fsmc.simulate(plant, gains, sc, controller=ctrl)
    force = np.asarray(traj.force)
    u = (force / mass) @ J.T
    y = np.concatenate([np.asarray(traj.phi - traj.phi_ref), force, np.asarray(traj.d_hat), u],
                       axis=1)
    sim = sine_fit(t, y, freqs)  # (4n, n): per unit f_dis on each axis

    outs = sum((lin.names(g, "output") for g in ("error", "force", "d_hat", "u")), ())
    h = np.asarray(an.frequency_response(lin, freqs, inputs=lin.names("f_dis"), outputs=outs))
    model = np.stack([h[i, :, i] for i in range(n)], axis=1)  # input i at freqs[i]
    scale = np.max(np.abs(model), axis=1, keepdims=True)
    assert np.min(scale) > 0
    np.testing.assert_array_less(np.abs(sim - model) / scale, 1e-6)
    if n > 1:  # the coordinates do couple: a disturbance on one axis moves every error
        assert np.min(np.abs(model[:n])) > 1e-3 * np.max(np.abs(model[:n]))


def test_names_and_sizes_are_checked():
    J, mass, gains, _ = machine(2)
    plant = fsmc.Plant.create(mass=mass, force_limit=200.0)
    ctrl = fsmc.Controller(estimator="none", ideal_sensor=True,
                           function_map=fsmc.FunctionMap.linear(J))
    with pytest.raises(ValueError, match=r"\(3, 3\) but the plant has n = 2"):
        an.linearize(plant, gains, fsmc.Controller(ideal_sensor=True))  # eq. 26 for 2 axes
    with pytest.raises(ValueError, match="n = 2"):
        an.linearize(plant, fsmc.Gains.create(3), ctrl)
    with pytest.raises(ValueError, match="coordinates has 3 names"):
        an.linearize(plant, gains, ctrl, coordinates=("a", "b", "c"))
    with pytest.raises(ValueError, match="distinct"):
        an.linearize(plant, gains, ctrl, axes=("x", "x"))
    assert an.coordinate_names(fsmc.Controller()) == ("z", "AM3", "BM2")
    assert an.coordinate_names(ctrl) == ("phi1", "phi2")
    assert an.axis_labels(("0", "1"), ("phi1", "phi2")) == ("axis 1", "axis 2")
    assert an.axis_labels(("0", "1", "2"), ("z", "AM3", "BM2"))[0] == "leg 1"
    names = types.SimpleNamespace
    m = an.linearize(plant, gains, ctrl, coordinates=("x", "yaw"),
                     axes=(names(name="left"), names(name="right")))
    assert m.coordinates == ("x", "yaw") and m.axes == ("left", "right")
    assert "f_dis[left]" in m.inputs and "d_phi[yaw]" in m.inputs and "u[x]" in m.outputs
    assert m.states[:2] == ("q[0]", "q[1]")


@pytest.mark.parametrize("n", (1, 6))
def test_figures_have_one_panel_per_coordinate_or_axis(exact, n):
    from fsmc.viz import analysis_plots as aplots

    lin = exact[n][0]
    models = {"none": lin, "none, again": lin}
    f = np.geomspace(1.0, 1000.0, 20)
    fig = aplots.bode_of(models, "S", f)
    titles = [ax.get_title() for ax in fig.axes if ax.get_visible() and ax.get_title()]
    assert titles == list(lin.coordinates)
    rows, cols = aplots.panel_grid(n)
    assert (rows, cols) == ((1, 1) if n == 1 else (2, 3))
    fig = aplots.bode_of(models, "estimate", f, phase=False)
    assert [ax.get_title() for ax in fig.axes if ax.get_visible()] == [
        f"axis {i + 1}" for i in range(n)]
    fig = aplots.overview(models, f, coordinate=f"phi{n}")
    assert f"phi{n}" in fig.get_suptitle()
    aplots.pole_map_of(models)


def test_analyze_job_for_two_axes(tmp_path):
    J, mass, gains, _ = machine(2)
    plant = fsmc.Plant.create(mass=mass, force_limit=200.0)
    fm = fsmc.FunctionMap.linear(J)
    ctrls = {"none": fsmc.Controller(estimator="none", ideal_sensor=True, function_map=fm)}
    res = analyze.run_analysis(tmp_path, {"two": gains}, plant, ctrls, progress=False,
                               coordinates=("x", "yaw"), figures=False)
    data = json.loads((tmp_path / "analysis.json").read_text())
    rec = data["results"]["two"]["none"]
    assert rec["coordinates"] == ["x", "yaw"] and len(rec["phase_margin_deg"]) == 2
    assert data["settings"]["n"] == 2 and len(data["eq7_sampled_poles"]["two"]) == 2
    closed = np.sort([p[0] for c in data["eq7_sampled_poles"]["two"] for p in c])
    np.testing.assert_allclose(np.sort([p[0] for p in rec["poles"]]), closed, rtol=1e-9)
    md = (tmp_path / "analysis.md").read_text()
    assert "| two | `none` | x |" in md and "| two | `none` | yaw |" in md
    assert res["files"] == ["analysis.json", "analysis.md"]
    # the study's system: its map and its machine's names (the paper's map keeps its own)
    machine_ = types.SimpleNamespace(coordinate_names=("x", "yaw"), axis_names=("l", "r"))
    st = types.SimpleNamespace(controller=lambda: ctrls["none"], machine=lambda: machine_)
    assert analyze.study_system(st) == (fm, ("x", "yaw"), ("l", "r"))
    paper = types.SimpleNamespace(controller=lambda: fsmc.Controller(), machine=lambda: machine_)
    assert analyze.study_system(paper)[1:] == (None, None)
