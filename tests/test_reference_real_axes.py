"""Real axes (SPEC section 9) against the independent NumPy closed loop.

The reference is `test_reference_n_axes.reference_loop`, written from the specification: its
section 9 part (`real_derivative`, `rk4_real`, the command FIFO and the sensor side) is a
plain per-axis state vector (xm, xm', xl, xl', F_a) integrated by its own RK4, with the rigid
axis of section 1 where ``load_mass`` is 0 and the commanded force applied where
``actuator_bandwidth`` is 0. The cases cover two-inertia axes with the sensor on the motor
and on the load, actuator lags, computation delays of 0 to 3 samples, every estimator, a
mixture of rigid and compliant axes in one machine, contact on the load side, and explicit
zeros (which must give the rigid axis's numbers). Tolerance and its reasoning: those of the
n-axis reference (1e-10 of each column's peak, float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from test_reference_n_axes import (CONTACT_GAINS, DT, FIELDS, assert_field_close,  # noqa: F401
                                   case_inputs, controller_options, reference_loop)

N_SAMPLES = 600
Q8 = 1e-8


def real_fields(spec, n):
    """The section 9 fields of a case, drawn from its seed: a stiff, lightly damped coupling
    (resonance 100-250 Hz, damping ratio 0.02-0.1) on the compliant axes, a lag of 300-800 Hz
    on the lagging ones, zeros elsewhere."""
    r = spec.get("real")
    if r is None:
        return None
    rng = np.random.default_rng(spec["seed"] + 500)
    mass = case_inputs(spec)[2]["mass"]
    compliant = np.array([i in r.get("compliant", ()) for i in range(n)])
    lagging = np.array([i in r.get("lagging", ()) for i in range(n)])
    load = np.where(compliant, rng.uniform(0.2, 1.0, n), 0.0)
    mu = mass * load / (mass + load)
    w_r = 2 * np.pi * rng.uniform(100.0, 250.0, n)
    zeta = rng.uniform(0.02, 0.1, n)
    out = dict(load_mass=load, coupling_stiffness=np.where(compliant, w_r**2 * mu, 0.0),
               coupling_damping=np.where(compliant, 2 * zeta * w_r * mu, 0.0),
               actuator_bandwidth=np.where(lagging, 2 * np.pi * rng.uniform(300.0, 800.0, n),
                                           0.0))
    if not r.get("compliant") and not r.get("zeros"):
        out = {k: v for k, v in out.items() if k == "actuator_bandwidth"}
    if not r.get("lagging") and not r.get("zeros"):
        out.pop("actuator_bandwidth")
    return out


CASES = {
    "n1-two_inertia-motor-dob_function-quantised": dict(
        n=1, seed=301, quantum=Q8, real=dict(compliant=(0,))),
    "n1-two_inertia-load-previous-delay1": dict(
        n=1, seed=302, quantum=Q8, real=dict(compliant=(0,)),
        ctrl=dict(estimator="previous", delay=1, sensor_location="load")),
    "n2-lag-dob_robot-delay2": dict(
        n=2, seed=303, quantum=Q8, real=dict(lagging=(0,)),
        ctrl=dict(estimator="dob_robot", delay=2)),
    "n2-mixed-none-load-delay3-nsub2": dict(
        n=2, seed=304, n_sub=2, real=dict(compliant=(0,), lagging=(0, 1)),
        ctrl=dict(estimator="none", delay=3, sensor_location="load", ideal_sensor=True)),
    "n3-contact-all-dob_function-sampled-delay1": dict(
        n=3, seed=305, quantum=Q8, gains=CONTACT_GAINS, contact=dict(every=2),
        real=dict(compliant=(0, 1, 2), lagging=(0, 2)),
        ctrl=dict(estimator="dob_function", dob_discretisation="sampled", delay=1)),
    "n3-zeros-dob_function": dict(
        n=3, seed=306, quantum=Q8, real=dict(zeros=True)),
    "n6-two_inertia-previous-power-delay1": dict(
        n=6, seed=307, quantum=Q8, power=True, real=dict(compliant=(0, 2, 3, 5), lagging=(1,)),
        ctrl=dict(estimator="previous", reaching="power", smoothing=1e-6, delay=1)),
}
for _spec in CASES.values():
    _spec.setdefault("N", N_SAMPLES)
    _spec.setdefault("ctrl", {})


def run(spec):
    plant_kw, gain_kw, par, gn, J, sig, env = case_inputs(spec)
    n = spec["n"]
    real = real_fields(spec, n)
    plant = fsmc.Plant.create(**plant_kw, **(real or {}))
    gains = fsmc.Gains.create(n, **gain_kw)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.linear(J), **controller_options(spec))
    scenario = fsmc.Scenario.from_arrays(sig["dt"], sig["q_ref"], sig["qd_ref"], sig["qdd_ref"],
                                         sig["f_dis"], n_sub=spec.get("n_sub", 1), q0=sig["q0"],
                                         qd0=sig["qd0"], f_ref=sig["f_ref"])
    environment = None if env is None else fsmc.Environment.create(**env)
    traj = fsmc.simulate(plant, gains, scenario, controller=ctrl, key=jax.random.key(0),
                         environment=environment)
    # the reference gets full (n,) arrays, zeros for an absent term
    full = None
    if real is not None and not spec["real"].get("zeros"):
        full = {k: np.asarray(real.get(k, np.zeros(n)), dtype=float)
                for k in ("load_mass", "coupling_stiffness", "coupling_damping",
                          "actuator_bandwidth")}
    ref = reference_loop(par, gn, J, sig, n_sub=spec.get("n_sub", 1), env=env, real=full,
                         **controller_options(spec))
    return traj, ref, real


@pytest.mark.parametrize("name", list(CASES))
def test_real_axes_match_numpy_reference(name):
    spec = CASES[name]
    traj, ref, real = run(spec)
    assert not bool(traj.diverged), name
    assert np.all(np.isfinite(ref["q"])) and np.max(np.abs(ref["q"])) < 1e-2
    for field in FIELDS + ("q_motor",):
        got = np.asarray(getattr(traj, field), dtype=np.float64)
        assert_field_close(name, got, ref[field], field)
    if spec["real"].get("compliant"):
        # the transmission is exercised: the motor and the load differ
        i = spec["real"]["compliant"][0]
        gap = np.abs(ref["q_motor"][:, i] - ref["q"][:, i]).max()
        assert gap > 1e-3 * np.abs(ref["q"][:, i]).max(), gap
    else:
        np.testing.assert_array_equal(np.asarray(traj.q_motor), np.asarray(traj.q))


def test_explicit_zeros_give_the_rigid_axis():
    """All of section 9 at zero (explicit arrays, so the real axis's code runs) against the
    plain rigid plant: equal to round-off in float64."""
    spec = dict(CASES["n3-zeros-dob_function"])
    plant_kw, gain_kw, _, _, J, sig, _ = case_inputs(spec)
    gains = fsmc.Gains.create(3, **gain_kw)
    sc = fsmc.Scenario.from_arrays(sig["dt"], sig["q_ref"], sig["qd_ref"], sig["qdd_ref"],
                                   sig["f_dis"], q0=sig["q0"], qd0=sig["qd0"])
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.linear(J))
    rigid = fsmc.Plant.create(**plant_kw)
    zeros = rigid.replace(load_mass=0.0, actuator_bandwidth=0.0)
    assert rigid.dynamics is None and zeros.compliant and zeros.lagging
    a = fsmc.simulate(rigid, gains, sc, controller=ctrl)
    b = fsmc.simulate(zeros, gains, sc, controller=ctrl)
    for field in FIELDS:
        x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
        scale = max(np.abs(x).max(), 1e-300)
        assert np.abs(x - y).max() <= 1e-12 * scale, field


def test_delay_holds_zeros_first():
    """A delay of d samples: the force in force over the first d samples is zero, then the
    commands follow (the reference holds the same for every sample, above)."""
    traj, _, _ = run(CASES["n2-mixed-none-load-delay3-nsub2"])
    f = np.asarray(traj.force)
    np.testing.assert_array_equal(f[:3], 0.0)
    assert np.all(np.abs(f[3]) > 0)


def test_create_defaults_the_nominal_mass_to_the_moving_mass():
    """Plant.create's mass_nominal is mass, or mass + load_mass for a two-inertia axis (the
    mass that moves below the resonance); one given is kept."""
    two = fsmc.Plant.create(mass=[2.0, 3.0], force_limit=10.0, load_mass=[1.0, 0.0],
                            coupling_stiffness=1e4)
    np.testing.assert_array_equal(np.asarray(two.mass_nominal), [3.0, 3.0])
    scalar = fsmc.Plant.create(mass=[2.0, 3.0], force_limit=10.0, load_mass=0.5,
                               coupling_stiffness=1e4)
    np.testing.assert_array_equal(np.asarray(scalar.mass_nominal), [2.5, 3.5])
    given = fsmc.Plant.create(mass=[2.0, 3.0], force_limit=10.0, load_mass=0.5,
                              coupling_stiffness=1e4, mass_nominal=2.2)
    np.testing.assert_array_equal(np.asarray(given.mass_nominal), [2.2, 2.2])
    rigid = fsmc.Plant.create(mass=[2.0, 3.0], force_limit=10.0)
    np.testing.assert_array_equal(np.asarray(rigid.mass_nominal), [2.0, 3.0])


def test_real_axis_errors_name_the_field():
    # a compliance field of the wrong length is named (not the load mass filled in beside it)
    with pytest.raises(ValueError, match=r"Plant.coupling_damping has shape \(4,\).*n = 3"):
        fsmc.paper_plant().replace(coupling_damping=[1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match=r"Plant.coupling_stiffness has shape \(3,\).*n = 2"):
        fsmc.Plant.create(mass=[1.0, 2.0], force_limit=1.0, coupling_stiffness=[1e4] * 3)
    with pytest.raises(ValueError, match="coupling_stiffness must be positive"):
        fsmc.simulate(fsmc.Plant.create(mass=[1.0], force_limit=10.0, load_mass=0.5),
                      fsmc.Gains.create(1), fsmc.Scenario.from_arrays(
                          1e-4, np.zeros((4, 1)), np.zeros((4, 1)), np.zeros((4, 1)),
                          np.zeros((4, 1))),
                      controller=fsmc.Controller(function_map=fsmc.FunctionMap.linear([[1.0]])))
    with pytest.raises(ValueError, match="Plant.load_mass must be >= 0"):
        fsmc.simulate(fsmc.Plant.create(mass=[1.0], force_limit=10.0, load_mass=-0.5,
                                        coupling_stiffness=1e4),
                      fsmc.Gains.create(1), fsmc.Scenario.from_arrays(
                          1e-4, np.zeros((4, 1)), np.zeros((4, 1)), np.zeros((4, 1)),
                          np.zeros((4, 1))),
                      controller=fsmc.Controller(function_map=fsmc.FunctionMap.linear([[1.0]])))
    with pytest.raises(ValueError, match="Controller.delay"):
        fsmc.Controller(delay=-1)
    with pytest.raises(ValueError, match="Controller.delay"):
        fsmc.Controller(delay=1.0)
    with pytest.raises(ValueError, match="sensor_location"):
        fsmc.Controller(sensor_location="shaft")


def test_numpy_and_jax_scalars_are_accepted_where_numbers_are():
    """A delay given as a NumPy integer, a smooth-contact width as a NumPy or JAX scalar: the
    same static value as the Python number (and a bool, a string, an array, NaN refused)."""
    assert fsmc.Controller(delay=np.int64(2)) == fsmc.Controller(delay=2)
    assert type(fsmc.Controller(delay=np.int32(1)).delay) is int
    for bad in (True, 1.0, np.float64(2.0), -1, 65):
        with pytest.raises(ValueError, match="Controller.delay"):
            fsmc.Controller(delay=bad)
    ref = fsmc.Environment.create(0.01, 1e4, 1.0, mode="smooth", width=1e-6)
    for w in (np.float32(1e-6), jnp.float64(1e-6), np.float64(1e-6)):
        env = fsmc.Environment.create(0.01, 1e4, 1.0, mode="smooth", width=w)
        assert type(env.width) is float and env.width == pytest.approx(1e-6, rel=1e-6)
    assert ref.width == 1e-6
    for bad in (True, "1e-6", np.array([1e-6]), np.nan, 0.0, 1j, None):
        with pytest.raises(ValueError, match="Environment.width"):
            fsmc.Environment.create(0.01, 1e4, 1.0, mode="smooth", width=bad)
