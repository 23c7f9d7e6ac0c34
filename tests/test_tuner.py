"""The tuner on tiny budgets: the budget and its count, the gradient strategies against
central finite differences (float64, ideal sensor), the blended estimator's fallback, the
baselines on the same held-out keys, divergence, the Pareto set, resume, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fsmc
from fsmc.tuning import checkpoint, gradients, objectives, problem, search
from fsmc.tuning.pareto import non_dominated
from fsmc.tuning.space import Space

PLANT = fsmc.paper_plant()
GAINS = fsmc.paper_gains()
SC = fsmc.paper_scenario(horizon=0.02)
TINY = dict(ensemble=2, holdout=2, progress=False, key=jax.random.key(4), plant_spread=0.1)


class Tally:
    """Rollouts actually asked of the problem, counted from the arrays passed in."""

    def __init__(self, monkeypatch):
        self.n = 0
        for name, per in (("values", 1), ("paired", 0), ("values_and_grads", 3)):
            real = getattr(problem.Problem, name)

            def wrapped(self_, U, keys, _real=real, _per=per):
                self.n += len(U) * (len(keys) * _per if _per else 1)
                return _real(self_, U, keys)

            monkeypatch.setattr(problem.Problem, name, wrapped)


@pytest.mark.parametrize("budget, estimator", [(300, "blended"), (260, "pathwise"), (200, "none")])
def test_the_budget_is_respected_and_counted_exactly(monkeypatch, budget, estimator):
    tally = Tally(monkeypatch)
    r = fsmc.tune(PLANT, GAINS, SC, simulations=budget, estimator=estimator, **TINY)
    assert r.simulations == tally.n <= budget
    assert r.simulations >= 0.9 * budget  # the stages spend what they are given
    assert list(r.history_simulations) == sorted(r.history_simulations)
    assert r.history_simulations[-1] <= r.simulations


def _problem(**kw):
    space = Space.of(GAINS, kw.pop("params", ("C", "D", "g")))
    ctrl = kw.pop("controller", fsmc.Controller(ideal_sensor=True))
    return problem.Problem(PLANT, space, SC, ctrl, None, objectives.make_objective("rms_error"),
                           objectives.parse_risk(kw.pop("risk", "mean")), 0.1)


@pytest.mark.parametrize("risk", ["mean", "max"])
def test_pathwise_gradient_matches_central_differences(risk):
    P = _problem(risk=risk)
    keys = problem.member_keys(problem.training_stream(jax.random.key(1)), 0, 3)
    u = np.array([0.45, 0.55, 0.5])
    est = gradients.pathwise(P, u[None], keys)
    h = 1e-5
    fd = np.array([(P.loss((u + h * e)[None], keys)[0] - P.loss((u - h * e)[None], keys)[0]) / (2 * h)
                   for e in np.eye(3)])
    np.testing.assert_allclose(est["grad"][0], fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())


def test_spsa_slopes_are_central_differences_and_the_blend_trusts_a_smooth_objective():
    P = _problem()
    keys = problem.member_keys(problem.training_stream(jax.random.key(2)), 0, 4)
    u = np.array([0.5, 0.5, 0.5])
    c = 1e-4
    z = gradients.spsa(P, u[None], keys, np.random.default_rng(0), c=c)
    p1 = gradients.pathwise(P, u[None], keys)
    # each member's measured slope along its direction equals the pathwise prediction
    a = np.einsum("ed,ed->e", p1["samples"][0], z["delta"][0])
    np.testing.assert_allclose(z["slope"][0], a, rtol=1e-3, atol=1e-6 * np.abs(a).max())
    b = gradients.blended(P, u[None], keys, np.random.default_rng(0), c=c)
    assert bool(b["trust"][0]) and abs(b["kappa"][0] - 1) < 1e-2
    assert np.all((b["alpha"] > 0) & (b["alpha"] <= 1))
    np.testing.assert_allclose(b["grad"], b["alpha"] * b["g1"] + (1 - b["alpha"]) * b["g0"])


def test_blended_falls_back_to_zeroth_order_where_the_pathwise_gradient_is_wrong(monkeypatch):
    P = _problem()
    keys = problem.member_keys(problem.training_stream(jax.random.key(2)), 0, 4)
    real = problem.Problem.values_and_grads
    # a pathwise gradient that points the wrong way, as at a quantisation floor
    monkeypatch.setattr(problem.Problem, "values_and_grads",
                        lambda self, U, k: (lambda f, g: (f, -g))(*real(self, U, k)))
    b = gradients.blended(P, np.full((1, 3), 0.5), keys, np.random.default_rng(0), c=1e-4)
    assert bool(b["distrust"][0]) and not bool(b["trust"][0])
    np.testing.assert_array_equal(b["alpha"], 0.0)
    np.testing.assert_array_equal(b["grad"], b["g0"])


def test_baselines_report_on_the_same_held_out_keys():
    r = fsmc.tune(PLANT, GAINS, SC, simulations=200, estimator="none", **TINY)
    for m in ("random", "cmaes", "tpe"):
        b = fsmc.baseline(m, PLANT, GAINS, SC, simulations=120, **TINY)
        assert b.holdout_before == r.holdout_before and b.simulations <= 120
        assert b.selected == (m,)
    with pytest.raises(ValueError, match="unknown baseline 'bogus'"):
        fsmc.baseline("bogus", PLANT, GAINS, SC)


@pytest.mark.parametrize("method, first", [("random", 2), ("cmaes", None), ("tpe", 2)])
def test_a_baseline_refuses_a_budget_below_its_first_evaluation(method, first):
    """Each baseline spends within its budget: a budget below one evaluation (one point or one
    CMA-ES generation of the ensemble's 2 members) is refused, never overspent or spent on
    nothing; a bad seed is named."""
    from fsmc.tuning.baselines import POPSIZE

    first = first or POPSIZE * TINY["ensemble"]
    with pytest.raises(ValueError, match=rf"simulations={first - 1} is too small .* give at least {first}"):
        fsmc.baseline(method, PLANT, GAINS, SC, simulations=first - 1, **TINY)
    for seed in (True, -1, 1.5):
        with pytest.raises(ValueError, match=r"seed must be an int >= 0, got"):
            fsmc.baseline(method, PLANT, GAINS, SC, simulations=first, seed=seed, **TINY)


def test_held_out_score_is_fsmc_evaluate_on_the_users_keys_and_plant():
    keys = jax.random.split(jax.random.key(9), 3)
    plant = PLANT.replace(mass=PLANT.mass * 1.2)
    r = fsmc.random_search(PLANT, GAINS, SC, simulations=20, holdout=keys, holdout_plant=plant,
                           **{k: v for k, v in TINY.items() if k not in ("holdout", "progress")})
    want = np.mean([float(fsmc.evaluate(plant, r.gains, SC, key=k)["rms_error"]) for k in keys])
    np.testing.assert_allclose(r.holdout_after["rms_error"], want, rtol=1e-9)


def test_a_diverged_run_never_wins_and_all_diverged_is_flagged():
    plant = PLANT.replace(quantum=jnp.asarray(0.0), force_limit=jnp.full(3, 1e30))
    ctrl = fsmc.Controller(estimator="previous", saturation="hard")
    # the box 0.1x..10x of D = 1e4 straddles the divergence (here about D = 5e3)
    g0 = GAINS.replace(D=jnp.full(3, 1e4))
    kw = dict(TINY, key=jax.random.key(0))
    r = fsmc.random_search(plant, g0, SC, controller=ctrl, params=("D",), simulations=64, **{
        k: v for k, v in kw.items() if k != "progress"})
    assert np.isinf(r.holdout_before["rms_error"])  # the start diverges
    assert not r.holdout_after["diverged"] and float(r.gains.D[0]) < 5e3
    bad = GAINS.replace(D=jnp.full(3, 1e7))
    with pytest.warns(RuntimeWarning, match="diverged"):
        r = fsmc.tune(plant, bad, SC, controller=ctrl, params=("D",), simulations=100, **kw)
    assert r.warnings and r.selected == ("start (all diverged)",)


def test_non_dominated_against_brute_force_and_a_tiny_front():
    rng = np.random.default_rng(0)
    err, eff = rng.uniform(size=40), rng.uniform(size=40)
    err[3] = np.inf
    nd = non_dominated(err, eff)
    for i in range(40):
        dominated = any(err[j] <= err[i] and eff[j] <= eff[i] and (err[j] < err[i] or eff[j] < eff[i])
                        for j in range(40) if j != i)
        assert nd[i] == (np.isfinite(err[i]) and not dominated)
    front = fsmc.tune_pareto(PLANT, GAINS, SC, simulations=400, weightings=3, **TINY)
    pts = front.non_dominated()
    assert pts and front.simulations <= 400
    for p in pts:
        assert not any(q["rms_error"] < p["rms_error"] and q["rms_force"] < p["rms_force"]
                       for q in front.points)


def test_resume_after_interruption_equals_uninterrupted(tmp_path, monkeypatch):
    kw = dict(TINY, simulations=300, checkpoint_every=3)
    full = fsmc.tune(PLANT, GAINS, SC, **kw)
    real_save, saves = checkpoint.Checkpointer.save, []

    def save_then_die(self, log, sims):
        real_save(self, log, sims)
        saves.append(sims)
        if len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint.Checkpointer, "save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        fsmc.tune(PLANT, GAINS, SC, checkpoint_dir=tmp_path, **kw)
    monkeypatch.setattr(checkpoint.Checkpointer, "save", real_save)
    assert 0 < saves[-1] < full.simulations
    tally = Tally(monkeypatch)
    resumed = fsmc.tune(PLANT, GAINS, SC, checkpoint_dir=tmp_path, **kw)
    assert resumed == full  # every field, the gains and the history included
    assert tally.n == full.simulations  # replayed entries are counted as spent
    # other settings on the same checkpoint are refused; a damaged file is refused and kept
    with pytest.raises(ValueError, match="different run"):
        fsmc.tune(PLANT, GAINS, SC, checkpoint_dir=tmp_path, **dict(kw, estimator="spsa"))
    # so is a checkpoint of another fsmc version (its tuner may ask for other evaluations)
    from fsmc import _version  # the one place the version is written (the fingerprint reads it)

    monkeypatch.setattr(_version, "__version__", fsmc.__version__ + ".other")
    with pytest.raises(ValueError, match="different run"):
        fsmc.tune(PLANT, GAINS, SC, checkpoint_dir=tmp_path, **kw)
    monkeypatch.undo()
    (tmp_path / checkpoint.FILE).write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt"):
        fsmc.tune(PLANT, GAINS, SC, checkpoint_dir=tmp_path, **kw)
    assert (tmp_path / checkpoint.FILE).read_bytes() == b"not a checkpoint"


def test_per_coordinate_parameters_move_each_coordinate():
    r = fsmc.tune(PLANT, GAINS, SC, params={"C": "per_coordinate", "D": "shared"},
                  simulations=400, **TINY)
    assert r.params == ("C", "D")
    assert np.all(np.asarray(r.gains.D) == np.asarray(r.gains.D)[0])
    sp = Space.of(GAINS, {"C": "per_coordinate", "D": "shared"})
    assert sp.d == 4 and sp.labels == ("C[0]", "C[1]", "C[2]", "D")
    np.testing.assert_allclose(np.asarray(sp.gains(np.array([0.0, 0.5, 1.0, 0.5])).C),
                               [3.0, 30.0, 300.0], rtol=1e-5)
    np.testing.assert_allclose(sp.point(sp.gains(np.array([0.2, 0.3, 0.4, 0.9]))),
                               [0.2, 0.3, 0.4, 0.9], atol=1e-6)


def test_one_set_of_defaults():
    import inspect

    from fsmc.studies import study

    sig = inspect.signature(fsmc.tune).parameters
    st = study.load()
    for k, v in search.DEFAULTS.items():
        assert sig[k].default == v, k
        if k in st.values["tune"] and k != "params":
            assert st.values["tune"][k] == v, k
    assert tuple(st.values["tune"]["params"]) == search.DEFAULTS["params"]
    assert st.spread == search.DEFAULTS["plant_spread"]


@pytest.mark.parametrize("kwargs, match", [
    (dict(params=("C", "X")), "'X' is not a tunable gain"),
    (dict(params=()), "params"),
    (dict(params=("C", "C")), "duplicates"),
    (dict(params={"C": "per_leg"}), "mode"),
    (dict(objective="speed"), "unknown objective 'speed'"),
    (dict(objective=("rms_error", "effort"), weights=(1.0,)), "weights"),
    (dict(risk="cvar:1.5"), "risk"),
    (dict(estimator="adjoint"), "estimator"),
    (dict(ensemble=0), "ensemble"),
    (dict(holdout=0), "holdout"),
    (dict(holdout=np.zeros(3)), "holdout"),
    (dict(steps=-1), "steps"),
    (dict(simulations=0), "simulations"),
    (dict(simulations="10"), "simulations"),
    (dict(simulations=20), "too small"),
    (dict(plant_spread=1.5), "plant_spread"),
    (dict(key=0), "key must be one PRNG key"),
    (dict(params=("alpha",)), "alpha"),
    (dict(params=("Gamma",)), "Gamma"),
    (dict(objective=None), "objective must be a metric name"),
    (dict(objective=3), "objective must be a metric name"),
    (dict(objective=("rms_error", "effort"), weights="ab"), "weights must be numbers"),
    (dict(objective=("rms_error", "effort"), weights=(1.0, None)), "weights must be numbers"),
    (dict(holdout_plant=fsmc.Plant.create(mass=[1.0, 1.0], force_limit=1.0)),
     "holdout_plant has n = 2 axes but the plant has n = 3"),
    # a callable objective is traced on one run before anything compiles
    (dict(objective=lambda t: t.q), r"must return one real scalar per Trajectory.*\[200, 3\]"),
    (dict(objective=lambda t: t.no_such_field), "failed on a Trajectory: AttributeError"),
])
def test_bad_tune_options_are_rejected_by_name(kwargs, match):
    g = GAINS.replace(alpha=jnp.zeros(3)) if kwargs.get("params") == ("alpha",) else GAINS
    with pytest.raises(ValueError, match=match):
        fsmc.tune(PLANT, g, SC, **{**TINY, "simulations": 200, **kwargs})


def test_constraint_penalty_and_its_gradient_against_central_differences():
    from fsmc.tuning import constraints as cons

    P = _problem(controller=fsmc.Controller())
    P.constraints = cons.parse({"peak_sensitivity": 1.05, "phase_margin": 80.0})
    u = np.array([0.7, 0.7, 0.6])
    v, g = P.penalty_and_grad(u[None])
    crit = P.criteria(u[None])[0]
    want = cons.PENALTY * (max(0.0, (crit["peak_sensitivity"] - 1.05) / 1.05)
                           + max(0.0, (80.0 - crit["phase_margin"]) / 80.0))
    assert v[0] > 0 and v[0] == pytest.approx(want, rel=1e-9)
    h = 1e-6
    # the six points in one call of the program that gave the gradient (its values only)
    vals = P.penalty_and_grad(np.concatenate([u + h * np.eye(3), u - h * np.eye(3)]))[0]
    fd = (vals[:3] - vals[3:]) / (2 * h)
    np.testing.assert_allclose(g[0], fd, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="unknown criterion 'ms'"):
        cons.parse({"ms": 2.0})
    with pytest.raises(ValueError, match="must exceed 1"):
        cons.parse({"peak_sensitivity": 0.5})


def test_a_constrained_run_meets_its_bound():
    r = fsmc.tune(PLANT, GAINS, SC, simulations=300, constraints={"peak_sensitivity": 1.5}, **TINY)
    assert r.holdout_after["peak_sensitivity"] <= 1.5
    assert "peak_sensitivity" in r.holdout_before


def test_a_tuned_gain_on_the_edge_of_the_search_box_is_named():
    """The box spans 0.1x .. 10x of the start gains (alpha: logit +- 1): an answer on its edge
    warns, naming the gain and the way to search beyond."""
    from fsmc.tuning.search import edge_warnings
    from fsmc.tuning.space import Space

    sp = Space.of(fsmc.paper_gains().replace(alpha=0.5), {"C": "shared", "g": "per_coordinate",
                                                           "alpha": "shared"})
    assert edge_warnings(sp, np.full(sp.d, 0.5)) == []
    assert edge_warnings(sp, [0.998, 0.5, 0.5, 0.5, 0.5]) == []
    w = edge_warnings(sp, [1.0, 0.5, 0.0, 0.5, 0.9995])
    assert len(w) == 3
    assert w[0].startswith("C ended on the upper edge of the search box (10x its start value)")
    assert "start from a larger C" in w[0]
    assert w[1].startswith("g[1] ended on the lower edge of the search box (0.1x")
    assert w[2].startswith("alpha ended on the upper edge of the search box (logit + 1")
