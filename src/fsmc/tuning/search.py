"""Tuning the gains for a robust objective under one simulation budget.

`tune` spends ``simulations`` rollouts (its one knob) in stages, every stage one batched
leg-first rollout at a time:

1. **Global**: CMA-ES written in JAX (`fsmc.tuning.cmaes`) over the unit box of the search
   space (0.1x-10x of the start gains, log scale; `fsmc.tuning.space`), population
   ``4 + 3 ln d`` rounded up to a multiple of 4, each generation one rollout of the
   population against a fresh ensemble (common random numbers within a generation): a
   quarter of ``ensemble`` for the first 25 generations (within a third of the budget),
   half until half the budget is spent, all of it after (`fsmc.tuning.stages.global_members`).
   Samples outside the box are evaluated at their projection and told with a penalty, so
   an optimum on the box's edge is reached (`fsmc.tuning.cmaes`).
   A space with per-coordinate gains is searched here with every gain shared (the gradient
   stage then moves each coordinate). Restarts with a doubled population (IPOP) from a
   random point when the step size collapses or the median stalls.
2. **Probe**: after 30 % of the budget (15 % in more than 8 dimensions) the blended gradient
   estimator's agreement test (`fsmc.tuning.gradients`) runs at the CMA mean and the best
   recent points. A point where the pathwise gradient is trusted starts the gradient stage;
   otherwise CMA-ES goes on and probes again later; after two failed probes the gradient is
   given up for the run, and CMA-ES spends the budget.
3. **Gradient refinement**: projected Adam in the box with the chosen estimator (``blended``
   by default: the agreement test at every step, zeroth order where the pathwise gradient is
   distrusted), a first step tied to the CMA spread, cosine-decayed over exactly the steps
   the remaining budget allows (or ``steps``). A step that makes the measured loss clearly
   worse is undone and the step size halved; two distrusted steps in a row hand the budget
   back to a local CMA-ES.
4. **Selection**: 5 % of the budget scores the candidates (each CMA run's mean and the mean
   over its last generations, the gradient stage's best iterate and Polyak average) on one
   fresh ensemble; the preferred one is kept unless another beats it by more than two
   standard errors of the paired difference.

The winner is evaluated on held-out keys (disjoint from training; not counted).
``TuneResult.simulations`` counts every rollout spent (a gradient rollout counts 3), and
never exceeds ``simulations``. README "Tuning" has the measurements behind these choices.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.validate import check_inputs, check_plant
from fsmc.tuning import gradients as gr
from fsmc.tuning.cmaes import population_size
from fsmc.tuning.checkpoint import Checkpointer, fingerprint
from fsmc.tuning.objectives import make_objective, parse_risk
from fsmc.tuning.problem import (Problem, Recorder, holdout_keys, member_keys,  # noqa: F401
                                 perturb_plant, training_stream)
from fsmc.tuning.result import TuneResult
from fsmc.tuning.space import Space

ESTIMATORS = tuple(gr.ESTIMATORS) + ("none",)
GRADIENTS = ESTIMATORS  # the study's name for the choice

# The defaults of `tune`, `random_search` and the study files, declared once.
DEFAULTS = dict(params=("C", "D", "g", "g_v"), objective="rms_error", risk="mean", ensemble=8,
                plant_spread=0.1, simulations=4000, estimator="blended", holdout=16,
                checkpoint_every=20)

from fsmc.tuning.stages import (SELECT_SHARE, SIGMA0, KeyStream, Trace,  # noqa: F401
                                staged_search, global_members)


# ---------------------------------------------------------------- input checks

def check_count(name, v, lo):
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
        raise ValueError(f"{name} must be an int >= {lo}, got {v!r}")
    return int(v)


def _holdout(holdout, key):
    """Held-out keys from an int (the run's own) or the user's key array."""
    if isinstance(holdout, (int, np.integer)) and not isinstance(holdout, bool):
        return holdout_keys(key, check_count("holdout", holdout, 1))
    try:
        keys = jnp.asarray(holdout)
    except TypeError:
        raise ValueError(f"holdout must be a count >= 1 or an array of PRNG keys, got {holdout!r}") from None
    if not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) or keys.ndim != 1 or len(keys) < 1:
        raise ValueError("holdout must be a count >= 1 or a 1-d array of typed PRNG keys "
                         f"(jax.random.split(jax.random.key(s), n)), got dtype {keys.dtype} and "
                         f"shape {keys.shape}")
    return keys


def _check_key(key):
    if key is None:
        return jax.random.key(0)
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.wrap_key_data(jnp.asarray(key))  # a raw uint32[2] key
    return key


def setup(plant, gains0, scenario, controller, environment, params, objective, weights, risk,
          ensemble, plant_spread, key, holdout, holdout_plant, recorder=None, constraints=None):
    """The checked problem, key and held-out keys shared by every tuner."""
    check_inputs(plant, gains0, scenario, controller, environment, key)
    key = _check_key(key)
    space = Space.of(gains0, params)
    check_count("ensemble", ensemble, 1)
    if isinstance(plant_spread, bool) or not isinstance(plant_spread, (int, float)) or not (
            0.0 <= plant_spread < 1.0):
        raise ValueError(f"plant_spread must be a number in [0, 1), got {plant_spread!r}")
    if holdout_plant is not None:
        check_plant(holdout_plant)
        if holdout_plant.n != plant.n:
            raise ValueError(f"holdout_plant has n = {holdout_plant.n} axes but the plant has "
                             f"n = {plant.n}: the held-out runs use the same controller and "
                             f"scenario")
    obj = make_objective(objective, weights)
    obj.check(plant, gains0, scenario, environment, controller)
    from fsmc.tuning import constraints as cons

    problem = Problem(plant, space, scenario, controller, environment, obj, parse_risk(risk),
                      float(plant_spread), recorder, cons.parse(constraints))
    problem.ensemble = int(ensemble)
    return problem, key, _holdout(holdout, key)


def min_simulations(n_params: int, ensemble: int) -> int:
    """The smallest budget `tune` accepts: one generation of the global stage, plus the
    selection's share."""
    lam = population_size(n_params)
    e_g = global_members(ensemble, 0, 0, 1)
    return math.ceil(lam * e_g / (1 - SELECT_SHARE)) + 1


def _fingerprint(P: Problem, key, **settings) -> str:
    """The run's identity for its checkpoint: its inputs, settings and the fsmc version (a
    checkpoint replays the evaluations the tuner asked for, so another version's is refused)."""
    from fsmc._version import __version__

    return fingerprint(
        version=__version__, plant=P.plant, gains0=P.space.gains0, scenario=P.scenario,
        controller=repr(P.controller), environment=P.environment, params=P.space.params,
        objective=P.objective.name, risk=P.risk, plant_spread=P.plant_spread,
        key=jax.random.key_data(key), **settings)


EDGE = 1e-3  # a tuned coordinate this close to 0 or 1 sits on the edge of the search box


def edge_warnings(space, u) -> list[str]:
    """One warning per coordinate of ``u`` on the edge of the search box: the optimum may lie
    beyond it (a wider range needs other start gains, since the box spans 0.1x .. 10x)."""
    out = []
    for label, x in zip(space.labels, np.asarray(u, dtype=float)):
        if x <= EDGE or x >= 1.0 - EDGE:
            low = x <= EDGE
            where = (("logit - 1" if low else "logit + 1") if label.startswith("alpha") else
                     ("0.1x" if low else "10x"))
            out.append(f"{label} ended on the {'lower' if low else 'upper'} edge of the search "
                       f"box ({where} its start value): the best value may lie beyond it; "
                       f"start from a {'smaller' if low else 'larger'} {label} to search there")
    return out


def make_result(P, x_best, gains0_point, selected, trace, hold, holdout_plant, stages, warn_list):
    space = P.space
    warn_list = list(warn_list) + edge_warnings(space, x_best)
    before, after = P.report(np.stack([gains0_point, x_best]), hold, holdout_plant)
    pts = np.asarray(trace.points) if trace.points else np.zeros((0, space.d))
    gh = {}
    if len(pts):
        gs = jax.vmap(space.gains)(jnp.asarray(pts, P.dtype))
        gh = {p: np.asarray(getattr(gs, p)) for p in space.names}
    return TuneResult(
        gains=space.gains(jnp.asarray(x_best, P.dtype)), history=np.asarray(trace.best, dtype=float),
        history_simulations=np.asarray(trace.sims, dtype=np.int64), gains_history=gh,
        holdout_before=before, holdout_after=after, simulations=P.simulations,
        params=space.names, selected=tuple(selected), stages=list(stages),
        warnings=tuple(warn_list))


def finish_warnings(trace, what) -> list[str]:
    out = []
    if trace.all_diverged:
        out.append(f"every gain set {what} evaluated diverged (or scored inf): the result is the "
                   "start gains' point; check the plant, the scenario and the start gains")
        warnings.warn(out[-1], RuntimeWarning, stacklevel=3)
    return out


def tune(plant: Plant, gains0: Gains, scenario: Scenario, *,
         controller: Controller = Controller(),
         params: Sequence[str] | dict = DEFAULTS["params"],
         objective: str | Callable | Sequence[str] = DEFAULTS["objective"],
         weights: Sequence[float] | dict | None = None, risk: str = DEFAULTS["risk"],
         ensemble: int = DEFAULTS["ensemble"], plant_spread: float = DEFAULTS["plant_spread"],
         simulations: int = DEFAULTS["simulations"], steps: int | None = None,
         estimator: str = DEFAULTS["estimator"], key: jax.Array | None = None,
         holdout=DEFAULTS["holdout"], holdout_plant: Plant | None = None,
         checkpoint_dir: str | None = None, checkpoint_every: int = DEFAULTS["checkpoint_every"],
         progress: bool = True, environment: Environment | None = None,
         constraints: dict | None = None) -> TuneResult:
    """Tune ``params`` of ``gains0`` for a robust objective within ``simulations`` rollouts.

    ``params``: gain names (each shared by the three coordinates) or a mapping name ->
    ``"shared"`` | ``"per_coordinate"``. ``objective``: a metric name (``rms_error``,
    ``max_error``, ``rms_force``/``effort``, ``chattering``, ``force_error``), several names
    with ``weights``, or a callable ``Trajectory -> scalar``. ``risk``: ``"mean"``, ``"max"``
    or ``"cvar:ALPHA"`` over the ``ensemble`` members (fresh disturbance keys each time;
    ``plant_spread`` perturbs mass, friction and gravity load per member by U(1-s, 1+s)).
    ``simulations``: the budget, allocated between the stages (module docstring); ``steps``
    caps the gradient stage (0: CMA-ES only). ``estimator``: ``"blended"``, ``"pathwise"``,
    ``"spsa"`` or ``"none"`` (no gradient stage). ``holdout``: a count of the run's own
    held-out keys, or your keys (an array of PRNG keys); ``holdout_plant``: score every
    held-out key on this plant (default: each key with its own plant draw, as in training).
    With ``checkpoint_dir`` the run records its evaluations atomically every
    ``checkpoint_every`` of them and, called again, replays them and continues (the result
    equals the uninterrupted run's); a checkpoint of other settings is an error.
    ``constraints``: bounds on frequency-domain criteria, ``{"peak_sensitivity": 2.0}``
    (`fsmc.tuning.constraints`), enforced by a penalty; the held-out reports give each.

    Example:
        >>> res = fsmc.tune(fsmc.paper_plant(), fsmc.paper_gains(),
        ...                 fsmc.paper_scenario(horizon=0.5), simulations=2000)
        >>> res.holdout_after["rms_error"], res.simulations
    """
    check_count("simulations", simulations, 1)
    if steps is not None:
        check_count("steps", steps, 0)
    check_count("checkpoint_every", checkpoint_every, 1)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    P, key, hold = setup(plant, gains0, scenario, controller, environment, params, objective,
                         weights, risk, ensemble, plant_spread, key, holdout, holdout_plant,
                         constraints=constraints)
    need = min_simulations(len(P.space.params), P.ensemble)
    if simulations < need:
        raise ValueError(f"simulations={simulations} is too small for one generation of the "
                         f"global stage and the selection; give at least {need}")
    ckpt, replay = None, None
    if checkpoint_dir is not None:
        ckpt = Checkpointer(checkpoint_dir, _fingerprint(
            P, key, ensemble=int(ensemble), simulations=int(simulations), steps=steps,
            estimator=estimator, constraints=P.constraints, tuner="staged/1"))
        loaded = ckpt.load()
        if loaded is not None:
            replay = loaded[0]
        state = {"n": 0}

        def on_record(log, sims):
            state["n"] += 1
            if state["n"] % checkpoint_every == 0:
                ckpt.save(log, sims)

        P.recorder = Recorder(replay, on_record)
    from tqdm.auto import tqdm

    bar = tqdm(total=simulations, desc="tune", unit="sim", disable=not progress)
    trace = Trace(P, bar)
    seed = int(np.asarray(jax.random.key_data(jax.random.fold_in(key, 11))).ravel()[-1])
    try:
        x_best, chosen, stages = staged_search(P, KeyStream(key), simulations, estimator, steps, seed, trace)
    finally:
        bar.close()
    if ckpt is not None:
        ckpt.save(P.recorder.log, P.simulations)
    x0 = np.full(P.d, 0.5)
    warn = finish_warnings(trace, "the tuner")
    if trace.all_diverged:
        x_best, chosen = x0, "start (all diverged)"
    return make_result(P, x_best, x0, (chosen,), trace, hold, holdout_plant, stages, warn)


def deadline(wall_time_s: float | None) -> Callable[[], bool]:
    """A clock for a wall-time budget: ``over()`` is True once ``wall_time_s`` seconds have
    passed since this call (never, for None). A search checks it before it starts a batch, so
    a batch started in time runs to its end."""
    if wall_time_s is None:
        return lambda: False
    if not isinstance(wall_time_s, (int, float)) or isinstance(wall_time_s, bool) or \
            not np.isfinite(wall_time_s) or wall_time_s <= 0:
        raise ValueError(f"wall_time_s must be a positive number of seconds, got {wall_time_s!r}")
    import time

    end = time.perf_counter() + float(wall_time_s)
    return lambda: time.perf_counter() >= end


def random_search(plant: Plant, gains0: Gains, scenario: Scenario, *,
                  controller: Controller = Controller(),
                  params: Sequence[str] | dict = DEFAULTS["params"],
                  objective: str | Callable | Sequence[str] = DEFAULTS["objective"],
                  weights=None, risk: str = DEFAULTS["risk"], ensemble: int = DEFAULTS["ensemble"],
                  plant_spread: float = DEFAULTS["plant_spread"],
                  simulations: int = DEFAULTS["simulations"], key: jax.Array | None = None,
                  holdout=DEFAULTS["holdout"], holdout_plant: Plant | None = None,
                  environment: Environment | None = None, progress: bool = False,
                  constraints: dict | None = None, wall_time_s: float | None = None) -> TuneResult:
    """The baseline: ``simulations // ensemble`` points drawn uniformly in the search box
    (the space `tune` searches), each scored on one training ensemble (the same keys for all:
    common random numbers); the best is evaluated on the same held-out keys as `tune` with
    ``key``. ``wall_time_s``: also stop drawing batches once that many seconds have passed
    since the call (`deadline`)."""
    check_count("simulations", simulations, 1)
    over = deadline(wall_time_s)
    P, key, hold = setup(plant, gains0, scenario, controller, environment, params, objective,
                         weights, risk, ensemble, plant_spread, key, holdout, holdout_plant,
                         constraints=constraints)
    if simulations < ensemble:
        raise ValueError(f"simulations={simulations} is too small for random search's first "
                         f"point ({ensemble} simulations: one point x {ensemble} members); give "
                         f"at least {ensemble}")
    n = simulations // ensemble
    seed = int(np.asarray(jax.random.key_data(jax.random.fold_in(key, 7))).ravel()[-1])
    rng = np.random.default_rng(seed)  # drawn batch by batch: the same points as all at once
    keys = member_keys(training_stream(key), -1, ensemble)
    trace = Trace(P, None)
    best_u, best_l = np.full(P.d, 0.5), np.inf
    for i in range(0, n, 64):
        if over():
            n = i
            break
        pts = rng.uniform(size=(min(64, n - i), P.d))
        L = P.loss(pts, keys)
        j = int(np.argmin(L))
        if L[j] < best_l:
            best_u, best_l = pts[j], float(L[j])
        trace.add(L, best_u)
    warn = finish_warnings(trace, "the random search")
    return make_result(P, best_u, np.full(P.d, 0.5), ("random",), trace, hold, holdout_plant,
                   [dict(stage="random", simulations=P.simulations, points=n)], warn)


def holdout_curve(result: TuneResult, plant, gains0, scenario, *, points: int = 8, **kwargs) -> dict:
    """Held-out RMS error of a result's incumbent gains at up to ``points`` moments of its
    run (log-spaced in simulations), on the held-out keys `tune` with the same arguments
    uses; not counted as simulations. Returns {"simulations": [...], "rms_error": [...],
    "objective": [...]}."""
    kw = {k: v for k, v in kwargs.items() if k in (
        "controller", "params", "objective", "weights", "risk", "ensemble", "plant_spread",
        "key", "holdout", "holdout_plant", "environment", "constraints")}
    kw.setdefault("controller", Controller())
    P, key, hold = setup(plant, gains0, scenario, kw.get("controller"), kw.get("environment"),
                         kw.get("params", DEFAULTS["params"]), kw.get("objective", DEFAULTS["objective"]),
                         kw.get("weights"), kw.get("risk", DEFAULTS["risk"]),
                         kw.get("ensemble", DEFAULTS["ensemble"]),
                         kw.get("plant_spread", DEFAULTS["plant_spread"]), kw.get("key"),
                         kw.get("holdout", DEFAULTS["holdout"]), kw.get("holdout_plant"),
                         constraints=kw.get("constraints"))
    n = np.asarray(result.history_simulations)
    if not len(n) or not result.gains_history:
        return {"simulations": [], "rms_error": [], "objective": []}
    idx = np.unique(np.searchsorted(n, np.geomspace(max(n[0], 1), n[-1], points), side="left"))
    idx = np.clip(idx, 0, len(n) - 1)
    U = []
    for i in idx:
        g = gains0.replace(**{p: jnp.asarray(result.gains_history[p][i]) for p in P.space.names})
        U.append(P.space.point(g))
    reps = P.report(np.stack(U), hold, kw.get("holdout_plant"))
    return {"simulations": [int(n[i]) for i in idx], "rms_error": [r["rms_error"] for r in reps],
            "objective": [r["objective"] for r in reps]}
