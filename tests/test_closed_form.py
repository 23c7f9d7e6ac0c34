"""The closed loop against closed forms: eq. 7's poles and the DOB's first-order response."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc import analysis as an
from helpers import exact_plant, hold_scenario

ESTIMATORS = ("previous", "dob_function", "dob_robot", "none")


def eq7_error(t, e0, C, Q, D):
    """Error of C e + Q ed = sigma with sigma_dot = -D sigma, from e(0) = e0, ed(0) = 0.

    sigma(t) = C e0 exp(-D t);  ed = -(C/Q) e + sigma/Q  =>
    e(t) = e0 exp(-l t) + (C e0 / Q) (exp(-D t) - exp(-l t)) / (l - D),  l = C/Q.
    """
    lam = C / Q
    return e0 * np.exp(-lam * t) + (C * e0 / Q) * (np.exp(-D * t) - np.exp(-lam * t)) / (lam - D)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_eq7_poles_from_initial_offset(estimator):
    # Distinct per-coordinate gains so a mix-up between coordinates or poles would show.
    C, Q, D = np.array([30.0, 20.0, 45.0]), np.array([1.0, 0.5, 2.0]), np.array([50.0, 80.0, 35.0])
    gains = fsmc.paper_gains().replace(C=C, Q=Q, D=D)
    q0 = np.array([1.0e-6, 0.4e-6, -0.7e-6])
    n = 3000
    sc = hold_scenario(n, q0=q0)
    ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=True, saturation="hard")
    traj = fsmc.simulate(exact_plant(), gains, sc, controller=ctrl)
    e = np.asarray(traj.phi - traj.phi_ref)
    t = np.asarray(traj.t)[:, None]
    e0 = np.asarray(fsmc.EQ26) @ q0
    expected = eq7_error(t, e0[None, :], C, Q, D)
    # Discretisation (ZOH at dt = 1e-4 against poles up to 80/s) costs O(D dt) ~ 1e-2
    # relative; a wrong pole (e.g. D swapped between coordinates) costs O(1).
    scale = np.abs(e0)[None, :]
    assert np.max(np.abs(e - expected) / scale) < 1.5e-2
    # and the decay really happened (the comparison is not trivially met)
    assert np.all(np.abs(e[-1]) < 0.05 * np.abs(e0))


def test_eq7_fails_for_wrong_pole():
    """The closed form separates D from the observed decay: the test above can fail."""
    gains = fsmc.paper_gains()
    q0 = np.array([1.0e-6, 0.0, 0.0])
    sc = hold_scenario(3000, q0=q0)
    ctrl = fsmc.Controller(ideal_sensor=True, saturation="hard")
    traj = fsmc.simulate(exact_plant(), gains, sc, controller=ctrl)
    e = np.asarray(traj.phi - traj.phi_ref)[:, 0]
    t = np.asarray(traj.t)
    wrong = eq7_error(t, 1e-6, 30.0, 1.0, 40.0)
    assert np.max(np.abs(e - wrong)) / 1e-6 > 3e-2


@pytest.mark.parametrize("estimator", ("dob_function", "dob_robot"))
def test_dob_step_response_is_first_order(estimator):
    """A leg-force disturbance step is estimated as g/(s+g): d_hat(t) = f (1 - exp(-g t))."""
    g = np.array([500.0, 300.0, 200.0])
    gains = fsmc.paper_gains().replace(g=g)
    n, k0 = 1500, 100
    f = np.zeros((n, 3))
    step = np.array([3.0, -1.0, 2.0])  # N per leg
    f[k0:] = step
    sc = hold_scenario(n, f_dis=f)
    ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=True, saturation="hard")
    traj = fsmc.simulate(exact_plant(), gains, sc, controller=ctrl)
    t = np.asarray(traj.t)
    # The step acts from t0 = k0 dt; the estimate seen at sample k is filtered up to k.
    tau = np.clip(t - k0 * 1e-4, 0.0, None)[:, None]
    if estimator == "dob_robot":
        # per leg: each leg's force filtered at its own bandwidth
        expected = step[None, :] * (1.0 - np.exp(-g[None, :] * tau))
    else:
        # per function coordinate: filter Tm f/m at g_j, map back with m inv(Tm)
        T = np.asarray(fsmc.EQ26)
        d_phi = T @ step
        expected = (np.linalg.inv(T) @ (d_phi[:, None] * (1.0 - np.exp(-g[:, None] * tau.T)))).T
    d_hat = np.asarray(traj.d_hat)
    # One sample of lag at g dt = 0.05 bounds the discrepancy at ~5 % of the step.
    err = np.max(np.abs(d_hat - expected)) / np.max(np.abs(step))
    assert err < 0.06
    # settled: within 0.5 % after 10 time constants of the slowest bandwidth
    late = t > k0 * 1e-4 + 10.0 / g.min()
    np.testing.assert_allclose(d_hat[late], np.broadcast_to(step, d_hat[late].shape), atol=0.005 * 3)


def test_dob_rejects_disturbance_that_acceleration_control_does_not():
    gains = fsmc.paper_gains()
    n = 3000
    f = np.full((n, 3), 2.0)
    sc = hold_scenario(n, f_dis=f)
    plant = exact_plant()
    run = lambda est: fsmc.simulate(plant, gains, sc, controller=fsmc.Controller(estimator=est, ideal_sensor=True))
    e_dob = float(fsmc.metrics.max_error(run("dob_function")))
    e_none = float(fsmc.metrics.max_error(run("none")))
    # "none": the z coordinate's error is the sampled-data closed form of eq. 7 driven by
    # d_phi = 3 f / m (fsmc.analysis.compare.eq7_sampled_matrices), sample by sample, and
    # tends to the steady error 3 f / (m C D) with Q = 1 (sampling leaves the steady state)
    m = float(plant.mass_nominal[0])
    steady = 3 * 2.0 / (m * 30.0 * 50.0)
    A, B, Cy, _ = an.compare.eq7_sampled_matrices(30.0, 1.0, 50.0, 1e-4)
    x, want = np.zeros(2), np.zeros(n)
    for k in range(n):
        want[k] = -(Cy @ x)[0]
        x = A @ x + B[:, 0] * (3 * 2.0 / m)
    traj = run("none")
    got = -np.asarray(traj.phi - traj.phi_ref)[:, 0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * steady)  # measured: 7e-14
    # the transient left after 0.3 s at the slower pole -C: about exp(-0.3 C) = 1.2e-4
    np.testing.assert_allclose(got[-1], steady, rtol=5 * np.exp(-0.3 * 30.0))
    assert e_dob < 0.1 * e_none
