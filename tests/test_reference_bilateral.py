"""Bilateral control (SPEC section 10) against an independent, plain NumPy closed loop.

The reference below is written from the specification: master and slave(s) are axes of
section 1, the operator's hand acts on the master as a two-sided spring-damper pulled along the
hand path (held over the sample, the master's own state inside the RK4 substeps),
``f_env_1 = -(k_h (x_h - x_1) + b_h (x_h' - x_1'))``, a slave touches a one-sided wall of
section 6, and the role map's coordinates have roles: a ``"motion"`` coordinate slides on
eq. 3 (with eq. 13's terms, gated by contact), a ``"force"`` coordinate on
``sigma = Q (phid - phid_ref) - theta + Gamma f_phi`` with no position term (C absent from
eq. 6 too) and ``theta_k = theta_(k-1) + dt K_f (f_ref - f_phi)`` at every sample;
``f_phi = J f_meas`` with an ideal force sensor (the hand's and the wall's forces) or the
reaction-force observer of section 6 (the DOB's estimate less the known loads, friction at
the measured velocity, passed through the DOB's own filter). Python
loops over time and axes, float64, matrix-vector products written out; it shares nothing with
fsmc but the public constructors and `fsmc.simulate` (to compare).

Tolerances (the acceptance's): 1e-10 of each column's peak without contact switching; 1e-6
where the slave hits and leaves a wall (a switch that falls on the other side of a sample by
round-off changes the trajectory at the size of one sample's contact impulse).
"""

from __future__ import annotations

import math

import jax
import numpy as np
import pytest

import fsmc
from test_reference_n_axes import matvec, quantise  # the n-axis reference's plain helpers

DT = 1e-4
N_SAMPLES = 1500
FIELDS = ("q", "qd", "q_meas", "qd_meas", "force", "sigma", "d_hat", "f_env")


def external_force(case, i, q, qd, x_h, v_h):
    """Section 10: the hand's spring-damper on the master (two-sided), section 6's wall on a
    slave (one-sided, exact)."""
    f = 0.0
    if i == 0:
        f += -(case["k_h"] * (x_h - q) + case["b_h"] * (v_h - qd))
    wall = case["walls"].get(i)
    if wall is not None:
        pos, k, c = wall
        p = q - pos
        if p > 0.0:
            f += max(0.0, k * p + c * qd)
    return f


def walls_at(case, k):
    """The walls of sample k: a step in stiffness (sample, factor) multiplies every wall's
    stiffness from that sample on, held over the sample."""
    step = case.get("stiffness_step")
    walls = case.get("walls0", case["walls"])
    if step is None or k < step[0]:
        return walls
    return {i: (pos, k_e * step[1], c) for i, (pos, k_e, c) in walls.items()}


def acceleration(par, case, i, q, qd, force, x_h, v_h):
    return (force - par["viscous"][i] * qd - par["coulomb"][i] * math.tanh(qd / par["v_s"])
            - external_force(case, i, q, qd, x_h, v_h)) / par["mass"][i]


def rk4(par, case, i, q, qd, force, x_h, v_h, dt, n_sub):
    h = dt / n_sub
    for _ in range(n_sub):
        k1x, k1v = qd, acceleration(par, case, i, q, qd, force, x_h, v_h)
        k2x = qd + 0.5 * h * k1v
        k2v = acceleration(par, case, i, q + 0.5 * h * k1x, k2x, force, x_h, v_h)
        k3x = qd + 0.5 * h * k2v
        k3v = acceleration(par, case, i, q + 0.5 * h * k2x, k3x, force, x_h, v_h)
        k4x = qd + h * k3v
        k4v = acceleration(par, case, i, q + h * k3x, k4x, force, x_h, v_h)
        q = q + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        qd = qd + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return q, qd


def reference_loop(par, gains, J, roles, case, x_h, v_h, *, estimator, ideal_sensor,
                   n_sub=1, contact_threshold=0.05, force_sensor="ideal"):
    N, n = len(x_h), J.shape[0]
    dt = DT
    J_inv = np.linalg.inv(J)
    C, Q, D, g, g_v = (gains[k] for k in ("C", "Q", "D", "g", "g_v"))
    Gamma, K_f = gains["Gamma"], gains["K_f"]
    force_role = np.array([r == "force" for r in roles])
    C_eff = np.where(force_role, 0.0, C)  # a force coordinate has no position term
    mn, limit, quantum = par["mass_nominal"], par["force_limit"], par["quantum"]
    out = {f: np.zeros((N, n)) for f in FIELDS + ("theta", "f_meas")}
    q = np.full(n, x_h[0])
    qd = np.zeros(n)
    q_meas = q.copy() if ideal_sensor else np.array([quantise(v, quantum) for v in q])
    qd_meas = qd.copy()
    a_v = np.exp(-g_v * dt)
    a = np.exp(-g * dt)
    L = (1.0 - a) / dt  # the "exact" observer form (the default)
    if estimator == "dob_function":
        z = L * matvec(J, qd_meas)
    elif estimator == "dob_robot":
        z = L * mn * qd_meas
    else:
        z = np.zeros(n)
    force_prev, sigma_prev, theta = np.zeros(n), None, np.zeros(n)
    z_load = np.zeros(n)  # the reaction-force observer's filtered model of the known loads
    for k in range(N):
        case = dict(case, walls=walls_at(case, k))
        f_true = np.array([external_force(case, i, q[i], qd[i], x_h[k], v_h[k]) for i in range(n)])
        if force_sensor == "observer":
            # section 6's reaction-force observer: the DOB's estimate less the modelled loads
            # (friction at the measured velocity) passed through the DOB's own filter
            if estimator == "dob_robot":
                f_meas = (z - L * mn * qd_meas) - z_load
            else:
                f_meas = mn * matvec(J_inv, (z - L * matvec(J, qd_meas)) - z_load)
        else:
            f_meas = f_true
        in_contact = sum(f_meas) > contact_threshold
        f_phi_all = matvec(J, f_meas)
        for c in range(n):
            if force_role[c]:  # every sample
                theta[c] = theta[c] + dt * K_f[c] * (0.0 - f_phi_all[c])
            elif in_contact:
                theta[c] = theta[c] + dt * K_f[c] * (0.0 - f_phi_all[c])
            else:
                theta[c] = 0.0
        f_phi = np.where(force_role | in_contact, f_phi_all, 0.0)
        phi, phid = matvec(J, q_meas), matvec(J, qd_meas)
        sigma = C_eff * phi + Q * phid - theta + Gamma * f_phi
        psi = D * sigma
        phidd_des = -(C_eff * phid + psi) / Q
        d_hat_axes = np.zeros(n)
        if estimator == "previous":
            if sigma_prev is None:
                sigma_prev = sigma
            u = matvec(J, force_prev / mn) - ((sigma - sigma_prev) / dt + psi) / Q
        elif estimator == "dob_function":
            d_hat = z - L * phid
            u = phidd_des + d_hat
            d_hat_axes = mn * matvec(J_inv, d_hat)
        elif estimator == "dob_robot":
            d_hat_axes = z - L * mn * qd_meas
            u = phidd_des + matvec(J, d_hat_axes / mn)
        else:
            u = phidd_des
        cmd = mn * matvec(J_inv, u)
        force = np.array([limit[i] * math.tanh(cmd[i] / limit[i]) for i in range(n)])
        if force_sensor == "observer":
            load = np.array([par["viscous"][i] * qd_meas[i]
                             + par["coulomb"][i] * math.tanh(qd_meas[i] / par["v_s"])
                             for i in range(n)])
            own = load if estimator == "dob_robot" else matvec(J, load / mn)
            z_load = a * z_load + (1.0 - a) * own
        if estimator == "dob_function":
            z = a * z + (1.0 - a) * (matvec(J, force / mn) + L * phid)
        elif estimator == "dob_robot":
            z = a * z + (1.0 - a) * (force + L * mn * qd_meas)
        row = dict(q=q, qd=qd, q_meas=q_meas, qd_meas=qd_meas, force=force, sigma=sigma,
                   d_hat=d_hat_axes, f_env=f_true, theta=theta, f_meas=f_meas)
        for f, v in row.items():
            out[f][k] = v
        nxt = [rk4(par, case, i, q[i], qd[i], force[i], x_h[k], v_h[k], dt, n_sub)
               for i in range(n)]
        q_next = np.array([v[0] for v in nxt])
        qd_next = np.array([v[1] for v in nxt])
        if ideal_sensor:
            q_meas_next, qd_meas_next = q_next.copy(), qd_next.copy()
        else:
            q_meas_next = np.array([quantise(v, quantum) for v in q_next])
            qd_meas_next = a_v * qd_meas + (1.0 - a_v) * (q_meas_next - q_meas) / dt
        q, qd, q_meas, qd_meas = q_next, qd_next, q_meas_next, qd_meas_next
        force_prev, sigma_prev = force, sigma
    return out


def hand_signal(kind, N):
    """The hand path and its velocity (exact derivatives): a push of 4 mm (minimum jerk over
    60 ms), or a sinusoidal exploration of 2 mm at 8 Hz."""
    t = np.arange(N) * DT
    if kind == "push":
        T, t0, depth = 0.06, 0.01, 4e-3
        u = np.clip((t - t0) / T, 0.0, 1.0)
        x = depth * (10 * u**3 - 15 * u**4 + 6 * u**5)
        v = np.where((t > t0) & (t < t0 + T), depth * (30 * u**2 - 60 * u**3 + 30 * u**4) / T, 0.0)
        return x, v
    w = 2 * np.pi * 8.0
    return 2e-3 * np.sin(w * t), 2e-3 * w * np.cos(w * t)


BILATERAL = ((1.0, -1.0), (1.0, 1.0))
MULTILATERAL = ((1.0, -1.0, 0.0), (1.0, 0.0, -1.0), (1.0, 1.0, 1.0))  # one master, two slaves

CASES = {
    # the measured path without a quantiser (the velocity filter only): with one, the true
    # state inside a quantum cell feeds back only through the hand's force, and round-off then
    # grows by about 80 /s, to 1e-10 after 0.15 s (the quantised cases are those with walls)
    "free-exploration-dob_function-filtered": dict(
        J=BILATERAL, hand="sine", walls={}, estimator="dob_function", ideal=False, quantum=0.0,
        tol=1e-10),
    "free-exploration-previous-ideal": dict(
        J=BILATERAL, hand="sine", walls={}, estimator="previous", ideal=True, tol=1e-10),
    "soft-wall-dob_robot-quantised": dict(
        J=BILATERAL, hand="push", walls={1: (2e-3, 2e3, 5.0)}, estimator="dob_robot",
        ideal=False, tol=1e-6),
    "stiff-wall-none-ideal-nsub2": dict(
        J=BILATERAL, hand="push", walls={1: (2e-3, 5e4, 5.0)}, estimator="none", ideal=True,
        n_sub=2, tol=1e-6),
    "free-exploration-observer-dob_function-filtered": dict(
        J=BILATERAL, hand="sine", walls={}, estimator="dob_function", ideal=False, quantum=0.0,
        force_sensor="observer", tol=1e-10),
    "soft-wall-observer-dob_robot-quantised": dict(
        J=BILATERAL, hand="push", walls={1: (2e-3, 2e3, 5.0)}, estimator="dob_robot",
        ideal=False, force_sensor="observer", tol=1e-6),
    # a wall 25 times stiffer from sample 700 on, in contact (the slave is pushed back out)
    "stiffness-step-dob_function-quantised": dict(
        J=BILATERAL, hand="push", walls={1: (2e-3, 2e3, 5.0)}, stiffness_step=(700, 25.0),
        estimator="dob_function", ideal=False, tol=1e-6),
    "multilateral-two-walls-dob_function": dict(
        J=MULTILATERAL, hand="push", walls={1: (2e-3, 2e3, 5.0), 2: (2.05e-3, 2e3, 5.0)},
        estimator="dob_function", ideal=False, tol=1e-6),
}


def case_records(case):
    n = len(case["J"])
    rng = np.random.default_rng(abs(hash(tuple(case["walls"]))) % 1000 + n)
    par = dict(mass=rng.uniform(0.4, 0.8, n), mass_nominal=rng.uniform(0.4, 0.8, n),
               viscous=rng.uniform(0.5, 3.0, n), coulomb=rng.uniform(0.0, 0.5, n),
               force_limit=np.full(n, 40.0), v_s=1e-3, quantum=case.get("quantum", 1e-7))
    roles = ("motion",) * (n - 1) + ("force",)
    gains = dict(C=np.full(n, 250.0), Q=np.full(n, 1.0), D=np.full(n, 900.0),
                 g=np.linspace(800.0, 1100.0, n), g_v=np.full(n, 3000.0),
                 Gamma=np.where(np.arange(n) == n - 1, 0.02, 0.0),
                 K_f=np.where(np.arange(n) == n - 1, 5.0, 0.0))
    case = dict(case, k_h=400.0, b_h=8.0, walls0=case["walls"])
    return n, par, roles, gains, case


def run_fsmc(case, n, par, roles, gains, x_h, v_h):
    plant = fsmc.Plant.create(**{k: par[k] for k in ("mass", "mass_nominal", "viscous", "coulomb",
                                                     "force_limit", "v_s", "quantum")})
    g = fsmc.Gains.create(n, **gains)
    ctrl = fsmc.Controller(estimator=case["estimator"], ideal_sensor=case["ideal"],
                           function_map=fsmc.FunctionMap.linear(case["J"]), roles=roles,
                           force_sensor=case.get("force_sensor", "ideal"))
    z = np.zeros((len(x_h), n))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, z, n_sub=case.get("n_sub", 1),
                                   q0=np.full(n, x_h[0]), qd0=0.0, hand_path=x_h,
                                   hand_velocity=v_h)
    walls = case["walls"]
    env = None
    if walls:
        env = fsmc.Environment.create(
            position=[walls[i][0] if i in walls else 1.0 for i in range(n)],
            stiffness=[walls[i][1] if i in walls else 0.0 for i in range(n)],
            damping=[walls[i][2] if i in walls else 0.0 for i in range(n)])
    if "stiffness_step" in case:
        k0, factor = case["stiffness_step"]
        sc = sc.with_stiffness_step(k0 * DT, factor)
    op = fsmc.Operator.create(stiffness=case["k_h"], damping=case["b_h"])
    return fsmc.simulate(plant, g, sc, controller=ctrl, environment=env, operator=op)


@pytest.mark.parametrize("name", sorted(CASES))
def test_simulate_matches_numpy_reference(name):
    assert jax.config.jax_enable_x64
    n, par, roles, gains, case = case_records(CASES[name])
    x_h, v_h = hand_signal(case["hand"], N_SAMPLES)
    ref = reference_loop(par, gains, np.asarray(case["J"], float), roles, case, x_h, v_h,
                         estimator=case["estimator"], ideal_sensor=case["ideal"],
                         n_sub=case.get("n_sub", 1),
                         force_sensor=case.get("force_sensor", "ideal"))
    traj = run_fsmc(case, n, par, roles, gains, x_h, v_h)
    assert not bool(traj.diverged)
    for field in FIELDS:
        got, want = np.asarray(getattr(traj, field)), ref[field]
        scale = np.maximum(np.abs(want).max(axis=0), 1e-30)
        err = (np.abs(got - want) / scale).max()
        assert err < case["tol"], f"{name}: {field} relative error {err:.3g}"
    # the cases do what they are meant to: the hand pulls, walls are hit and the pair follows
    assert np.abs(ref["f_env"][:, 0]).max() > 0.05
    for i in case["walls"]:
        assert ref["f_env"][:, i].max() > 0.2, f"{name}: axis {i} never presses its wall"
    assert np.abs(ref["theta"][:, -1]).max() > 0.0  # the force coordinate's loop runs
    assert np.abs(ref["q"][:, 0]).max() > 1e-3  # the master moves by millimetres
    if "stiffness_step" in case:  # the step falls in contact: the wall's force jumps
        k0, factor = case["stiffness_step"]
        before, after = ref["f_env"][k0 - 1, 1], ref["f_env"][k0, 1]
        assert before > 0.2 and after > 0.5 * factor * before, (before, after)
    if case.get("force_sensor") == "observer":  # an estimate (the nominal masses differ
        # from the true ones here), not the true force: the observer's path is the one run
        err = np.abs(ref["f_meas"] - ref["f_env"]).max() / np.abs(ref["f_env"]).max()
        assert err > 1e-4, err
