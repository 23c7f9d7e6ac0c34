"""`fsmc.linearize` is the simulator's loop, linearised: its frequency response equals the
steady-state response of `fsmc.simulate` to small sinusoidal leg disturbances (every
estimator; the paper plant with its gravity load, unequal masses, viscous friction and
smooth saturation, without Coulomb friction, whose at-rest linearisation is checked apart),
its sensor-noise input reproduces a noisy simulation sample by sample, and its
python-control export has the same frequency response and names.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an

DT = 1e-4
FREQS = np.array([1.3, 13.0, 130.0])  # Hz, one per leg
AMPLITUDE = 1e-5  # N: far inside the linear range (1e-3 N leaves 2e-6 of second-order
# terms: the smooth saturation, integrated by eq. 8's incremental form, at the gravity load)
T_SETTLE, T_FIT = 1.5, 1.0  # s: the gravity transient decays with the slowest pole, -30 rad/s
# Coulomb friction linearised at rest is a damping of coulomb / v_s = 6e5 N s/m: with it the
# loop without estimator has a pole at -3 rad/s, too slow to settle in a short test.
PLANT = fsmc.paper_plant().replace(quantum=0.0, coulomb=0.0)


def sinusoid_scenario():
    n = int(round((T_SETTLE + T_FIT) / DT))
    t = np.arange(n) * DT
    f_dis = AMPLITUDE * np.cos(2 * np.pi * FREQS[None, :] * t[:, None])  # leg i at FREQS[i]
    z = np.zeros((n, 3))
    return fsmc.Scenario.from_arrays(DT, z, z, z, f_dis, q0=jnp.zeros(3), qd0=jnp.zeros(3)), t


def fitted_gains(t, y):
    """Least-squares fit of y (N, p) = c + sum_i Re(G_i e^{j w_i t}) after the transient:
    the complex gains G (p, 3) per unit amplitude."""
    keep = t >= T_SETTLE
    w = 2 * np.pi * FREQS
    cols = [np.ones(keep.sum())]
    for wi in w:
        cols += [np.cos(wi * t[keep]), -np.sin(wi * t[keep])]
    X = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(X, y[keep], rcond=None)
    return (coef[1::2] + 1j * coef[2::2]).T / AMPLITUDE


@pytest.mark.parametrize("estimator", ("previous", "dob_function", "dob_robot", "none"))
def test_frequency_response_is_the_simulated_steady_state(estimator):
    plant = PLANT
    ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=True)
    sc, t = sinusoid_scenario()
    traj = fsmc.simulate(plant, fsmc.paper_gains(), sc, controller=ctrl)
    y = np.concatenate([np.asarray(traj.phi - traj.phi_ref), np.asarray(traj.force),
                        np.asarray(traj.d_hat)], axis=1)
    sim = fitted_gains(t, y)  # (9, 3): error, force, d_hat per unit f_dis on each leg

    model = an.linearize(plant, fsmc.paper_gains(), controller=ctrl)
    outs = model.names("error", "output") + model.names("force", "output") + model.names("d_hat", "output")
    h = an.frequency_response(model, FREQS, inputs=model.names("f_dis"), outputs=outs)
    lin = np.stack([np.asarray(h)[i, :, i] for i in range(3)], axis=1)  # input i at FREQS[i]
    scale = np.max(np.abs(lin), axis=1, keepdims=True)
    if estimator in ("previous", "none"):
        assert np.all(scale[6:] == 0)  # no DOB estimate
        scale[6:] = 1.0
    np.testing.assert_array_less(np.abs(sim - lin) / scale, 1e-6)
    assert np.min(scale[:6]) > 0  # every leg reaches every output: nothing trivially zero


def test_reference_response_is_the_simulated_tracking_error():
    """A sinusoidal reference in each function coordinate (its velocity and acceleration the
    exact derivatives): the error follows `reference_response`, H_ref + s H_vel + s^2 H_acc."""
    ctrl = fsmc.Controller(estimator="dob_function", ideal_sensor=True)  # compiled above
    n = int(round((T_SETTLE + T_FIT) / DT))
    t = np.arange(n) * DT
    w = 2 * np.pi * FREQS
    amp = 1e-14  # m: 130 Hz at 1e-14 m takes 7 mN per leg (1e-9 m would saturate)
    phi = amp * np.cos(w[None, :] * t[:, None])  # coordinate c at FREQS[c]
    inv = np.linalg.inv(np.asarray(fsmc.EQ26))
    legs = lambda x: x @ inv.T
    sc = fsmc.Scenario.from_arrays(DT, legs(phi), legs(-w * amp * np.sin(w * t[:, None])),
                                   legs(-w * w * phi), np.zeros((n, 3)), q0=jnp.zeros(3),
                                   qd0=jnp.zeros(3))
    traj = fsmc.simulate(PLANT, fsmc.paper_gains(), sc, controller=ctrl)
    sim = fitted_gains(t, np.asarray(traj.phi - traj.phi_ref)) * AMPLITUDE / amp  # (3, 3)
    model = an.linearize(PLANT, fsmc.paper_gains(), controller=ctrl)
    h = np.asarray(an.reference_response(model, FREQS))  # (n_f, 3 errors, 3 coordinates)
    lin = np.stack([h[c, :, c] for c in range(3)], axis=1)
    scale = np.max(np.abs(lin), axis=1, keepdims=True)
    np.testing.assert_array_less(np.abs(sim - lin) / scale, 1e-6)
    # the sampled derivative channels matter: position alone would be far off at 130 Hz
    pos = np.asarray(an.frequency_response(model, FREQS, inputs=model.names("ref"),
                                           outputs=model.names("error", "output")))
    assert np.max(np.abs(pos[2, :, 2] - lin[:, 2])) > 0.1 * np.max(np.abs(lin[:, 2]))


def test_coulomb_friction_is_linearised_at_rest_as_a_damping():
    """At rest tanh(qd / v_s) has the slope 1 / v_s: the loop with Coulomb friction is the
    loop with the viscous coefficient raised by coulomb / v_s."""
    ctrl = fsmc.Controller(estimator="dob_function", ideal_sensor=True)
    p = fsmc.paper_plant()
    with_coulomb = an.linearize(p, fsmc.paper_gains(), controller=ctrl)
    as_damping = an.linearize(p.replace(coulomb=0.0, viscous=p.viscous + p.coulomb / p.v_s),
                              fsmc.paper_gains(), controller=ctrl)
    for k in "ABCD":
        a, b = np.asarray(getattr(with_coulomb, k)), np.asarray(getattr(as_damping, k))
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.max(np.abs(b)))


def test_noise_input_reproduces_a_noisy_simulation():
    """Sensor noise enters the measurement that ends a sample: a simulation with Gaussian
    position noise (no quantiser) equals the linear model driven by the same draws."""
    n, std = 400, 1e-12  # forces of mN: the smooth saturation is linear to 1e-11
    plant = PLANT.replace(pos_noise=std, gravity_load=0.0)
    ctrl = fsmc.Controller(estimator="dob_function")
    z = np.zeros((n, 3))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, z, q0=jnp.zeros(3), qd0=jnp.zeros(3))
    key = jax.random.key(3)
    traj = fsmc.simulate(plant, fsmc.paper_gains(), sc, controller=ctrl, key=key)
    # the sensor's draws (fsmc.rollout.step: the key's second half, folded with the sample)
    sensor_key = jax.random.split(key)[1]
    noise = std * np.stack([np.asarray(jax.random.normal(jax.random.fold_in(sensor_key, k), (3,)))
                            for k in range(n + 1)])
    model = an.linearize(plant, fsmc.paper_gains(), controller=ctrl)
    A, B, C, D = (np.asarray(getattr(model, k)) for k in "ABCD")
    cols = [model.input_index(name) for name in model.names("noise")]
    x = np.zeros(model.n_states)
    x[[model.states.index(f"q_meas[{i}]") for i in range(3)]] = noise[0]  # q_meas_0 = q_0 + n_0
    rows = [model.output_index(name) for name in model.names("force", "output")]
    force = []
    for k in range(n):
        u = np.zeros(B.shape[1])
        u[cols] = noise[k + 1]  # measured at the end of sample k
        force.append(C[rows] @ x + D[rows] @ u)
        x = A @ x + B @ u
    force = np.array(force)
    sim = np.asarray(traj.force)
    assert np.max(np.abs(sim)) > 1e-4  # the noise does move the force
    np.testing.assert_allclose(force, sim, rtol=0, atol=1e-8 * np.max(np.abs(sim)))


def test_exported_model_has_the_same_response_and_names():
    control = pytest.importorskip("control")
    ctrl = fsmc.Controller(estimator="dob_robot", ideal_sensor=True)
    model = an.linearize(PLANT, fsmc.paper_gains(), controller=ctrl)
    sys_ = model.to_control()
    assert isinstance(sys_, control.StateSpace) and sys_.dt == pytest.approx(DT)
    assert list(sys_.input_labels) == list(model.inputs)
    assert list(sys_.output_labels) == list(model.outputs)
    assert "f_dis[0]" in model.inputs and "error[AM3]" in model.outputs and "ref[z]" in model.inputs
    f = np.array([0.05, 2.0, 40.0, 900.0, 4900.0])
    ours = np.asarray(an.frequency_response(model, f))
    theirs = np.moveaxis(sys_.frequency_response(2 * np.pi * f).complex, -1, 0)
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12 * np.max(np.abs(ours)))
    sub = model.select(inputs=("d_phi[z]",), outputs=("u[z]",))
    np.testing.assert_allclose(np.asarray(an.transfer(model, f, "u[z]", "d_phi[z]")),
                               np.asarray(an.frequency_response(sub, f))[:, 0, 0])


def test_to_control_without_python_control(monkeypatch):
    model = an.LinearModel.from_matrices([[0.5]], [[1.0]], [[1.0]], [[0.0]], 0.1)
    monkeypatch.setitem(sys.modules, "control", None)  # import control -> ImportError
    with pytest.raises(ImportError, match=r'pip install "fsmc\[control\]"'):
        model.to_control()


def test_vmap_over_gain_sets_equals_separate_models():
    ctrl = fsmc.Controller(estimator="dob_robot", ideal_sensor=True)
    plant = PLANT
    many = fsmc.batch_gains(C=[30.0, 100.0], D=[50.0, 300.0], g=[500.0, 1500.0])
    batch = jax.vmap(lambda g: an.linearize(plant, g, controller=ctrl))(many)
    assert batch.A.shape[0] == 2 and batch.batch_shape == (2,)
    p = an.poles(batch)
    assert p.s.shape == (2, 9)
    for b in range(2):
        one = an.linearize(plant, jax.tree_util.tree_map(lambda a: a[b], many), controller=ctrl)
        np.testing.assert_allclose(np.asarray(batch.A[b]), np.asarray(one.A), rtol=0,
                                   atol=1e-12 * np.max(np.abs(np.asarray(one.A))))
        np.testing.assert_allclose(np.sort_complex(np.asarray(p.z[b])),
                                   np.sort_complex(np.asarray(an.poles(one).z)), rtol=1e-10)


# A lead-screw-like transmission (resonance ~549 Hz, damping ratio ~0.01), a 500 Hz current
# loop and a computation delay: the real-axis states (motor side, actuator force, delayed
# commands) are states of the linearisation like the others.
REAL_PLANT = PLANT.replace(load_mass=300.0, coupling_stiffness=3e9, coupling_damping=2e4,
                           actuator_bandwidth=2 * np.pi * 500.0)
REAL_FREQS = np.array([13.0, 130.0, 520.0])  # Hz, one per leg (the last near the resonance)


@pytest.mark.parametrize("estimator, delay, sensor, ideal", [
    ("dob_function", 1, "motor", False), ("dob_robot", 2, "load", True),
    ("none", 3, "load", True), ("dob_robot", 1, "motor", True)])
def test_real_axis_response_is_the_simulated_steady_state(estimator, delay, sensor, ideal):
    # (the ideal sensor on the motor reads the motor side in the linearisation too: the
    # reduced model once read the load there, and called this loop unstable)
    ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=ideal, delay=delay,
                           sensor_location=sensor)
    n = int(round((T_SETTLE + T_FIT) / DT))
    t = np.arange(n) * DT
    f_dis = AMPLITUDE * np.cos(2 * np.pi * REAL_FREQS[None, :] * t[:, None])
    z = np.zeros((n, 3))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, f_dis, q0=jnp.zeros(3), qd0=jnp.zeros(3))
    traj = fsmc.simulate(REAL_PLANT, fsmc.paper_gains(), sc, controller=ctrl)
    y = np.concatenate([np.asarray(traj.phi - traj.phi_ref), np.asarray(traj.force)], axis=1)
    keep = t >= T_SETTLE
    cols = [np.ones(keep.sum())]
    for wi in 2 * np.pi * REAL_FREQS:
        cols += [np.cos(wi * t[keep]), -np.sin(wi * t[keep])]
    coef, *_ = np.linalg.lstsq(np.stack(cols, axis=1), y[keep], rcond=None)
    sim = (coef[1::2] + 1j * coef[2::2]).T / AMPLITUDE  # (6, 3)

    model = an.linearize(REAL_PLANT, fsmc.paper_gains(), controller=ctrl)
    assert sum(s.startswith("F_delay") for s in model.states) == 3 * delay
    assert sum(s.startswith(("q_motor", "qd_motor", "force_actuator")) for s in model.states) == 9
    outs = model.names("error", "output") + model.names("force", "output")
    h = an.frequency_response(model, REAL_FREQS, inputs=model.names("f_dis"), outputs=outs)
    lin = np.stack([np.asarray(h)[i, :, i] for i in range(3)], axis=1)
    scale = np.max(np.abs(lin), axis=1, keepdims=True)
    np.testing.assert_array_less(np.abs(sim - lin) / scale, 1e-6)
    # the delay and the lag are in the loop: without them the response differs
    rigid = an.linearize(PLANT, fsmc.paper_gains(),
                         controller=ctrl.replace(delay=0, sensor_location="motor"))
    h0 = an.frequency_response(rigid, REAL_FREQS, inputs=rigid.names("f_dis"), outputs=outs)
    lin0 = np.stack([np.asarray(h0)[i, :, i] for i in range(3)], axis=1)
    assert np.max(np.abs(lin0 - lin) / scale) > 1e-2


@pytest.mark.parametrize("sensor", ["motor", "load"])
def test_reduced_model_of_an_ideal_sensor_reads_the_sensed_side(sensor):
    """With an ideal sensor the reduced model (q_meas = the sensed positions, not states) has
    the full model's poles: the sensor reads the motor side of a compliant axis where it sits
    there. A one-axis two-inertia plant, whose motor- and load-sensed loops differ."""
    plant = fsmc.Plant.create(mass=[2.0], force_limit=1e6, load_mass=1.0,
                              coupling_stiffness=1e6, coupling_damping=10.0)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.identity(1), ideal_sensor=True,
                           sensor_location=sensor)
    gains = fsmc.Gains.create(1)
    reduced = np.asarray(an.poles(an.linearize(plant, gains, controller=ctrl)).z)
    full = np.asarray(an.poles(an.linearize(plant, gains, controller=ctrl, reduce=False)).z)
    full = full[np.abs(full) > 1e-9]  # the full model's extra (zero) modes of q_meas, qd_meas
    np.testing.assert_allclose(np.sort_complex(reduced), np.sort_complex(full), rtol=1e-9, atol=1e-12)
    # and the loop the simulator runs: motor sensed decays, load sensed grows
    assert (np.max(np.abs(reduced)) < 1) == (sensor == "motor")
