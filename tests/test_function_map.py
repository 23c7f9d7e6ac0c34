"""Role maps Phi(q) (docs/model.md sec. 3; paper sec. 3, eqs. 15, 20-26) against closed forms and an
independent plain closed loop.

- A map whose Jacobian is rank-deficient gives no unique control (rank(Q_Phi J) = n fails)
  and is rejected with a `ValueError` that states the rank.
- A full-rank linear map other than eq. 26, and a nonlinear map (Jacobian by `jax.jacfwd`,
  the ``Jdot qd`` term by nested `jax.jvp`), each drive the closed loop exactly as a plain
  NumPy loop written here from the specification, with the map's Jacobian and curvature
  written out by hand, including contact with the interaction terms of eq. 13.
"""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import fsmc

DT = 1e-4
N_STEPS = 1500
EQ26 = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 0.0, -1.0]])

# A full-rank linear map other than eq. 26 (det = 1): mean height, the tilt eps12 and the
# height of leg 3 against the mean of legs 1 and 2.
OTHER = np.array([[1 / 3, 1 / 3, 1 / 3], [1.0, -1.0, 0.0], [0.5, 0.5, -1.0]])

# A nonlinear map: eq. 26 plus quadratic terms, with L = 10 um so that at the micrometre
# strokes used here the Jacobian moves by some 20-40 % from its value at q = 0.
L = 1e-5


def phi_nl(q):
    """Phi(q): [q1 + q2 + q3 + q3^2/L,  q1 - q2 + q1 q2/L,  q1 - q3 + q1^2/(2L)]."""
    return jnp.stack([q[0] + q[1] + q[2] + q[2] ** 2 / L,
                      q[0] - q[1] + q[0] * q[1] / L,
                      q[0] - q[2] + q[0] ** 2 / (2 * L)])


def phi_nl_np(q):
    return np.array([q[0] + q[1] + q[2] + q[2] ** 2 / L,
                     q[0] - q[1] + q[0] * q[1] / L,
                     q[0] - q[2] + q[0] ** 2 / (2 * L)])


def jac_nl(q):
    """dPhi/dq of `phi_nl`, by hand."""
    return np.array([[1.0, 1.0, 1.0 + 2 * q[2] / L],
                     [1.0 + q[1] / L, -1.0 + q[0] / L, 0.0],
                     [1.0 + q[0] / L, 0.0, -1.0]])


def curv_nl(q, qd):
    """Jdot(q, qd) qd = qd^T Hess(Phi_i) qd per row, by hand (constant Hessians)."""
    return np.array([2 * qd[2] ** 2 / L, 2 * qd[0] * qd[1] / L, qd[0] ** 2 / L])


# --- rank (paper sec. 3: rank(Q_Phi J) = n) ----------------------------------------------


def test_three_rotations_are_rejected_naming_rank_2():
    """eps12, eps13, eps23 together: eps23 = eps13 - eps12, so they span a plane only and
    leave the translation uncontrolled."""
    rotations = [[1, -1, 0], [1, 0, -1], [0, 1, -1]]
    assert np.linalg.matrix_rank(np.array(rotations, dtype=float)) == 2
    with pytest.raises(ValueError, match=r"rank 2\b") as info:
        fsmc.FunctionMap.linear(rotations)
    assert "rank 3" in str(info.value)  # it also says what is needed


@pytest.mark.parametrize("matrix, rank", [
    ([[1, 1, 1], [2, 2, 2], [-1, -1, -1]], 1),  # three multiples of the translation
    ([[1, 1, 1], [1, -1, 0], [2, 0, 1]], 2),  # row 3 = row 1 + row 2
    ([[0, 0, 0], [0, 0, 0], [0, 0, 0]], 0),
])
def test_rank_deficient_linear_maps_state_their_rank(matrix, rank):
    with pytest.raises(ValueError, match=rf"rank {rank}\b"):
        fsmc.FunctionMap.linear(matrix)


def test_nonsquare_or_nonfinite_maps_are_rejected():
    with pytest.raises(ValueError, match=r"shape"):
        fsmc.FunctionMap.linear([[1, 1, 1], [1, -1, 0]])
    with pytest.raises(ValueError, match=r"finite"):
        fsmc.FunctionMap.linear([[1, 1, 1], [1, -1, 0], [1, 0, math.nan]])


def test_nonlinear_map_singular_at_q0_is_rejected_before_simulating():
    """Phi = [sum q, (q1 - q2)^3, (q1 - q3)^3] has rank 1 at q0 = 0 (cubes have zero slope)."""
    fm = fsmc.FunctionMap.nonlinear(
        lambda q: jnp.stack([q[0] + q[1] + q[2], (q[0] - q[1]) ** 3, (q[0] - q[2]) ** 3]))
    z = np.zeros((10, 3))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, z)
    with pytest.raises(ValueError, match=r"rank 1\b"):
        fsmc.simulate(fsmc.paper_plant(), fsmc.paper_gains(), sc,
                      controller=fsmc.Controller(function_map=fm))
    # away from the singular point the same map is accepted
    fm.check_rank_at(jnp.array([1e-6, -1e-6, 2e-6]))


# --- the map's pieces against closed forms -----------------------------------------------


def test_linear_map_pieces_match_numpy():
    fm = fsmc.FunctionMap.linear(OTHER)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, qd, qdd, u = (rng.normal(size=3) * 1e-6 for _ in range(4))
        j = jnp.asarray
        # a dot product of n terms is exact to n*eps*sum|a_i b_i| (summation order may differ)
        bound = lambda v: 3 * np.finfo(float).eps * (np.abs(OTHER) @ np.abs(v))
        np.testing.assert_array_less(np.abs(fm.phi(j(q)) - OTHER @ q), bound(q) + 1e-300)
        np.testing.assert_allclose(fm.jacobian(j(q)), OTHER, rtol=0, atol=0)
        np.testing.assert_array_less(np.abs(fm.velocity(j(q), j(qd)) - OTHER @ qd), bound(qd) + 1e-300)
        np.testing.assert_array_less(np.abs(fm.acceleration(j(q), j(qd), j(qdd)) - OTHER @ qdd),
                                     bound(qdd) + 1e-300)
        np.testing.assert_array_equal(fm.curvature(j(q), j(qd)), 0.0)
        np.testing.assert_allclose(fm.to_robot(j(q), j(u)), np.linalg.solve(OTHER, u),
                                   rtol=1e-12, atol=1e-24)


def test_nonlinear_map_jacobian_and_curvature_match_hand_derivatives():
    fm = fsmc.FunctionMap.nonlinear(phi_nl)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-3e-6, 3e-6, 3)
        qd = rng.uniform(-1e-4, 1e-4, 3)
        qdd = rng.uniform(-1e-2, 1e-2, 3)
        u = rng.normal(size=3)
        jq = jnp.asarray(q)
        np.testing.assert_allclose(fm.phi(jq), phi_nl_np(q), rtol=1e-14)
        np.testing.assert_allclose(fm.jacobian(jq), jac_nl(q), rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(fm.velocity(jq, jnp.asarray(qd)), jac_nl(q) @ qd, rtol=1e-12)
        np.testing.assert_allclose(fm.curvature(jq, jnp.asarray(qd)), curv_nl(q, qd), rtol=1e-12)
        np.testing.assert_allclose(fm.acceleration(jq, jnp.asarray(qd), jnp.asarray(qdd)),
                                   jac_nl(q) @ qdd + curv_nl(q, qd), rtol=1e-12)
        np.testing.assert_allclose(fm.to_robot(jq, jnp.asarray(u)), np.linalg.solve(jac_nl(q), u),
                                   rtol=1e-10)


def test_nonlinear_map_on_lanes_of_a_two_axis_batch_matches_each_point():
    """The loop's lanes carry the batch's shape ((B, K) in a sweep), and lanes of different
    shapes broadcast: each entry of every method equals the hand derivatives at that point."""
    fm = fsmc.FunctionMap.nonlinear(phi_nl)
    rng = np.random.default_rng(2)
    shapes = ((4, 1), (1, 3), (4, 3))  # q's lanes, broadcasting to (4, 3)
    q = tuple(rng.uniform(-3e-6, 3e-6, s) for s in shapes)
    qd = tuple(rng.uniform(-1e-4, 1e-4, (4, 3)) for _ in range(3))
    qdd = tuple(rng.uniform(-1e-2, 1e-2, (1, 3)) for _ in range(3))
    u = tuple(rng.normal(size=(4, 1)) for _ in range(3))
    lanes = lambda x: tuple(jnp.asarray(v) for v in x)
    got = dict(phi=fm.phi(lanes(q)), velocity=fm.velocity(lanes(q), lanes(qd)),
               curvature=fm.curvature(lanes(q), lanes(qd)),
               acceleration=fm.acceleration(lanes(q), lanes(qd), lanes(qdd)),
               to_robot=fm.to_robot(lanes(q), lanes(u)))
    for name, out in got.items():
        assert len(out) == 3 and all(np.shape(v) == (4, 3) for v in out), name
    at = lambda x, i, j: np.array([np.broadcast_to(v, (4, 3))[i, j] for v in x])
    for i in range(4):
        for j in range(3):
            qi, qdi, qddi, ui = at(q, i, j), at(qd, i, j), at(qdd, i, j), at(u, i, j)
            want = dict(phi=phi_nl_np(qi), velocity=jac_nl(qi) @ qdi, curvature=curv_nl(qi, qdi),
                        acceleration=jac_nl(qi) @ qddi + curv_nl(qi, qdi),
                        to_robot=np.linalg.solve(jac_nl(qi), ui))
            for name, w in want.items():
                np.testing.assert_allclose(at(got[name], i, j), w, rtol=1e-10, atol=1e-22,
                                           err_msg=f"{name} [{i}, {j}]")


def test_nonlinear_acceleration_is_the_second_time_derivative_of_phi():
    """d^2/dt^2 Phi(q + qd t + qdd t^2/2) at t = 0 by a central difference of the NumPy map:
    J qdd + Jdot qd, the curvature term included (without it the difference is ~1e-3)."""
    fm = fsmc.FunctionMap.nonlinear(phi_nl)
    q, qd, qdd = np.array([1e-6, -2e-6, 1.5e-6]), np.array([3e-3, 2e-3, -4e-3]), np.array([1.0, -2.0, 0.5])
    path = lambda t: phi_nl_np(q + qd * t + 0.5 * qdd * t * t)
    h = 1e-6  # phi(path(t)) is quartic in t: the difference's error is ~ (6 qdd^2/L) h^2/12
    fd = (path(h) - 2 * path(0.0) + path(-h)) / (h * h)
    got = np.asarray(fm.acceleration(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)))
    np.testing.assert_allclose(got, fd, rtol=1e-6)
    assert np.max(np.abs(curv_nl(q, qd))) > 1e-3 * np.max(np.abs(got))  # the term matters


# --- closed loop through a general map against a plain NumPy loop --------------------------


def contact_np(pos, k, c, q, qd):
    """Section 6: max(0, k p + c qd) where p = q - pos > 0, else 0, per leg."""
    out = np.zeros(3)
    for i in range(3):
        p = q[i] - pos[i]
        if p > 0:
            out[i] = max(0.0, k[i] * p + c[i] * qd[i])
    return out


def plain_loop(par, gains, sig, env, phi, jac, curv, *, estimator, threshold, discretisation):
    """The closed loop of docs/model.md sections 1, 3, 4 and 6 through the map (phi, jac, curv):
    ideal position and force sensors, linear reaching, hard saturation. Rows as `Trajectory`.
    The observer's velocity gain is L = g ("sampled") or (1 - exp(-g dt))/dt ("exact").
    """
    C, Q, D, g = gains["C"], gains["Q"], gains["D"], gains["g"]
    Gamma, K_f = gains["Gamma"], gains["K_f"]
    mn, lim = par["mass_nominal"], par["force_limit"]
    pos, k_env, c_env = env
    n = sig["q_ref"].shape[0]
    out = {f: np.zeros((n, 3)) for f in ("q", "force", "sigma", "d_hat", "phi", "f_env")}
    q, qd = sig["q_ref"][0].copy(), sig["qd_ref"][0].copy()
    a = np.exp(-g * DT)
    L = g if discretisation == "sampled" else (1.0 - a) / DT
    z = L * (jac(q) @ qd) if estimator == "dob_function" else L * mn * qd
    theta = np.zeros(3)

    def accel(x, v, force, f_dis):
        fr = par["viscous"] * v + par["coulomb"] * np.tanh(v / par["v_s"])
        return (force - fr - par["gravity_load"] - f_dis - contact_np(pos, k_env, c_env, x, v)) / par["mass"]

    for step in range(n):
        r, rd, rdd = sig["q_ref"][step], sig["qd_ref"][step], sig["qdd_ref"][step]
        jq = jac(q)
        phid = jq @ qd
        if estimator == "dob_function":
            d_phi = z - L * phid
            d_f = mn * np.linalg.solve(jq, d_phi)
        else:
            d_f = z - L * mn * qd
            d_phi = jq @ (d_f / mn)
        f_meas = contact_np(pos, k_env, c_env, q, qd)
        touching = f_meas.sum() > threshold
        f_phi = jq @ f_meas if touching else np.zeros(3)
        theta = theta + DT * K_f * (sig["f_ref"][step] - f_phi) if touching else np.zeros(3)
        e = phi(q) - phi(r)
        ed = phid - jac(r) @ rd
        sigma = C * e + Q * ed - theta + Gamma * f_phi
        phidd_ref = jac(r) @ rdd + curv(r, rd)
        u = phidd_ref - (C * ed + D * sigma) / Q + d_phi
        cq = curv(q, qd)
        force = np.clip(mn * np.linalg.solve(jq, u - cq), -lim, lim)
        if estimator == "dob_function":
            z = a * z + (1 - a) * (jq @ (force / mn) + cq + L * phid)
        else:
            z = a * z + (1 - a) * (force + L * mn * qd)
        for name, v in (("q", q), ("force", force), ("sigma", sigma), ("d_hat", d_f),
                        ("phi", phi(q)), ("f_env", f_meas)):
            out[name][step] = v
        f_dis = sig["f_dis"][step]
        k1x, k1v = qd, accel(q, qd, force, f_dis)
        k2x, k2v = qd + 0.5 * DT * k1v, accel(q + 0.5 * DT * k1x, qd + 0.5 * DT * k1v, force, f_dis)
        k3x, k3v = qd + 0.5 * DT * k2v, accel(q + 0.5 * DT * k2x, qd + 0.5 * DT * k2v, force, f_dis)
        k4x, k4v = qd + DT * k3v, accel(q + DT * k3x, qd + DT * k3v, force, f_dis)
        q = q + DT / 6 * (k1x + 2 * k2x + 2 * k3x + k4x)
        qd = qd + DT / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return out


def signals():
    """Legs ramp at different speeds onto a tilted surface (so every coordinate moves and
    the rotations carry force), with a held disturbance and a z force reference of 6 N."""
    t = np.arange(N_STEPS) * DT
    speed = np.array([1.0e-4, 1.3e-4, 0.8e-4])
    target = np.array([4e-6, 4.5e-6, 3.5e-6])
    q_ref = np.minimum(speed[None, :] * t[:, None], target[None, :])
    qd_ref = np.where(speed[None, :] * t[:, None] < target[None, :], speed[None, :], 0.0)
    rng = np.random.default_rng(4)
    f_dis = np.repeat(rng.normal(0.0, 0.5, (N_STEPS // 10, 3)), 10, axis=0)
    f_ref = np.zeros((N_STEPS, 3))
    f_ref[:, 0] = 6.0
    return dict(q_ref=q_ref, qd_ref=qd_ref, qdd_ref=np.zeros_like(q_ref), f_dis=f_dis, f_ref=f_ref)


MAPS = {
    "other-linear": (fsmc.FunctionMap.linear(OTHER), lambda q: OTHER @ q, lambda q: OTHER,
                     lambda q, qd: np.zeros(3)),
    "nonlinear": (fsmc.FunctionMap.nonlinear(phi_nl), phi_nl_np, jac_nl, curv_nl),
}


@pytest.mark.parametrize("map_name, estimator, discretisation", [
    ("other-linear", "dob_function", "exact"), ("other-linear", "dob_robot", "exact"),
    ("nonlinear", "dob_function", "exact"), ("nonlinear", "dob_robot", "exact"),
    ("nonlinear", "dob_function", "sampled"), ("nonlinear", "dob_robot", "sampled")])
def test_closed_loop_through_a_general_map_matches_plain_loop(map_name, estimator, discretisation):
    fm, phi, jac, curv = MAPS[map_name]
    plant = fsmc.paper_plant()
    gains = fsmc.paper_gains(C=[30.0, 40.0, 25.0], D=[50.0, 60.0, 45.0], g=[500.0, 300.0, 700.0],
                             Gamma=[2e-6, 5e-6, 3e-6], K_f=[1e-4, 2e-4, 1.5e-4])
    env = (np.array([2.0e-6, 2.5e-6, 1.5e-6]), np.array([1e6, 2e6, 5e5]), np.array([1e3, 2e3, 5e2]))
    threshold = 0.05
    sig = signals()
    ctrl = fsmc.Controller(estimator=estimator, ideal_sensor=True, saturation="hard",
                           function_map=fm, contact_threshold=threshold,
                           dob_discretisation=discretisation)
    sc = fsmc.Scenario.from_arrays(DT, sig["q_ref"], sig["qd_ref"], sig["qdd_ref"], sig["f_dis"],
                                   f_ref=sig["f_ref"])
    tr = fsmc.simulate(plant, gains, sc, controller=ctrl,
                       environment=fsmc.Environment.create(*env))
    par = {k: np.asarray(getattr(plant, k)) for k in
           ("mass", "mass_nominal", "viscous", "coulomb", "gravity_load", "force_limit")}
    par["v_s"] = float(plant.v_s)
    gn = {k: np.asarray(getattr(gains, k)) for k in ("C", "Q", "D", "g", "Gamma", "K_f")}
    want = plain_loop(par, gn, sig, env, phi, jac, curv, estimator=estimator, threshold=threshold,
                      discretisation=discretisation)
    assert not bool(tr.diverged)
    # the run exercises what it is meant to: contact on every leg, theta and Gamma acting
    assert np.all(want["f_env"][-1] > 0.5)
    assert np.all(np.abs(gn["Gamma"] * (jac(want["q"][-1]) @ want["f_env"][-1])) > 1e-6)
    if map_name == "nonlinear":
        assert np.max(np.abs(jac(want["q"][-1]) - jac(np.zeros(3)))) > 0.2
    for field in want:
        got = np.asarray(getattr(tr, field))
        scale = np.maximum(np.max(np.abs(want[field]), axis=0), 1e-300)
        err = np.max(np.abs(got - want[field]) / scale)
        # same formulas in another order: differences stay at round-off (~1e-13 measured)
        assert err < 1e-9, f"{field}: relative difference {err:.2e}"


@pytest.mark.parametrize("n", (1, 2, 3, 5, 12))
def test_unrolled_solve_matches_lapack_with_pivoting(n):
    """`solve_rows` (the nonlinear map's J^-1 u, elementwise over the batch) against
    `numpy.linalg.solve` on random matrices, on matrices whose leading entries are zero (no
    solve without row swaps) and on badly scaled rows; its gradient against jnp.linalg.solve's."""
    import jax

    from fsmc.model.function_map import solve_rows

    rng = np.random.default_rng(n)
    a = rng.normal(size=(64, n, n))
    a[:16, :, 0] = 0.0  # first column zero in every row but one: pivoting is needed
    a[:16, -1, 0] = 1.0
    a[16:32] *= np.logspace(-6, 6, n)[:, None]  # rows scaled over 12 decades
    b = rng.normal(size=(64, n))
    rows = lambda m: tuple(tuple(m[..., r, c] for c in range(n)) for r in range(n))
    x = np.stack(solve_rows(rows(jnp.asarray(a)), tuple(jnp.asarray(b).T)), axis=-1)
    want = np.linalg.solve(a, b[..., None])[..., 0]
    # backward error of a pivoted elimination: |A x - b| at the rounding of |A| |x|
    resid = np.abs(np.einsum("kij,kj->ki", a, x) - b)
    scale = np.einsum("kij,kj->ki", np.abs(a), np.abs(x)) + np.abs(b)
    assert np.max(resid / scale) < 1e-13
    cond = np.linalg.cond(a)
    assert np.all(np.abs(x - want).max(axis=1) <= 1e-13 * cond * np.abs(want).max(axis=1))

    def f(m, v):
        return sum(jnp.sum(jnp.sin(xi)) for xi in solve_rows(rows(m), tuple(v.T)))

    def g(m, v):
        return jnp.sum(jnp.sin(jnp.linalg.solve(m, v[..., None])[..., 0]))

    ga = jax.grad(f, argnums=(0, 1))(jnp.asarray(a[32:]), jnp.asarray(b[32:]))
    gb = jax.grad(g, argnums=(0, 1))(jnp.asarray(a[32:]), jnp.asarray(b[32:]))
    for u, v in zip(ga, gb):
        np.testing.assert_allclose(u, v, rtol=1e-8, atol=1e-10 * float(np.abs(v).max()))


def test_dense_map_on_lanes_of_a_two_axis_batch_matches_numpy():
    """A dense map of `DENSE_DOT` coordinates or more goes through one dot: lanes of (B, K)
    shapes that broadcast give each point's ``matrix @ v``."""
    from fsmc.model.function_map import DENSE_DOT, matvec_rows

    n = DENSE_DOT + 2
    rng = np.random.default_rng(3)
    matrix = rng.uniform(0.5, 1.5, (n, n))
    v = [rng.normal(size=(4, 1) if i % 2 else (1, 3)) for i in range(n)]
    got = matvec_rows(tuple(tuple(float(x) for x in r) for r in matrix),
                      tuple(jnp.asarray(a) for a in v))
    want = np.einsum("ij,jab->iab", matrix, np.stack(np.broadcast_arrays(*v)))
    assert len(got) == n and all(np.shape(g) == (4, 3) for g in got)
    np.testing.assert_allclose(np.stack(got), want, rtol=1e-13)


@pytest.mark.parametrize("phi, shape", [(lambda q: jnp.stack([q[0], q[1], q[0]]), r"\(3,\)"),
                                        (lambda q: q[0] * q[1], r"\(\)")])
def test_a_nonlinear_map_of_another_size_is_refused_naming_both(phi, shape):
    """A nonlinear map's phi must give (n,) for the plant's n axes: checked on the shapes
    alone, before anything compiles, naming both sizes."""
    plant = fsmc.Plant.create(mass=[1.0, 2.0], force_limit=10.0)
    z = np.zeros((5, 2))
    sc = fsmc.Scenario.from_arrays(1e-4, z, z, z, z)
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.nonlinear(phi))
    with pytest.raises(ValueError, match=rf"phi of shape {shape} for a q of shape \(2,\).*n = 2"):
        fsmc.simulate(plant, fsmc.Gains.create(2), sc, controller=ctrl)
    with pytest.raises(ValueError, match="n = 2"):
        fsmc.evaluate(plant, fsmc.Gains.create(2), sc, controller=ctrl)


def test_a_map_singular_at_the_runs_precision_is_refused():
    """[[1, 1], [1, 1 + 1e-12]] has rank 2 in float64 but rounds to a singular matrix in
    float32: refused there, naming its condition number, and run in float64."""
    import jax

    plant = fsmc.Plant.create(mass=[1.0, 2.0], force_limit=10.0)
    z = np.zeros((5, 2))
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.linear([[1.0, 1.0], [1.0, 1.0 + 1e-12]]))
    with jax.enable_x64(False):
        sc = fsmc.Scenario.from_arrays(1e-4, z, z, z, z)
        with pytest.raises(ValueError, match="condition number 4e\\+12 is too large for float32"):
            fsmc.simulate(plant, fsmc.Gains.create(2), sc, controller=ctrl)
    sc = fsmc.Scenario.from_arrays(1e-4, z, z, z, z)
    assert fsmc.simulate(plant, fsmc.Gains.create(2), sc, controller=ctrl).q.shape == (5, 2)
    for name in fsmc.machines.names():  # the shipped maps pass in float32
        with jax.enable_x64(False):
            fsmc.machines.get(name).controller().function_map.check_precision()


@pytest.mark.parametrize("phi, match", [
    (lambda q: q.astype(jnp.complex64 if q.dtype == jnp.float32 else jnp.complex128) * (1 + 1j),
     "phi of dtype complex"),
    (lambda q: (q > 0).astype(jnp.int32), "phi of dtype int32"),
])
def test_a_nonlinear_map_of_complex_or_integer_values_is_refused_by_name(phi, match):
    ctrl = fsmc.Controller(function_map=fsmc.FunctionMap.nonlinear(phi))
    with pytest.raises(ValueError, match=match):
        fsmc.simulate(fsmc.paper_plant(), fsmc.paper_gains(), fsmc.paper_scenario(horizon=0.01),
                      controller=ctrl)
