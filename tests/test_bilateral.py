"""Physics of bilateral control (SPEC section 10) against closed forms and simulation.

- Free motion with ideal sensors: the slave follows the master, and the differential mode's
  poles are those of eq. 7's loop sampled with a zero-order hold (a closed form below); the
  common mode (the force coordinate) has its velocity pole at ``log(1 - D dt) / dt``.
- The hybrid matrix of the linearised pair (`fsmc.analysis.hybrid_matrix`) satisfies
  ``[F_h, -v_s] = H [v_m, F_e]`` on simulated steady-state sine responses (measured external
  forces on both axes, `Scenario.f_ext`) to 1e-6, and tends to ideal ``[[0, 1], [-1, 0]]`` at
  low frequency, its H11 to the virtual mass ``2 Q / K_f`` of ideal sliding.
- Against a wall the operator's force converges to the environment's (action and reaction);
  the force loop's poles of the linearised pair between hand and wall approach ideal
  sliding's ``s^2 + (k Gamma / 2Q) s + k K_f / 2Q`` (k the hand's and the wall's stiffness).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc.machines import bilateral

DT = 1e-4


@pytest.fixture(scope="module")
def machine():
    return fsmc.machines.get("bilateral")


def linear_plant(m):
    """The pair without Coulomb friction and far from the force limit: a linear loop."""
    return m.plant.replace(coulomb=0.0, force_limit=1e6)


def test_the_machine_is_in_the_catalogue(machine):
    assert "bilateral" in fsmc.machines.names()
    assert machine.n == 2 and machine.roles == ("motion", "force")
    assert np.allclose(np.asarray(machine.function_map.matrix), [[1, -1], [1, 1]])
    ctrl = machine.controller()
    assert ctrl.roles == ("motion", "force")


def zoh_error_poles(C, D, Q, dt):
    """Eq. 7's loop on a double integrator sampled with a zero-order hold: e' = v, v' = u,
    u = -(C v + D (C e + Q v)) / Q held over the sample; continuous equivalents log(z)/dt."""
    a, b = C * D / Q, C / Q + D
    A = np.array([[1 - dt**2 / 2 * a, dt - dt**2 / 2 * b], [-dt * a, 1 - dt * b]])
    return np.sort(np.log(np.linalg.eigvals(A).astype(complex)).real / dt)


@pytest.mark.parametrize("C,D", [(300.0, 1000.0), (40.0, 120.0)])
def test_free_motion_error_poles_are_where_eq7_puts_them(machine, C, D):
    plant = machine.plant.replace(coulomb=0.0, viscous=0.0)
    gains = machine.gains.replace(C=[C, C], D=[D, D])
    lin = fsmc.linearize(plant, gains, machine.controller(ideal_sensor=True, estimator="none"))
    s = np.asarray(fsmc.analysis.poles(lin).s)
    s = np.sort(s[np.isfinite(s)].real)
    want = np.concatenate([zoh_error_poles(C, D, 1.0, DT), [np.log(1 - D * DT) / DT]])
    # the differential mode's two poles, the common mode's velocity pole, and the common
    # mode's free position and force integral at 0
    nonzero = s[np.abs(s) > 1e-6]
    assert len(nonzero) == 3 and np.sum(np.abs(s) <= 1e-6) == 2
    np.testing.assert_allclose(nonzero, np.sort(want), rtol=1e-9)


def test_in_free_motion_the_slave_follows_the_master(machine):
    sc = bilateral.exploration(horizon=0.5, amplitude=0.01, frequency=2.0)
    traj = fsmc.simulate(machine.plant, machine.gains, sc, operator=machine.operator,
                         controller=machine.controller(ideal_sensor=True))
    q = np.asarray(traj.q)
    assert not bool(traj.diverged)
    stroke = np.ptp(q[:, 0])
    assert stroke > 2e-3  # the hand moves the pair by millimetres
    assert np.abs(q[:, 0] - q[:, 1]).max() < 1e-3 * stroke


@pytest.fixture(scope="module")
def pair_models(machine):
    plant = linear_plant(machine)
    out = {}
    for ideal in (True, False):
        pl = plant if ideal else plant.replace(quantum=0.0)
        ctrl = machine.controller(ideal_sensor=ideal)
        out[ideal] = (pl, ctrl, fsmc.linearize(pl, machine.gains, ctrl))
    return out


def phasor(t, y, w, window):
    """The complex amplitude of y at w over the window (a constant fitted beside it: the free
    common mode keeps the velocity its start gave it)."""
    X = np.stack([np.ones(window.sum()), np.cos(w * t[window]), np.sin(w * t[window])], 1)
    c = np.linalg.lstsq(X, y[window], rcond=None)[0]
    return c[1] - 1j * c[2]


@pytest.mark.parametrize("ideal", [True, False], ids=["ideal_sensor", "filtered_sensor"])
def test_hybrid_matrix_matches_simulated_sine_responses(machine, pair_models, ideal):
    pl, ctrl, lin = pair_models[ideal]
    N = 4000
    t = np.arange(N) * DT
    window = t >= 0.2  # a whole number of periods of every frequency below
    for f in (10.0, 50.0, 200.0):
        H = np.asarray(fsmc.analysis.hybrid_matrix(lin, [f]))[0]
        w = 2 * np.pi * f
        for amp in ((1.0, 0.3 + 0.5j), (0.2, -1.0 + 0.2j)):  # two independent excitations
            F = np.array(amp)
            f_ext = np.real(np.exp(1j * w * t)[:, None] * F[None, :])
            z = np.zeros((N, 2))
            sc = fsmc.Scenario.from_arrays(DT, z, z, z, z, f_ext=f_ext)
            traj = fsmc.simulate(pl, machine.gains, sc, controller=ctrl)
            qd = np.asarray(traj.qd)
            v_m, v_s = phasor(t, qd[:, 0], w, window), phasor(t, qd[:, 1], w, window)
            # the measured forces are the external ones: F_h = -f_ext[0], F_e = f_ext[1]
            np.testing.assert_allclose(np.asarray(traj.f_env), f_ext, rtol=0, atol=1e-15)
            lhs = np.array([-F[0], -v_s])
            rhs = H @ np.array([v_m, F[1]])
            np.testing.assert_allclose(rhs, lhs, rtol=1e-6)


def test_hybrid_matrix_is_ideal_at_low_frequency(machine, pair_models):
    _, _, lin = pair_models[True]
    f = np.array([1e-3, 1e-2, 0.1])
    H = np.asarray(fsmc.analysis.hybrid_matrix(lin, f, master="0", slave=1))
    np.testing.assert_allclose(H[:, 0, 1], 1.0, atol=1e-4)
    np.testing.assert_allclose(H[:, 1, 0], -1.0, atol=1e-4)
    assert np.abs(H[:, 1, 1]).max() < 1e-4  # m/(N s): the held master holds the slave
    # H11 -> j w m_v, m_v = 2 Q / K_f of ideal sliding (bilateral.virtual_impedance)
    _, m_v = bilateral.virtual_impedance(machine.gains, 2 * np.pi * f)
    np.testing.assert_allclose(H[:, 0, 0].imag / (2 * np.pi * f), m_v, rtol=1e-3)
    rep = fsmc.analysis.transparency(lin, np.geomspace(1e-3, 100.0, 60), tol=0.1, scale=10.0)
    # the band ends where the virtual mass's impedance reaches 1 N s/m: w m_v = 1
    assert rep.band <= 1 / (2 * np.pi * m_v) * 1.05
    assert rep.band >= 1 / (2 * np.pi * m_v) * 0.8


@pytest.mark.parametrize("k_e", [bilateral.SOFT_WALL, bilateral.STIFF_WALL], ids=["soft", "stiff"])
def test_against_a_wall_the_forces_meet(machine, k_e):
    """Action and reaction: the operator's force converges to the environment's, and the
    force loop's poles of the linearised pair between hand and wall approach ideal sliding's."""
    sc = bilateral.push(horizon=1.5)
    env = bilateral.wall(k_e)
    traj = fsmc.simulate(machine.plant, machine.gains, sc, operator=machine.operator,
                         environment=env, controller=machine.controller(ideal_sensor=True))
    f = np.asarray(traj.f_env)
    F_h, F_e = -f[:, 0], f[:, 1]
    assert F_e[-1] > 1.0  # pressing the wall by newtons
    assert abs(F_h[-1] - F_e[-1]) < 1e-3 * F_e[-1]
    # the linearised pair in contact, the hand pressing it at the simulation's end point:
    # stable, and its force-loop poles those of ideal sliding to within the order of the
    # singular perturbation, |p| / min(D, g) (the reaching law and the observer are not
    # infinitely fast), for the start gains and force gains 10 times lower
    plant = linear_plant(machine)
    x_c = float(np.asarray(traj.q)[-1].mean())
    k_h, b_h = float(machine.operator.stiffness), float(machine.operator.damping)
    hand = x_c + k_e * (x_c - bilateral.WALL_POSITION) / k_h
    at = fsmc.analysis.OperatingPoint(q_ref=x_c, hand=hand)
    for scale in (1.0, 0.1):
        gains = machine.gains.replace(Gamma=np.asarray(machine.gains.Gamma) * scale,
                                      K_f=np.asarray(machine.gains.K_f) * scale)
        lin = fsmc.linearize(plant, gains, machine.controller(ideal_sensor=True),
                             environment=env, operator=machine.operator, at=at)
        s = np.asarray(fsmc.analysis.poles(lin).s)
        s = s[np.isfinite(s)]
        assert np.all(s.real < 0)
        want = bilateral.force_poles(gains, k_h + k_e, b_h + bilateral.WALL_DAMPING)
        fast = min(float(np.min(gains.D)), float(np.min(gains.g)))
        for p in want:
            nearest = s[np.argmin(np.abs(s - p))]
            assert abs(nearest - p) < abs(p) * abs(p) / fast, (scale, nearest, p)


def test_a_step_in_stiffness_within_a_run(machine):
    """A wall that turns 25 times stiffer while the slave presses it: the wall's force jumps
    by the factor at the step, the pair is pushed back, and the forces meet again (action and
    reaction) at the equilibrium of a wall that was stiff from the start."""
    env = bilateral.wall(bilateral.SOFT_WALL)
    ctrl = machine.controller(ideal_sensor=True)
    run = lambda sc, e: fsmc.simulate(machine.plant, machine.gains, sc, operator=machine.operator,
                                      environment=e, controller=ctrl)
    k0 = 5000  # sample of the step, 0.5 s: the hand has finished its push at 0.45 s
    stepped = run(bilateral.push(horizon=1.5).with_stiffness_step(k0 * DT, 25.0), env)
    stiff = run(bilateral.push(horizon=1.5),
                bilateral.wall(bilateral.SOFT_WALL * 25.0))
    f = np.asarray(stepped.f_env)
    F_h, F_e = -f[:, 0], f[:, 1]
    assert F_e[k0 - 1] > 1.0 and abs(F_h[k0 - 1] - F_e[k0 - 1]) < 1e-2 * F_e[k0 - 1]
    # at the step the slave has not moved yet: its wall's spring force is 25 times larger
    # (the damping part is unchanged, the slave at rest)
    x_s, v_s = np.asarray(stepped.q)[k0, 1], np.asarray(stepped.qd)[k0, 1]
    spring = bilateral.SOFT_WALL * (x_s - bilateral.WALL_POSITION)
    assert F_e[k0] == pytest.approx(25.0 * spring + bilateral.WALL_DAMPING * v_s, rel=1e-12)
    assert F_e[k0] > 20.0 * F_e[k0 - 1]
    assert np.asarray(stepped.q)[-1, 1] < x_s  # pushed back out of the stiffer wall
    assert abs(F_h[-1] - F_e[-1]) < 1e-3 * F_e[-1]
    np.testing.assert_allclose(np.asarray(stepped.q)[-1], np.asarray(stiff.q)[-1], rtol=1e-6)
    np.testing.assert_allclose(F_e[-1], np.asarray(stiff.f_env)[-1, 1], rtol=1e-5)
    # refused by name; under jit a negative factor flags the run
    with pytest.raises(ValueError, match=r"stiffness_scale must be finite and >= 0; sample 3 "
                                         r"of axis 1"):
        z = np.ones((10, 2))
        z[3, 1] = -1.0
        bilateral.push(horizon=10 * DT).with_stiffness_scale(z)
    with pytest.raises(ValueError, match=r"stiffness_scale must have shape \(10, 2\)"):
        bilateral.push(horizon=10 * DT).with_stiffness_scale(np.ones((9, 2)))
    with pytest.raises(ValueError, match=r"with_stiffness_step factor"):
        bilateral.push(horizon=10 * DT).with_stiffness_step(0.0, -2.0)
    sc = bilateral.push(horizon=20 * DT)
    flagged = jax.jit(lambda k: fsmc.simulate(
        machine.plant, machine.gains, sc.replace(stiffness_scale=jnp.ones((20, 2)) * k),
        operator=machine.operator, environment=env, controller=ctrl))(-1.0)
    assert bool(flagged.invalid) and bool(flagged.diverged)


def test_a_force_role_without_a_force_loop_is_refused(machine):
    gains = machine.gains.replace(Gamma=[0.0, 0.0], K_f=[0.0, 0.0])
    with pytest.raises(ValueError, match=r"roles\[1\].*coordinate 2.*Gamma\[1\]"):
        fsmc.simulate(machine.plant, gains, machine.scenario, controller=machine.controller())
    with pytest.raises(ValueError, match=r"Controller.roles\[0\].*'speed'"):
        fsmc.Controller(roles=("speed", "force"))
    with pytest.raises(ValueError, match=r"roles has 3 entries.*n = 2"):
        fsmc.simulate(machine.plant, machine.gains, machine.scenario,
                      controller=machine.controller(roles=("motion", "force", "force")))
    with pytest.raises(ValueError, match=r"Operator.axis is 5"):
        fsmc.simulate(machine.plant, machine.gains, machine.scenario,
                      operator=fsmc.Operator.create(100.0, axis=5))
    with pytest.raises(ValueError, match=r"Operator.stiffness"):
        fsmc.Operator.create(stiffness=-1.0)
    with pytest.raises(ValueError, match=r"hand_path must have shape \(10,\)"):
        z = np.zeros((10, 2))
        fsmc.Scenario.from_arrays(DT, z, z, z, z, hand_path=np.zeros(9))
    with pytest.raises(ValueError, match=r"hand_path must be finite; sample 3"):
        z = np.zeros((10, 2))
        fsmc.Scenario.from_arrays(DT, z, z, z, z, hand_path=np.r_[0, 0, 0, np.nan, np.zeros(6)])


def test_hand_velocity_defaults_to_central_differences():
    t = np.arange(200) * DT
    x = 1e-3 * np.sin(2 * np.pi * 5 * t)
    z = np.zeros((200, 2))
    sc = fsmc.Scenario.from_arrays(DT, z, z, z, z, hand_path=x)
    np.testing.assert_allclose(np.asarray(sc.hand_velocity), np.gradient(x, DT, edge_order=2))


def test_the_operator_feels_the_virtual_mass_in_free_motion(machine):
    """A slow free exploration: least squares of F_h = m a + b v on the simulated run gives
    ideal sliding's 2 Q / K_f (the DOB and the reaching law make the pair's own 1.1 kg and its
    friction disappear)."""
    sc = bilateral.exploration(horizon=1.0, amplitude=0.01, frequency=0.5)
    for gains in (machine.gains, machine.gains.replace(K_f=[0.0, 10.0])):
        traj = fsmc.simulate(machine.plant, gains, sc, operator=machine.operator,
                             controller=machine.controller(ideal_sensor=True))
        m_fit, _ = fsmc.analysis.virtual_mass(traj, start=2000)
        _, m_v = bilateral.virtual_impedance(gains, [1.0])
        assert abs(m_fit - m_v) < 0.02 * m_v, (m_fit, m_v)


def test_metrics_follow_the_roles(machine):
    """evaluate's errors cover the motion coordinates and its force error the force
    coordinates, as fsmc.metrics with the controller's roles; the bilateral pair's are the
    position error x1 - x2 and F_h - F_e."""
    sc = bilateral.push(horizon=0.6)
    env = bilateral.wall(bilateral.SOFT_WALL)
    ctrl = machine.controller()
    kw = dict(controller=ctrl, operator=machine.operator, environment=env)
    traj = fsmc.simulate(machine.plant, machine.gains, sc, **kw)
    got = fsmc.evaluate(machine.plant, machine.gains, sc,
                        metrics=("rms_error", "max_error", "force_error"), **kw)
    pm = fsmc.analysis.pair_metrics(traj)
    np.testing.assert_allclose(float(got["rms_error"]), pm["position_error_rms"], rtol=1e-9)
    np.testing.assert_allclose(float(got["max_error"]), pm["position_error_max"], rtol=1e-9)
    np.testing.assert_allclose(float(got["force_error"]), pm["force_error_rms"], rtol=1e-9)
    np.testing.assert_allclose(float(fsmc.metrics.rms_error(traj, roles=ctrl.roles)),
                               pm["position_error_rms"], rtol=1e-12)
    f_ref = np.zeros_like(np.asarray(traj.q))
    np.testing.assert_allclose(
        float(fsmc.metrics.force_error(traj, f_ref, machine.function_map, roles=ctrl.roles)),
        pm["force_error_rms"], rtol=1e-12)
    assert pm["contact_fraction"] > 0.2 and pm["force_error_contact_rms"] > 0


def test_a_shared_gain_keeps_its_zeros():
    """The pair's force gains are zero on its motion coordinate: tuned shared, one factor
    scales the positive entry and the zero stays zero (and its gradient is finite)."""
    from fsmc.tuning.space import Space

    g0 = bilateral.gains()
    sp = Space.of(g0, ("Gamma", "K_f"))
    g = sp.gains(np.array([1.0, 0.25]))
    np.testing.assert_allclose(np.asarray(g.Gamma), [0.0, 0.02 * 10.0], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.K_f), [0.0, 4.0 * 10 ** -0.5], rtol=1e-12)
    np.testing.assert_allclose(sp.point(g), [1.0, 0.25], rtol=1e-12)
    grad = jax.grad(lambda u: sp.gains(u).K_f.sum())(np.array([0.5, 0.5]))
    assert np.all(np.isfinite(np.asarray(grad)))
    with pytest.raises(ValueError, match=r"gains0.Gamma .* one value > 0"):
        Space.of(g0.replace(Gamma=[0.0, 0.0]), ("Gamma",))
    with pytest.raises(ValueError, match=r"gains0.Gamma .* must be positive"):
        Space.of(g0, {"Gamma": "per_coordinate"})


def test_the_shipped_bilateral_study_describes_the_pair_at_its_wall(tmp_path):
    from fsmc.studies import study

    st = study.load("bilateral")  # shipped in the package, found by name
    assert st.controller().roles == ("motion", "force")
    env = st.environment()
    assert env.operator is not None and float(env.operator.stiffness) == 400.0
    sc = st.scenario()
    assert sc.hand_path is not None and float(np.max(sc.hand_path)) == pytest.approx(0.02)
    np.testing.assert_array_equal(np.asarray(sc.q_ref), 0.0)  # zero references with a hand
    assert st.values["tune"]["objective"] == "force_error"
    # a study of its own: another hand (a CSV path), another operator, roles given
    t = np.arange(3000) * DT
    path = tmp_path / "hand.csv"
    np.savetxt(path, np.stack([t, 5e-3 * np.sin(2 * np.pi * 2 * t)], 1), delimiter=",",
               header="t,hand_path", comments="")
    src = tmp_path / "s.toml"
    src.write_text('[machine]\nname = "bilateral"\n[controller]\nroles = ["motion", "force"]\n'
                   '[operator]\nstiffness = 250.0\n[scenario]\nhorizon = 0.3\n'
                   '[scenario.hand]\nkind = "file"\npath = "hand.csv"\n'
                   '[scenario.stiffness_step]\ntime = 0.1\nfactor = 3.0\naxes = [1]\n')
    st2 = study.load(src)
    scale = np.asarray(st2.scenario().stiffness_scale)
    np.testing.assert_array_equal(scale[:1000], 1.0)
    np.testing.assert_array_equal(scale[1000:], [[1.0, 3.0]] * 2000)
    assert float(st2.environment().operator.stiffness) == 250.0
    assert float(st2.environment().operator.damping) == 8.0  # the machine's, kept
    np.testing.assert_allclose(np.asarray(st2.scenario().hand_path), 5e-3 * np.sin(4 * np.pi * t))
    traj = fsmc.simulate(st2.plant(), st2.gains0(), st2.scenario(), controller=st2.controller(),
                         environment=st2.environment())
    assert np.ptp(np.asarray(traj.q)[:, 1]) > 5e-3  # the slave follows the hand's sine
    for text, match in (
            ('[operator]\nstiff = 1.0\n', r"unknown key operator.stiff"),
            ('[controller]\nroles = ["motion"]\n', r"controller.roles must be a list of 2"),
            ('[scenario.hand]\nkind = "file"\npath = "t.csv"\n', r"no hand_path column"),
            ('[scenario.hand]\nkind = "wave"\n', r"scenario.hand.kind must be one of"),
            ('[scenario.stiffness_step]\ntime = 0.1\n', r"stiffness_step.factor is required"),
            ('[scenario.stiffness_step]\ntime = 0.3\nfactor = 2.0\n',
             r"stiffness_step.time = 0.3 is not within the horizon"),
            ('[scenario.stiffness_step]\ntime = 0.1\nfactor = 2.0\naxes = [2]\n',
             r"stiffness_step: with_stiffness_step axes must be indices in \[0, 1\]"),
            ('[scenario.stiffness_step]\ntime = 0.1\nfactor = -2.0\n',
             r"stiffness_step.factor must be >= 0")):
        (tmp_path / "t.csv").write_text("t,x\n0,0\n0.0001,0\n")
        bad = tmp_path / "bad.toml"
        bad.write_text('[machine]\nname = "bilateral"\n[scenario]\nhorizon = 0.3\n' + text
                       if "scenario" in text else '[machine]\nname = "bilateral"\n' + text)
        with pytest.raises(ValueError, match=match):
            study.load(bad)


def test_the_hybrid_deviation_criterion_and_its_gradient(machine, pair_models):
    """`hybrid_deviation` (a tuning criterion) is `transparency`'s largest deviation on the
    same grid, its gradient in the force gains matches central differences (float64; the free
    pair's singular fixed-point system must not put NaN into it), and it bounds the tuner."""
    from fsmc.tuning import constraints as cons

    pl, ctrl, lin = pair_models[False]
    band = (0.1, 10.0)
    want = fsmc.analysis.transparency(lin, np.geomspace(*band, 32)).max_deviation
    got = float(fsmc.analysis.hybrid_deviation(pl, machine.gains, ctrl, band=band, points=32))
    assert got == pytest.approx(want, rel=1e-12)
    assert got > 1.0  # H11 of the 0.5 kg virtual mass at 10 Hz, over 10 N s/m: about 3

    def of(s):
        g = machine.gains.replace(Gamma=machine.gains.Gamma * s, K_f=machine.gains.K_f * s)
        return fsmc.analysis.hybrid_deviation(pl, g, ctrl, band=band, points=32)

    grad = float(jax.grad(of)(1.0))
    h = 1e-5
    fd = float((of(1.0 + h) - of(1.0 - h)) / (2 * h))
    assert np.isfinite(grad) and grad < 0  # stronger force gains: a lighter virtual mass
    assert grad == pytest.approx(fd, rel=1e-6)
    # as a constraint of the tuner (the run's environment holds the hand; H is read free)
    c = cons.parse({"hybrid_deviation": 1.0})
    env = machine.environment.with_operator(machine.operator)
    pen = float(cons.penalty(pl, machine.gains, ctrl, None, c, environment=env))
    assert pen == pytest.approx(cons.PENALTY * (got - 1.0), rel=1e-9)
    with pytest.raises(ValueError, match=r"constraints.hybrid_deviation = -1.0 must be positive"):
        cons.parse({"hybrid_deviation": -1.0})


def test_the_hybrid_deviation_as_a_term_of_the_tuners_objective():
    """``objective=("force_error", "hybrid_deviation")`` scores each member
    ``force_error + w * hybrid_deviation(gains)``: the tuner's member values and their
    gradients are the metric's plus the criterion's, computed here by `fsmc.analysis` and by
    central differences (float64)."""
    from fsmc.studies import study
    from fsmc.tuning import search
    from fsmc.tuning.objectives import make_objective
    from fsmc.tuning.problem import member_keys, training_stream

    st = study.load("bilateral", horizon=0.02)
    kw = st.common_kwargs()
    w = 0.25
    args = lambda objective, weights: (
        kw["plant"], kw["gains0"], kw["scenario"], kw["controller"], kw["environment"],
        kw["params"], objective, weights, "mean", 2, 0.1, jax.random.key(3), 2, None)
    P, key, _ = search.setup(*args(("force_error", "hybrid_deviation"), (1.0, w)))
    P0, _, _ = search.setup(*args("force_error", None))
    keys = member_keys(training_stream(key), 0, 2)
    U = np.array([[0.5, 0.5, 0.5, 0.5], [0.3, 0.7, 0.6, 0.8]])
    crit = lambda u: fsmc.analysis.hybrid_deviation(kw["plant"], P.space.gains(u), kw["controller"])
    want = np.asarray(P0.objective_matrix(U, keys)) + w * np.array([float(crit(u)) for u in U])[:, None]
    np.testing.assert_allclose(P.objective_matrix(U, keys), want, rtol=1e-12)
    f, g = P.values_and_grads(U, keys)
    f0, g0 = P0.values_and_grads(U, keys)
    np.testing.assert_allclose(f, want, rtol=1e-12)
    h = 1e-6
    for b, u in enumerate(U):
        fd = np.array([(float(crit(u + h * e)) - float(crit(u - h * e))) / (2 * h)
                       for e in np.eye(len(u))])
        np.testing.assert_allclose(g[b] - g0[b], np.broadcast_to(w * fd, g0[b].shape),
                                   rtol=1e-5, atol=1e-9)
    rep = P.report(U[:1], keys)[0]
    assert rep["hybrid_deviation"] == pytest.approx(float(crit(U[0])), rel=1e-12)
    assert rep["objective"] == pytest.approx(rep["force_error"] + w * rep["hybrid_deviation"],
                                             rel=1e-12)
    with pytest.raises(ValueError, match=r"needs a metric .* the criteria \('hybrid_deviation',\)"):
        make_objective("hybrid_deviation")
    with pytest.raises(ValueError, match=r"unknown objective 'transparency'.*hybrid_deviation"):
        make_objective(("force_error", "transparency"))


def test_hybrid_matrix_refuses_what_it_cannot_read(machine, pair_models):
    _, _, lin = pair_models[True]
    with pytest.raises(ValueError, match=r"master must be an axis index in \[0, 1\].*got 7"):
        fsmc.analysis.hybrid_matrix(lin, [1.0], master=7)
    with pytest.raises(ValueError, match=r"slave='wrist' is not an axis"):
        fsmc.analysis.hybrid_matrix(lin, [1.0], slave="wrist")
    with pytest.raises(ValueError, match=r"the same axis"):
        fsmc.analysis.hybrid_matrix(lin, [1.0], master=1, slave=1)
    with pytest.raises(ValueError, match=r"needs a model from fsmc.linearize"):
        fsmc.analysis.hybrid_matrix(fsmc.analysis.LinearModel.from_matrices(
            np.eye(2) * 0.5, np.ones((2, 1)), np.ones((1, 2)), np.zeros((1, 1)), DT), [1.0])
    with pytest.raises(ValueError, match=r"ascending"):
        fsmc.analysis.transparency(lin, [10.0, 1.0])
    with pytest.raises(ValueError, match=r"tol must be a positive number"):
        fsmc.analysis.transparency(lin, [1.0, 10.0], tol=0.0)


def test_an_unstable_pair_has_no_transparency(machine):
    """A pair whose loop is unstable (a load sensor behind a stiff, barely damped coupling and
    three samples of delay) has no steady state, so no hybrid matrix: the simulator shows a
    1 um offset between the axes growing by orders of magnitude, and `transparency` and
    `hybrid_deviation` say so (band 0, deviation inf) instead of reading the formal response
    as a band; the shipped pair, whose free common mode puts two poles at z = 1, is not."""
    P = machine.plant.replace(load_mass=[0.3, 0.2], coupling_stiffness=2e5, coupling_damping=1.0)
    ctrl = machine.controller().replace(sensor_location="load", delay=3)
    sc = bilateral.hand_scenario(np.zeros(300)).replace(q0=np.array([1e-6, 0.0]))
    tr = fsmc.simulate(P.replace(quantum=0.0), machine.gains, sc, controller=ctrl)
    d = np.abs(np.asarray(tr.q[:, 0] - tr.q[:, 1]))
    assert d[-50:].max() > 100 * d[:10].max()  # the time domain: it diverges
    lin = fsmc.linearize(P, machine.gains, ctrl)
    f = np.geomspace(0.1, 10.0, 32)
    with pytest.warns(RuntimeWarning, match=r"the pair is unstable \(a pole at \|z\| = 1\.0"):
        t = fsmc.analysis.transparency(lin, f)
    assert t.band == 0.0 and t.max_deviation == np.inf
    assert not fsmc.analysis.pair_stable(lin, np)
    assert float(fsmc.analysis.hybrid_deviation(P, machine.gains, ctrl)) == np.inf
    # the shipped pair: stable apart from its common mode, a finite deviation
    lin0 = fsmc.linearize(machine.plant, machine.gains, machine.controller())
    z0 = np.sort(np.abs(np.linalg.eigvals(np.asarray(lin0.A))))[::-1]
    assert abs(z0[0] - 1) < 1e-9 and abs(z0[1] - 1) < 1e-9 and z0[2] < 0.99
    assert fsmc.analysis.pair_stable(lin0, np)
    assert np.isfinite(float(fsmc.analysis.hybrid_deviation(machine.plant, machine.gains,
                                                            machine.controller())))


@pytest.mark.parametrize("kw, match", [
    (dict(scale=-10.0), r"scale must be a positive number \[N s/m\], got -10.0"),
    (dict(scale=0.0), r"scale must be a positive number"),
    (dict(scale=float("nan")), r"scale must be a positive number"),
    (dict(scale=True), r"scale must be a positive number"),
    (dict(points=0), r"points must be an int >= 2, got 0"),
    (dict(points=2.7), r"points must be an int >= 2, got 2.7"),
    (dict(band=(0.0, 10.0)), r"band must be two ascending positive finite frequencies"),
    (dict(band=(10.0, 1.0)), r"band must be two ascending"),
    (dict(band=5.0), r"band must be two ascending"),
])
def test_hybrid_deviation_refuses_bad_arguments(machine, kw, match):
    with pytest.raises(ValueError, match="hybrid_deviation " + match):
        fsmc.analysis.hybrid_deviation(machine.plant, machine.gains, machine.controller(), **kw)


@pytest.mark.parametrize("at, name", [
    (dict(q_ref=float("nan")), "q_ref"), (dict(hand=float("inf")), "hand"),
    (dict(f_dis=[float("nan"), 0.0]), "f_dis"), (dict(qd_ref=float("-inf")), "qd_ref")])
def test_linearize_refuses_a_non_finite_operating_point(machine, at, name):
    with pytest.raises(ValueError, match=rf"operating point's {name} must be finite"):
        fsmc.linearize(machine.plant, machine.gains, machine.controller(),
                       operator=machine.operator, at=fsmc.analysis.OperatingPoint(**at))


def test_a_traced_hand_path_gets_the_central_difference_velocity():
    """`Scenario.with_hand` without a velocity under jit (the path a tracer): the velocity by
    the same second-order central differences as numpy.gradient, so the run equals the
    eager one."""
    from fsmc.model.scenario import _central_differences

    for n in (1, 2, 3, 9):
        x = np.random.default_rng(n).normal(size=n)
        ref = (np.gradient(x, 1e-4, edge_order=2) if n >= 3 else
               np.gradient(x, 1e-4) if n == 2 else np.zeros(1))
        np.testing.assert_array_equal(_central_differences(x, 1e-4, np), ref)  # the host path
        got = np.asarray(jax.jit(lambda v: _central_differences(v, 1e-4, jnp))(jnp.asarray(x)))
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(ref)))
    pair = fsmc.machines.get("bilateral")
    sc = bilateral.push(horizon=0.08)
    ctrl = fsmc.Controller(function_map=pair.function_map, roles=("motion", "force"))
    op = fsmc.Operator.create(stiffness=400.0, damping=8.0)
    run = lambda hp: fsmc.evaluate(pair.plant, pair.gains, sc.with_hand(hp), controller=ctrl,
                                   operator=op)
    hp = np.asarray(sc.hand_path)
    traced, eager = jax.jit(run)(jnp.asarray(hp)), run(hp)
    assert set(traced) == set(eager)
    for k in eager:
        np.testing.assert_allclose(np.asarray(traced[k], float), np.asarray(eager[k], float),
                                   rtol=1e-10, err_msg=k)
    assert float(eager["rms_error"]) > 0
