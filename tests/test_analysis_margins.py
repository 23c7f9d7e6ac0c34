"""Margins, peak sensitivity and bandwidth (`fsmc.analysis.loop_report`) against
python-control and brute force, and their gradients against central finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an

control = pytest.importorskip("control")
DT = 0.05  # s, the textbook loops' sample time

TEXTBOOK = {  # continuous loops, discretised with a zero-order hold
    "third order": ([4.0], [1.0, 3.0, 2.0, 0.0]),
    "type 1, second order": ([5.0], [1.0, 2.0, 0.0]),
    "fast, second order": ([30.0], [1.0, 3.0, 0.0]),
}


def discrete_loop(num, den):
    Ld = control.c2d(control.tf(num, den), DT, "zoh")
    ss = control.ss(Ld)
    return Ld, an.LinearModel.from_matrices(ss.A, ss.B, ss.C, ss.D, DT)


@pytest.mark.parametrize("name", TEXTBOOK)
def test_margins_of_textbook_loops_equal_python_control(name):
    Ld, model = discrete_loop(*TEXTBOOK[name])
    gm, pm, _, wpc, wgc, _ = control.stability_margins(Ld)
    r = an.siso_margins(model)
    np.testing.assert_allclose([float(r.gm), float(r.pm)], [gm, pm], rtol=1e-8)
    np.testing.assert_allclose([2 * np.pi * float(r.f_pc), 2 * np.pi * float(r.f_gc)], [wpc, wgc], rtol=1e-8)
    np.testing.assert_allclose(float(r.gm_db), 20 * np.log10(gm), rtol=1e-8)


def test_conditionally_stable_loop_and_the_nyquist_crossing():
    """K (s + 0.5)^2 / s^3: a phase crossover at low frequency where |L| > 1 (the loop
    tolerates a gain reduction by 1/0.0128 only) and one at the Nyquist frequency, where the
    discrete L is real and negative. python-control reports the first and not the second."""
    Ld, model = discrete_loop([20.0, 20.0, 5.0], [1.0, 0.0, 0.0, 0.0])
    gms, _, _, wpcs, _, _ = control.stability_margins(Ld, returnall=True)
    real = wpcs > 1e-2  # python-control also reports spurious crossings at w ~ 0 (the poles at z = 1)
    r = an.siso_margins(model)
    # python-control's polynomial roots are accurate to ~1e-8 here
    np.testing.assert_allclose(float(r.gm_down_db), 20 * np.log10(gms[real][0]), rtol=1e-7)
    at_nyquist = complex(Ld(-1.0))
    assert abs(at_nyquist.imag) < 1e-12 and at_nyquist.real < 0
    np.testing.assert_allclose(float(r.gm_up_db), -20 * np.log10(abs(at_nyquist)), rtol=1e-10)
    assert float(r.f_pc) == pytest.approx(0.5 / DT)  # the nearer-to-1 of the two is Nyquist's
    assert not np.any(np.isclose(wpcs, np.pi / DT))


@pytest.fixture(scope="module")
def sensor_model():
    """DOB in function space with the velocity filter: Ms ~ 1.4 at an interior peak."""
    ctrl = fsmc.Controller(estimator="dob_function")
    return an.linearize(an.compare.exact_model(fsmc.paper_plant()), fsmc.paper_gains(), controller=ctrl)


def test_coordinate_loop_margins_equal_python_control_on_the_exported_model(sensor_model):
    sys_ = sensor_model.to_control()
    # padded to 18 states, as `fsmc analyze` pads every estimator's model: the same transfers
    r = an.loop_report(sensor_model.padded(18))
    w = 2 * np.pi * np.geomspace(0.01, 4999.0, 20000)
    for c, name in enumerate(sensor_model.coordinates):
        T = sys_[sensor_model.output_index(f"u[{name}]"), sensor_model.input_index(f"d_phi[{name}]")]
        Tw = T.frequency_response(w).complex.ravel()
        _, pm, _, _, wgc, _ = control.stability_margins(control.frd(Tw / (1 - Tw), w))
        np.testing.assert_allclose(float(r.pm[c]), pm, rtol=1e-7)
        np.testing.assert_allclose(2 * np.pi * float(r.f_gc[c]), wgc, rtol=1e-7)


REAL_AXES = {  # one axis: (plant fields, controller fields)
    "lag": (dict(actuator_bandwidth=[2 * np.pi * 300.0]), {}),
    "lag and delay": (dict(actuator_bandwidth=[2 * np.pi * 300.0]), dict(delay=1)),
    "two-inertia, motor sensor": (dict(load_mass=[1.0], coupling_stiffness=[2e5],
                                       coupling_damping=[20.0]), {}),
    "two-inertia, load sensor": (dict(load_mass=[1.0], coupling_stiffness=[2e5],
                                      coupling_damping=[20.0]), dict(sensor_location="load")),
}


@pytest.mark.parametrize("case", REAL_AXES)
def test_coordinate_loop_of_a_real_axis_is_its_plant_input_loop(case):
    """On one axis the coordinate's loop is the plant-input loop that python-control reads
    from `to_control(opening="input")` (L = (I + H)^-1 - I of the closed loop from f_in to
    force). The disturbance d_phi acts after an actuator lag (at the load of a two-inertia
    axis), so u / d_phi left the lag out of the loop: the gain margin read 28.0 dB instead of
    9.6 dB with a 300 Hz lag. d_in breaks the loop where f_in does."""
    from scipy.optimize import brentq, minimize_scalar

    plant_kw, ctrl_kw = REAL_AXES[case]
    plant = fsmc.Plant.create(mass=[1.0], force_limit=500.0, viscous=2.0, **plant_kw)
    gains = fsmc.Gains.create(1, C=80.0, D=150.0, g=400.0)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.identity(1), **ctrl_kw)
    lin = an.linearize(plant, gains, ctrl)
    L_sys = lin.to_control(opening="input")
    L = lambda f: complex(L_sys(np.exp(2j * np.pi * f * lin.dt)))  # python-control's response
    # the crossings on a grid, each refined by brentq (python-control's own polynomial roots
    # are off by 3e-4 in the gain margin of the two-inertia loop: Im L = 0.02 at its crossing)
    f = np.geomspace(0.01, 0.5 / float(lin.dt), 20_000)  # to Nyquist, as loop_report's search
    Lf = np.array([L(x) for x in f])

    def crossings(values, fn):
        i = np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]
        return [brentq(fn, f[k], f[k + 1], xtol=1e-13, rtol=1e-15) for k in i]

    gms = [-20 * np.log10(abs(L(x).real)) for x in crossings(Lf.imag, lambda x: L(x).imag)
           if L(x).real < 0]
    pms = [np.degrees(np.angle(L(x))) % 360 - 180
           for x in crossings(np.abs(Lf) - 1, lambda x: abs(L(x)) - 1)]
    k = int(np.argmax(np.abs(1 / (1 + Lf))))
    ms = -minimize_scalar(lambda x: -abs(1 / (1 + L(x))), bounds=(f[max(k - 1, 0)], f[min(k + 1, len(f) - 1)]),
                          method="bounded", options={"xatol": 1e-12}).fun
    r = an.loop_report(lin)
    np.testing.assert_allclose(float(r.gm_db[0]), min(gms, key=abs), rtol=1e-8)
    np.testing.assert_allclose(float(r.pm[0]), min(pms, key=abs), rtol=1e-8)
    np.testing.assert_allclose(float(r.ms[0]), ms, rtol=1e-8)
    # and on a rigid axis without lag d_in is d_phi: the same columns
    rigid = an.linearize(fsmc.Plant.create(mass=[1.0], force_limit=500.0, viscous=2.0), gains, ctrl)
    for mat in ("B", "D"):
        a = np.asarray(getattr(rigid, mat))
        np.testing.assert_allclose(a[..., rigid.input_index("d_in[phi1]")],
                                   a[..., rigid.input_index("d_phi[phi1]")], rtol=1e-12, atol=1e-15)


def test_peak_sensitivity_and_bandwidth_against_a_dense_grid(sensor_model):
    r = an.loop_report(sensor_model.padded(18))
    f = np.geomspace(1.0, 5000.0, 40_000)  # both lie above 1 Hz; steps of 2e-4
    S = np.abs(np.asarray(an.sensitivity(sensor_model, f)))  # (n_f, 3)
    assert 1.2 < float(r.ms[0]) < 2.0 and float(r.f_ms[0]) < 0.5 * 5000.0  # an interior peak
    np.testing.assert_allclose(np.asarray(r.ms), S.max(axis=0), rtol=1e-7)
    assert np.all(np.asarray(r.ms) >= S.max(axis=0) * (1 - 1e-12))  # refined, not below the grid
    first = np.argmax(S >= 2 ** -0.5, axis=0)
    np.testing.assert_allclose(np.asarray(r.bandwidth), f[first], rtol=3e-4)


@pytest.mark.slow
def test_gradients_of_criteria_match_central_differences():
    """d(Ms, pm, gm, bandwidth)/d log(C, D, g, g_v) by reverse mode through `linearize` and
    the refined crossings, against central differences."""
    plant = an.compare.exact_model(fsmc.paper_plant())
    ctrl = fsmc.Controller(estimator="dob_function")

    def crit(log_gains):
        C, D, g, g_v = (jnp.exp(v) * jnp.ones(3) for v in log_gains)
        r = an.loop_report(an.linearize(plant, fsmc.paper_gains().replace(C=C, D=D, g=g, g_v=g_v), ctrl))
        return jnp.stack([r.ms[0], r.pm[0], r.gm_up_db[0], r.bandwidth[0]])

    x = jnp.log(jnp.array([30.0, 50.0, 500.0, 1000.0]))
    jac = np.asarray(jax.jacrev(crit)(x))
    eps = 1e-5
    fd = np.stack([(np.asarray(crit(x + eps * e)) - np.asarray(crit(x - eps * e))) / (2 * eps)
                   for e in np.eye(4)], axis=1)
    scale = np.abs(fd).max(axis=1, keepdims=True)  # per criterion
    assert np.all(np.abs(jac - fd) <= 1e-7 * scale), (jac, fd)
    # the tuning hooks are the same numbers
    g = fsmc.paper_gains()
    np.testing.assert_allclose(float(an.peak_sensitivity(plant, g, ctrl)), float(crit(x)[0]), rtol=1e-12)
    np.testing.assert_allclose(float(an.phase_margin(plant, g, ctrl)), float(crit(x)[1]), rtol=1e-12)


def test_white_noise_rms_of_a_first_order_system():
    """x+ = a x + u, y = x + 0.5 u: var y = s^2 (1/(1 - a^2) + 0.25) for white u of std s."""
    a, s = 0.9, 2.0
    model = an.LinearModel.from_matrices([[a]], [[1.0]], [[1.0]], [[0.5]], 1e-3)
    rms = float(an.white_noise_rms(model, ("u[0]",), s)[0])
    np.testing.assert_allclose(rms, s * np.sqrt(1 / (1 - a * a) + 0.25), rtol=1e-12)


def test_criteria_of_an_invalid_loop_under_jit_are_nan():
    """A negative mass or gain traced under jit/vmap (concrete ones are refused before any
    compile): the model and every criterion are NaN, not a plausible number; a gain margin
    once read an absent crossover as an infinite margin."""
    from fsmc.analysis import criteria

    plant, gains = fsmc.paper_plant(), fsmc.paper_gains()
    masses = jnp.stack([jnp.asarray(plant.mass), -jnp.asarray(plant.mass)])
    lin = jax.vmap(lambda m: an.linearize(plant.replace(mass=m), gains))(masses)
    assert np.all(np.isfinite(np.asarray(lin.A[0]))) and np.all(np.isnan(np.asarray(lin.A[1])))
    cs = jnp.stack([jnp.asarray(gains.C), -jnp.asarray(gains.C)])
    for name in ("gain_margin", "delay_margin_samples"):
        fn = getattr(criteria, name)
        by_mass = np.asarray(jax.jit(jax.vmap(lambda m: fn(plant.replace(mass=m), gains)))(masses))
        by_gain = np.asarray(jax.jit(jax.vmap(lambda c: fn(plant, gains.replace(C=c))))(cs))
        for v in (by_mass, by_gain):
            assert np.isfinite(v[0]) and np.isnan(v[1]), (name, v)
    # the model-level routines too: a NaN model's margins are NaN, not those of an unstable
    # loop (0) or of a loop without crossings (inf)
    dm = an.disk_margins(lin)
    for name, out in (("loop_report.gm_db", an.loop_report(lin).gm_db),
                      ("loop_report.ms", an.loop_report(lin).ms),
                      ("disk_margins.multiloop", dm.multiloop),
                      ("disk_margins.loop_at_a_time", dm.loop_at_a_time),
                      ("disk_margins.multiloop_phase_deg", dm.multiloop_phase_deg),
                      ("delay_margin.samples", an.delay_margin(lin).samples),
                      ("sigma_peaks.s_peak", an.sigma_peaks(lin).s_peak)):
        v = np.asarray(out)
        assert np.all(np.isfinite(v[0])) and np.all(np.isnan(v[1])), (name, v)
