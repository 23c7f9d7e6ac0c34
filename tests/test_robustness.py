"""Robustness at the plant input against python-control (`control.disk_margins`, with
slycot's AB13MD for the multiloop bound) on the exported loop transfer, and the delay margin
against the exact closed loop with z^-d inserted at the plant input.

Cases where loop-at-a-time and multiloop differ: the paper's unequal legs (true masses 0.9-1.1
of nominal, so the function coordinates couple), a dense 3x3 role map, and two-inertia axes
with an actuator lag and a computation delay.
"""

from __future__ import annotations

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an
from fsmc.analysis import robustness as rb

control = pytest.importorskip("control")

DENSE_J = np.array([[1.0, 0.4, -0.3], [0.2, 1.3, 0.5], [-0.4, 0.1, 0.8]])
REAL = dict(load_mass=300.0, coupling_stiffness=3e9, coupling_damping=2e4,
            actuator_bandwidth=2 * np.pi * 500.0)
CASES = {
    "unequal-legs": (fsmc.paper_plant(), fsmc.Controller()),
    "dense-map": (fsmc.paper_plant(),
                  fsmc.Controller(function_map=fsmc.FunctionMap.linear(DENSE_J))),
    "two-inertia-lag-delay": (fsmc.paper_plant().replace(**REAL),
                              fsmc.Controller(estimator="dob_robot", delay=2,
                                              sensor_location="load")),
}
FREQS = np.asarray(fsmc.analysis.frequency_grid(1e-4, n=300))


def model(name):
    plant, ctrl = CASES[name]
    return an.linearize(plant, fsmc.paper_gains(), controller=ctrl)


@pytest.mark.parametrize("skew", (0.0, 0.6))
@pytest.mark.parametrize("name", list(CASES))
def test_loop_at_a_time_matches_python_control(name, skew):
    lin = model(name)
    dm = an.disk_margins(lin, skew=skew, freqs=FREQS, multiloop=False)
    w = 2 * np.pi * FREQS
    for i in range(3):
        one = lin.select(inputs=(f"f_in[{i}]",), outputs=(f"force[{i}]",))
        theirs, gm, pm = control.disk_margins(one.to_control(opening="input"), w, skew=skew,
                                              returnall=True)
        ours = np.asarray(dm.alpha_loop[:, i])
        np.testing.assert_allclose(ours, theirs, rtol=1e-6)
        assert abs(float(dm.loop_at_a_time[i]) - theirs.min()) <= 1e-6 * theirs.min()
        g_ours, p_ours = rb.disk_gain_phase(jnp.asarray(theirs.min()), skew)
        k = np.argmin(theirs)
        np.testing.assert_allclose([float(g_ours), float(p_ours)], [gm[k], pm[k]], rtol=1e-9)


@pytest.mark.parametrize("name", list(CASES))
def test_multiloop_matches_python_control(name):
    pytest.importorskip("slycot")
    lin = model(name)
    dm = an.disk_margins(lin, freqs=FREQS, refine=len(FREQS))
    fast = an.disk_margins(lin, freqs=FREQS)  # the full D-scaling at the worst frequencies
    np.testing.assert_allclose(float(fast.multiloop), float(dm.multiloop), rtol=1e-9)
    assert np.all(np.asarray(fast.alpha_multi) <= np.asarray(dm.alpha_multi) * (1 + 1e-9))
    theirs, _, _ = control.disk_margins(lin.to_control(opening="input"), 2 * np.pi * FREQS,
                                        returnall=True)
    # both are upper bounds of mu (ours by D-scaling, AB13MD's); at the worst frequency the
    # two margins agree to 1e-5 (python-control closes the exported loop again in its own
    # state space, which adds ~1e-6 of round-off near the resonances)
    assert abs(float(dm.multiloop) - theirs.min()) <= 1e-5 * theirs.min()
    np.testing.assert_allclose(np.asarray(dm.alpha_multi), theirs, rtol=5e-3)
    # simultaneous perturbations are never tolerated better than one at a time, and in these
    # coupled cases the multiloop margin is smaller than the best loop's
    assert float(dm.multiloop) <= float(np.min(dm.loop_at_a_time)) * (1 + 1e-9)
    assert float(dm.multiloop) < float(np.max(dm.loop_at_a_time))


def test_mu_bound_matches_ab13md():
    slycot = pytest.importorskip("slycot")
    rng = np.random.default_rng(3)
    for n in (2, 3, 4, 5):
        for _ in range(4):
            m = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
            m[0] *= 10.0  # badly scaled: the D-scaling matters
            ref = slycot.ab13md(m, np.ones(n, dtype=int), 2 * np.ones(n, dtype=int))[0]
            ours = float(rb.mu_upper(jnp.asarray(m)))
            assert ours <= np.linalg.svd(m, compute_uv=False)[0] * (1 + 1e-12)
            assert abs(ours - ref) <= 1e-6 * ref, (n, ours, ref)


def closed_with_delay(lin, d):
    """The closed loop's A with d samples of delay at the plant input (exact z^-d states),
    from the exported loop transfer L: v = -z^-d y, y = L v."""
    A, B, C, D = rb.loop_state_space(lin)
    n, s = D.shape[0], A.shape[0]
    if d == 0:
        return A - B @ np.linalg.solve(np.eye(n) + D, C)
    M = np.zeros((s + d * n, s + d * n))
    M[:s, :s] = A
    M[:s, s + (d - 1) * n:] = -B
    M[s:s + n, :s] = C
    M[s:s + n, s + (d - 1) * n:] = -D
    for j in range(1, d):
        M[s + j * n:s + (j + 1) * n, s + (j - 1) * n:s + j * n] = np.eye(n)
    return M


@pytest.mark.parametrize("gains", ({}, dict(C=100.0, D=200.0)))
def test_delay_margin_is_where_the_delayed_loop_goes_unstable(gains):
    lin = an.linearize(fsmc.paper_plant().replace(**REAL), fsmc.paper_gains().replace(**gains),
                       controller=fsmc.Controller())
    dm = an.delay_margin(lin)
    d = int(np.floor(float(dm.samples)))
    assert 1 <= d < 100
    radius = [np.max(np.abs(np.linalg.eigvals(closed_with_delay(lin, k)))) for k in (d, d + 1)]
    assert radius[0] < 1.0 < radius[1], (float(dm.samples), radius)
    np.testing.assert_allclose(float(dm.seconds), float(dm.samples) * 1e-4, rtol=1e-12)


def test_unstable_loop_has_zero_margins():
    # dob_robot with an ideal sensor on the load (across the resonance from the actuator)
    # destabilises this transmission; on the motor it is stable
    lin = an.linearize(fsmc.paper_plant().replace(quantum=0.0, coulomb=0.0, **REAL),
                       fsmc.paper_gains(), controller=fsmc.Controller(
                           estimator="dob_robot", ideal_sensor=True, delay=1,
                           sensor_location="load"))
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(lin.A)))) > 1.0
    dm = an.disk_margins(lin, freqs=FREQS, multiloop=False)
    assert not bool(dm.stable) and float(dm.multiloop) == 0.0
    assert float(an.delay_margin(lin).samples) == 0.0


def test_sigma_peaks_are_those_of_python_control():
    lin = model("dense-map")
    peaks = an.sigma_peaks(lin, freqs=FREQS)
    L = lin.to_control(opening="input")
    eye = control.ss([], [], [], np.eye(3), L.dt)
    S = eye.feedback(L)
    mag = np.asarray([np.linalg.svd(S(np.exp(1j * 2 * np.pi * f * 1e-4)), compute_uv=False)[0]
                      for f in FREQS])
    np.testing.assert_allclose(float(peaks.s_peak), mag.max(), rtol=1e-6)
    assert float(peaks.t_peak) > 0.9  # T is near I at low frequency


def test_worst_case_over_a_plant_set():
    masses = np.array([0.8, 1.0, 1.25])[:, None] * np.asarray(fsmc.paper_plant().mass)[None, :]
    lins = [an.linearize(fsmc.paper_plant().replace(mass=m), fsmc.paper_gains()) for m in masses]
    each = [float(an.disk_margins(m, freqs=FREQS, multiloop=False).multiloop) for m in lins]
    import jax

    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *lins)
    dm = an.disk_margins(batch, freqs=FREQS, multiloop=False)
    assert dm.multiloop.shape == (3,)
    np.testing.assert_allclose(np.asarray(dm.multiloop), each, rtol=1e-12)
    assert float(an.worst_case(dm.multiloop)) == min(each)


def test_errors_name_the_value():
    lin = model("unequal-legs")
    with pytest.raises(ValueError, match="skew"):
        an.disk_margins(lin, skew=float("nan"))
    with pytest.raises(ValueError, match=r"opening must be one of \('input', 'output'\)"):
        lin.to_control(opening="sensor")
    bare = an.LinearModel.from_matrices(np.eye(2) * 0.5, np.eye(2), np.eye(2), np.zeros((2, 2)), 1e-3)
    with pytest.raises(ValueError, match="f_in"):
        an.disk_margins(bare)


def test_constraints_on_the_margins():
    from fsmc.tuning import constraints as cons

    plant, gains = fsmc.paper_plant(), fsmc.paper_gains()
    sc = fsmc.paper_scenario(horizon=0.01)
    lin = an.linearize(plant, gains, scenario=sc)
    dm = float(an.disk_margins(lin).multiloop)
    dl = float(an.delay_margin(lin).samples)
    parsed = cons.parse({"disk_margin": dm * 0.9, "delay_margin_samples": dl * 0.9})
    assert float(cons.penalty(plant, gains, fsmc.Controller(), sc, parsed)) == 0.0
    tight = cons.parse({"disk_margin": dm * 1.1})
    np.testing.assert_allclose(float(cons.penalty(plant, gains, fsmc.Controller(), sc, tight)),
                               cons.PENALTY * 0.1 / 1.1, rtol=1e-6)
    # the worst case over the ensemble's plants (the nominal plant, the spread's two corners
    # and draws of the ensemble's distribution) is the minimum over those plants, each
    # linearised on its own here
    worst = cons.values(plant, gains, fsmc.Controller(), sc,
                        cons.parse({"loop_disk_margin_worst": 0.5}), spread=0.3)
    nominal = cons.values(plant, gains, fsmc.Controller(), sc,
                          cons.parse({"loop_disk_margin": 0.5}))
    assert float(worst["loop_disk_margin_worst"]) <= float(nominal["loop_disk_margin"])
    plants = cons.worst_plants(plant, 0.3)
    count = cons.ENSEMBLE_DRAWS + 3
    assert np.shape(plants.mass) == (count, 3)
    each = []
    for k in range(count):
        p_k = jax.tree_util.tree_map(lambda a: a[k], plants)
        each.append(float(np.min(an.disk_margins(an.linearize(p_k, gains, scenario=sc),
                                                 multiloop=False).loop_at_a_time)))
    np.testing.assert_allclose(float(worst["loop_disk_margin_worst"]), min(each), rtol=1e-9)
    ratio = np.asarray(plants.mass) / np.asarray(plant.mass)
    np.testing.assert_allclose(ratio[1], 0.7)  # a corner
    np.testing.assert_allclose(ratio[2], 1.3)
    assert np.all((ratio[3:] >= 0.7) & (ratio[3:] <= 1.3)) and np.ptp(ratio[3:]) > 0.1
    for bad in ({"disk_margin": 2.5}, {"delay_margin_samples": -1.0}, {"disk_margins": 0.4}):
        with pytest.raises(ValueError, match="constraints"):
            cons.parse(bad)


def test_margin_gradient_matches_central_differences():
    from fsmc.analysis import criteria

    plant = fsmc.paper_plant().replace(**REAL)
    f = np.asarray(fsmc.analysis.frequency_grid(1e-4, n=400))

    def margin(c):
        return criteria.loop_disk_margin(plant, fsmc.paper_gains().replace(C=c), freqs=f)

    import jax

    c0 = jnp.asarray(fsmc.paper_gains().C)
    g = np.asarray(jax.grad(lambda c: margin(c))(c0))
    h = 1e-4 * np.abs(np.asarray(c0))
    fd = [(float(margin(c0.at[i].add(h[i]))) - float(margin(c0.at[i].add(-h[i])))) / (2 * h[i])
          for i in range(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(fd)))
    assert np.max(np.abs(g)) > 0


def simulate_with_unknown_delay(plant, gains, ctrl, extra: int, n_steps: int, q0):
    """The simulator's nonlinear loop (`fsmc.rollout.step.Loop`) with ``extra`` samples of delay
    at the plant input that the controller does not know: each sample's command is computed
    by the step, and the force applied is the command of ``extra`` samples before (through the
    step's unknown plant-input force). Returns q (n_steps, n)."""
    import jax

    from fsmc.rollout.step import Loop

    n = plant.n
    z = np.zeros((n_steps, n))
    sc = fsmc.Scenario.from_arrays(1e-4, z, z, z, z, q0=q0, qd0=0.0)
    loop = Loop.of(ctrl, sc, None)
    p = loop.prepare(plant, gains, sc, jax.random.key(0), None)
    s0 = loop.init(p, sc)
    xs = loop.inputs(sc)

    def body(carry, x):
        s, fifo = carry
        _, now = loop.step(p, s, x)  # the command this sample computes (nothing applied)
        command = jnp.stack(now.force)
        applied = fifo[0]  # computed `extra` samples ago (zeros before)
        new, _ = loop.step(p, s, x, force_input=tuple(applied - command))
        return (new, jnp.concatenate([fifo[1:], command[None]])), jnp.stack(s.q)

    fifo0 = jnp.zeros((extra, n))
    _, q = jax.lax.scan(body, (s0, fifo0), xs)
    return np.asarray(q)


def test_delay_margin_by_simulation():
    """The delay margin in samples, checked on the nonlinear simulator in its linear regime
    (no quantiser, no Coulomb friction, no gravity, a micrometre start offset): with floor(margin)
    samples of unknown delay at the plant input the loop settles, with one more it grows."""
    plant = fsmc.paper_plant().replace(quantum=0.0, coulomb=0.0, gravity_load=0.0,
                                       force_limit=1e6, **REAL)
    gains = fsmc.paper_gains()  # margin 17.27 samples here (C 100, D 200: 6.99, too near 7)
    ctrl = fsmc.Controller()
    margin = float(an.delay_margin(an.linearize(plant, gains, controller=ctrl)).samples)
    d = int(np.floor(margin))
    assert 1 <= d < 60 and 0.1 < margin - d < 0.9, margin  # not at an integer: a clear verdict
    n_steps = 60_000
    q0 = np.array([1e-6, -0.5e-6, 0.8e-6])
    envelope = {}
    for extra in (d, d + 1):
        q = simulate_with_unknown_delay(plant, gains, ctrl, extra, n_steps, q0)
        early = np.abs(q[n_steps // 10: n_steps // 5]).max()
        late = np.abs(q[-n_steps // 10:]).max()
        envelope[extra] = late / early
    assert envelope[d] < 0.5 and envelope[d + 1] > 2.0, (margin, envelope)


@pytest.mark.parametrize("name", list(CASES))
def test_output_disk_margins_match_python_control(name):
    """At the plant output (the position sensors): loop at a time to 1e-6 of python-control's
    `disk_margins` on the exported output loop, multiloop at its worst frequency to 1e-5.
    A closed form: the axes are independent (the plant is diagonal: only the controller and
    the map couple them), and a diagonal plant commutes with a diagonal perturbation, so the
    output margins equal the input margins, loop at a time and multiloop, although the
    output loop L_o = P K is not the input loop L_i = K P."""
    plant, ctrl = CASES[name]
    # unequal gains per coordinate: the controller couples the axes (with equal gains its
    # force is k M_n q, diagonal, and the two loops would be the same transfer)
    gains = fsmc.paper_gains().replace(C=[30.0, 60.0, 90.0], D=[50.0, 100.0, 150.0],
                                       g=[500.0, 700.0, 900.0])
    lin = an.linearize(plant, gains, controller=ctrl)
    dm = an.disk_margins(lin, freqs=FREQS, opening="output", refine=len(FREQS))
    assert dm.opening == "output"
    w = 2 * np.pi * FREQS
    for i in range(3):
        one = lin.select(inputs=(f"noise[{i}]",), outputs=(f"sensed[{i}]",))
        theirs = control.disk_margins(one.to_control(opening="output"), w, returnall=True)[0]
        np.testing.assert_allclose(np.asarray(dm.alpha_loop[:, i]), theirs, rtol=1e-6)
    if importlib.util.find_spec("slycot") is not None:
        theirs = control.disk_margins(lin.to_control(opening="output"), w, returnall=True)[0]
        assert abs(float(dm.multiloop) - theirs.min()) <= 1e-5 * theirs.min()
    assert float(dm.multiloop) <= float(np.min(dm.loop_at_a_time)) * (1 + 1e-9)
    at_input = an.disk_margins(lin, freqs=FREQS, refine=len(FREQS))
    np.testing.assert_allclose(np.asarray(dm.alpha_loop), np.asarray(at_input.alpha_loop),
                               rtol=1e-9)
    np.testing.assert_allclose(float(dm.multiloop), float(at_input.multiloop), rtol=1e-9)
    H_in = np.asarray(rb.loop_transfer(lin, FREQS[::50], "input"))
    H_out = np.asarray(rb.loop_transfer(lin, FREQS[::50], "output"))
    assert np.abs(H_in - H_out).max() > 1e-3 * np.abs(H_in).max()  # not the same loop
    peaks = an.sigma_peaks(lin, freqs=FREQS, opening="output")
    L = lin.to_control(opening="output")
    S = control.ss([], [], [], np.eye(3), L.dt).feedback(L)
    mag = [np.linalg.svd(S(np.exp(1j * 2 * np.pi * f * 1e-4)), compute_uv=False)[0] for f in FREQS]
    np.testing.assert_allclose(float(peaks.s_peak), max(mag), rtol=1e-6)


def test_output_margins_need_the_sensor():
    lin = an.linearize(fsmc.paper_plant(), fsmc.paper_gains(),
                       controller=fsmc.Controller(ideal_sensor=True))
    with pytest.raises(ValueError, match=r"plant output needs the position sensor.*ideal_sensor"):
        an.disk_margins(lin, opening="output")
    with pytest.raises(ValueError, match=r"opening must be one of \('input', 'output'\)"):
        an.disk_margins(lin, opening="sensor")


def test_robustness_tools_refuse_what_is_not_a_model_or_a_skew():
    lin = model("unequal-legs")
    for fn in (an.delay_margin, an.disk_margins, an.sigma_peaks):
        with pytest.raises(ValueError, match="needs a linearised loop.*got NoneType"):
            fn(None)
    for skew in ("a", True, [0.0, 0.5], float("nan")):
        with pytest.raises(ValueError, match="skew must be a finite number"):
            an.disk_margins(lin, skew=skew)
