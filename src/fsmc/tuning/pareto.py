"""A Pareto front of accuracy against effort: tracking error against RMS force (or chattering).

`tune_pareto` tunes ``weightings`` trade-offs at once: weighting w minimises

    log( mean error / error0 + w * mean effort / effort0 )

over the ensemble (error0, effort0: the start gains' values on the first ensemble), with one
CMA-ES per weighting, all in lockstep, so that each generation of every weighting is one
batched rollout (the weightings x population gain sets against the ensemble; both metrics
come from the same rollouts). The weights are log-spaced over ``weight_range``. Each
weighting's answer (its CMA-ES mean) is scored on the held-out keys, and the non-dominated
set of those answers (no other answer has both lower error and lower effort) is returned
with the start gains' point. A weighted sum reaches the convex part of the front.

Example:
    >>> front = fsmc.tune_pareto(plant, fsmc.paper_gains(), scenario, simulations=8000)
    >>> [(p["rms_error"], p["rms_force"]) for p in front.points if p["non_dominated"]]
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.rollout.evaluation import rollout_metrics
from fsmc.tuning import cmaes as cj
from fsmc.tuning import search
from fsmc.tuning.objectives import Objective

EFFORTS = ("rms_force", "chattering")
ERRORS = ("rms_error", "max_error", "force_error")


@dataclasses.dataclass(frozen=True)
class ParetoFront:
    """points: one dict per weighting (weight, gains, held-out rms_error and effort,
    non_dominated); start: the start gains' held-out point; simulations spent."""

    points: list
    start: dict
    error: str
    effort: str
    simulations: int

    def non_dominated(self) -> list:
        return [p for p in self.points if p["non_dominated"]]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def non_dominated(err: np.ndarray, eff: np.ndarray) -> np.ndarray:
    """Mask of the points no other point dominates (<= in both, < in one)."""
    err, eff = np.asarray(err, float), np.asarray(eff, float)
    keep = np.isfinite(err) & np.isfinite(eff)
    for i in range(len(err)):
        if not keep[i]:
            continue
        dom = (err <= err[i]) & (eff <= eff[i]) & ((err < err[i]) | (eff < eff[i]))
        if np.any(dom & np.isfinite(err) & np.isfinite(eff)):
            keep[i] = False
    return keep


@functools.lru_cache(maxsize=16)
def _pair_objective(error: str, effort: str) -> Objective:
    def reduce(out):
        v = jnp.stack([out[error], out[effort]], axis=-1)
        return jnp.where(out["diverged"][..., None], jnp.inf, v)

    def fn(plant, gains, scenario, keys, env, ctrl):
        return reduce(rollout_metrics(plant, gains, scenario, keys, env, ctrl, metrics=(error, effort)))

    return Objective(f"pareto({error},{effort})", fn, reduce)


def tune_pareto(plant, gains0, scenario, *, simulations: int = 16000, weightings: int = 8,
                weight_range=(0.01, 100.0), error: str = "rms_error", effort: str = "rms_force",
                controller=search.Controller(), params=search.DEFAULTS["params"],
                ensemble: int = search.DEFAULTS["ensemble"],
                plant_spread: float = search.DEFAULTS["plant_spread"], key=None,
                holdout=search.DEFAULTS["holdout"], holdout_plant=None, environment=None,
                progress: bool = True) -> ParetoFront:
    """Tune ``weightings`` trade-offs of ``error`` against ``effort`` within ``simulations``
    in total (module docstring)."""
    search.check_count("simulations", simulations, 1)
    search.check_count("weightings", weightings, 2)
    if effort not in EFFORTS:
        raise ValueError(f"effort must be one of {EFFORTS}, got {effort!r}")
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    lo, hi = (float(v) for v in weight_range)
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"weight_range must be two finite numbers 0 < lo < hi, got {weight_range!r}")
    P, key, hold = search.setup(plant, gains0, scenario, controller, environment, params,
                                error, None, "mean", ensemble, plant_spread, key, holdout,
                                holdout_plant)
    P.objective = _pair_objective(error, effort)
    W, d, E = weightings, P.d, P.ensemble
    weights = np.geomspace(lo, hi, W)
    lam = cj.population_size(d)
    if (W * lam + 1) * E > simulations:
        raise ValueError(f"simulations={simulations} is too small for one generation of "
                         f"{W} weightings x {lam} gain sets x {E} members; give at least "
                         f"{(W * lam + 1) * E}")
    keys = search.KeyStream(key)

    def values(U, ks):
        B = len(U)
        (m,) = P.recorder.call(B * len(ks), ((B, len(ks), 2),),
                               lambda: (P.objective_matrix(U, ks),))
        return m

    ref = values(np.full((1, d), 0.5), keys.next(E))[0]  # (E, 2)
    err0, eff0 = (float(np.mean(ref[:, i])) for i in range(2))
    if not (np.isfinite(err0) and np.isfinite(eff0) and err0 > 0 and eff0 > 0):
        raise ValueError("the start gains diverge or give zero error/effort on the first "
                         "ensemble; start the front from gains that run")
    p = cj.params(d, lam)
    states = [cj.init(np.full(d, 0.5), search.SIGMA0, jax.random.fold_in(key, 100 + w)) for w in range(W)]
    from tqdm.auto import tqdm

    bar = tqdm(total=simulations, desc="pareto", unit="sim", disable=not progress)
    while P.simulations + W * lam * E <= simulations:
        asked = [cj.ask_jit(s, p) for s in states]
        X, pen = cj.repair(np.concatenate([np.asarray(x) for _, x in asked]))  # (W * lam, d)
        M = values(X, keys.next(E))  # (W * lam, E, 2)
        m = np.mean(M, axis=1).reshape(W, lam, 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            L = np.log(m[..., 0] / err0 + weights[:, None] * m[..., 1] / eff0)
        L = np.where(np.isfinite(L), L, np.inf) + pen.reshape(W, lam)
        states = [cj.tell_jit(s, p, x, jnp.asarray(L[w], jnp.float32))
                  for w, ((s, x)) in enumerate(asked)]
        bar.n = P.simulations
        bar.refresh()
    bar.close()
    U = np.stack([cj.answer(s) for s in states] + [np.full(d, 0.5)])
    P.objective = search.make_objective(error)
    reps = P.report(U, hold, holdout_plant)
    err = np.array([r[error] for r in reps[:-1]])
    eff = np.array([r[effort] for r in reps[:-1]])
    nd = non_dominated(err, eff)
    space = P.space
    from fsmc.tuning.result import gains_dict

    pts = [dict(weight=float(weights[w]), gains=gains_dict(space.gains(jnp.asarray(U[w], P.dtype))),
                **{error: float(err[w]), effort: float(eff[w])}, non_dominated=bool(nd[w]))
           for w in range(W)]
    start = {error: reps[-1][error], effort: reps[-1][effort], "gains": gains_dict(gains0)}
    return ParetoFront(pts, start, error, effort, P.simulations)
