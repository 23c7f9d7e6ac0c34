"""What a user would pick instead of `fsmc.tune`, run on the same problem and budget.

`baseline(method, ...)` runs ``"random"`` (`fsmc.random_search`), ``"cmaes"`` (the `cmaes`
package's CMA-ES, population 8, restarted when it stops) or ``"tpe"`` (Optuna's TPE
sampler, multivariate) on the search box of `fsmc.tune` (`fsmc.tuning.space`), spending
simulations through the same counter (one simulation per rollout; a generation or trial that
would exceed the budget is not started), with fresh training ensembles of the run's training
stream per generation or trial, and scores the answer on the same held-out keys as
`fsmc.tune` with the same ``key``. The answer: the CMA-ES distribution mean of the run whose
last generations scored best; TPE's best trial; the random search's best point.

``cmaes`` and ``optuna`` are an optional extra: ``pip install "fsmc[baselines]"``.

Example:
    >>> res = fsmc.baseline("cmaes", plant, gains0, scenario, simulations=2000)
    >>> res.holdout_after["rms_error"]
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from fsmc.tuning import search
from fsmc.tuning.result import TuneResult

POPSIZE = 8
SIGMA0 = 0.3


def _require(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise ValueError(f"the {module!r} baseline needs the package {module!r}, which is not "
                         "installed: pip install \"fsmc[baselines]\"") from None


def check_methods(methods) -> tuple[str, ...]:
    """Names of baselines, checked (and their packages importable) before any work."""
    if isinstance(methods, str):
        methods = [m.strip() for m in methods.split(",") if m.strip()]
    methods = tuple(methods)
    for m in methods:
        if m not in BASELINES:
            raise ValueError(f"unknown baseline {m!r}; choose from {METHODS}")
        if BASELINES[m].package:
            _require(BASELINES[m].package)
    if len(set(methods)) != len(methods):
        raise ValueError(f"baselines has duplicates: {methods}")
    return methods


def baseline(method: str, plant, gains0, scenario, *, simulations: int = search.DEFAULTS["simulations"],
             controller=search.Controller(), params=search.DEFAULTS["params"],
             objective=search.DEFAULTS["objective"], weights=None, risk=search.DEFAULTS["risk"],
             ensemble: int = search.DEFAULTS["ensemble"],
             plant_spread: float = search.DEFAULTS["plant_spread"], key=None,
             holdout=search.DEFAULTS["holdout"], holdout_plant=None, environment=None,
             progress: bool = False, seed: int = 0, constraints=None,
             wall_time_s: float | None = None) -> TuneResult:
    """Run baseline ``method`` (module docstring) within ``simulations``; a `TuneResult`.
    ``wall_time_s``: also start no generation or trial once that many seconds have passed
    since the call (the held-out scoring follows), for comparisons at equal wall time."""
    (method,) = check_methods([method])
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    over = search.deadline(wall_time_s)
    if BASELINES[method].run is None:  # random search has its own driver
        return search.random_search(plant, gains0, scenario, controller=controller, params=params,
                                    objective=objective, weights=weights, risk=risk,
                                    ensemble=ensemble, plant_spread=plant_spread,
                                    simulations=simulations, key=key, holdout=holdout,
                                    holdout_plant=holdout_plant, environment=environment,
                                    constraints=constraints, wall_time_s=wall_time_s)
    search.check_count("simulations", simulations, 1)
    P, key, hold = search.setup(plant, gains0, scenario, controller, environment, params,
                                objective, weights, risk, ensemble, plant_spread, key, holdout,
                                holdout_plant, constraints=constraints)
    first = first_evaluation(method, P.ensemble)
    if simulations < first:
        raise ValueError(f"simulations={simulations} is too small for the {method} baseline's "
                         f"first evaluation ({first} simulations: "
                         + (f"{POPSIZE} gain sets x " if method == "cmaes" else "")
                         + f"{P.ensemble} members); give at least {first}")
    keys, trace = search.KeyStream(key), search.Trace(P, None)
    u = BASELINES[method].run(P, keys, simulations, trace, int(seed), over)
    warn = search.finish_warnings(trace, f"the {method} baseline")
    return search.make_result(P, u, np.full(P.d, 0.5), (method,), trace, hold, holdout_plant,
                          [dict(stage=method, simulations=P.simulations)], warn)


def first_evaluation(method: str, ensemble: int) -> int:
    """The simulations of a baseline's first evaluation, the least budget it accepts: one
    CMA-ES generation (`POPSIZE` gain sets) or one point (random search, TPE) of the ensemble."""
    return (POPSIZE if method == "cmaes" else 1) * int(ensemble)


def _cmaes(P, keys, budget, trace, seed, over=lambda: False):
    from cmaes import CMA

    E, d = P.ensemble, P.d
    rng = np.random.default_rng(seed)
    bounds = np.tile([0.0, 1.0], (d, 1))
    opt = CMA(mean=np.full(d, 0.5), sigma=SIGMA0, bounds=bounds, population_size=POPSIZE, seed=seed)
    runs, medians = [], []
    while P.simulations + POPSIZE * E <= budget and not over():
        xs = np.stack([opt.ask() for _ in range(POPSIZE)])
        L = P.loss(xs, keys.next(E))
        opt.tell([(x, float(v) if np.isfinite(v) else 1e30) for x, v in zip(xs, L)])
        medians.append(float(np.median(L)))
        trace.add(L, np.clip(opt.mean, 0, 1))
        if opt.should_stop():
            runs.append((np.clip(opt.mean, 0, 1), np.mean(medians[-5:])))
            medians = []
            opt = CMA(mean=rng.uniform(size=d), sigma=SIGMA0, bounds=bounds,
                      population_size=POPSIZE, seed=int(rng.integers(2**31)))
    if medians:
        runs.append((np.clip(opt.mean, 0, 1), np.mean(medians[-5:]) if len(medians) >= 5 else np.inf))
    return min(runs, key=lambda r: r[1])[0] if runs else np.full(d, 0.5)


def _tpe(P, keys, budget, trace, seed, over=lambda: False):
    optuna = _require("optuna")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    E, d = P.ensemble, P.d
    sampler = optuna.samplers.TPESampler(seed=seed, multivariate=True)
    study = optuna.create_study(sampler=sampler)
    best_u, best_l = np.full(d, 0.5), np.inf
    while P.simulations + E <= budget and not over():
        trial = study.ask()
        u = np.array([trial.suggest_float(f"u{i}", 0.0, 1.0) for i in range(d)])
        L = float(P.loss(u[None], keys.next(E))[0])
        study.tell(trial, L if np.isfinite(L) else 1e3)
        if L < best_l:
            best_u, best_l = u, L
        trace.add([L], best_u)
    return best_u


class Baseline(NamedTuple):
    """A baseline: its search ``run(P, keys, budget, trace, seed, over) -> u`` (``over()``: the
    wall-time budget is spent; None: random search,
    `fsmc.tuning.search.random_search`) and the package it needs (None: none)."""

    run: Callable | None
    package: str | None


BASELINES = {"random": Baseline(None, None), "cmaes": Baseline(_cmaes, "cmaes"),
             "tpe": Baseline(_tpe, "optuna")}
METHODS = tuple(BASELINES)
