"""Metrics of runs without storing their trajectories: `evaluate` and its batched core.

`rollout_metrics` drives the one step (`fsmc.rollout.step`) over the scenario and carries
only the running sums of the requested metrics. It takes records with leading batch axes
(gains (B, 1, n) against keys (1, K), plants (1, E, n), ...), so one call evaluates a whole
batch leg-first; `evaluate` is its checked, jitted single-run form. The numbers equal
`fsmc.metrics` applied to `simulate`'s trajectory, except that a run that diverged (or whose
values break their rules, which is only detectable at run time under tracing) scores
``inf`` in every metric: a frozen diverged state never looks good.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp

from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.metrics import safe_sqrt
from fsmc.model.lanes import each, total, zeros as lane_zeros
from fsmc.rollout.driver import default_segment, rollout
from fsmc.rollout.step import Loop
from fsmc.rollout.validate import check_inputs

# metric -> (what it needs of a sample, unit)
METRICS = ("rms_error", "max_error", "rms_force", "chattering", "force_error")
UNITS = {"rms_error": "m", "max_error": "m", "rms_force": "N", "chattering": "N/sample",
         "force_error": "N"}


def role_indices(roles, n: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The coordinates the error metrics and the force error cover: the ``"motion"`` and the
    ``"force"`` coordinates of ``roles`` (each all n when there is none of that role)."""
    roles = ("motion",) * n if roles is None else tuple(roles)
    motion = tuple(c for c, r in enumerate(roles) if r == "motion") or tuple(range(n))
    force = tuple(c for c, r in enumerate(roles) if r == "force") or tuple(range(n))
    return motion, force


def _accumulator(metrics: tuple[str, ...], fm, n_axes: int, shape, dtype, roles=None):
    """Initial sums and the fold ``observe(acc, sample, x)`` for ``metrics``: the errors over
    the motion coordinates, the force error over the force coordinates (`role_indices`)."""
    motion, force = role_indices(roles, n_axes)
    pick = lambda lanes, idx: tuple(lanes[c] for c in idx)
    zeros = lambda m=n_axes: lane_zeros(m, shape, dtype)
    acc0 = {}
    if "rms_error" in metrics:
        acc0["e2"] = zeros(len(motion))
    if "max_error" in metrics:
        acc0["e_max"] = zeros(len(motion))
    if "rms_force" in metrics:
        acc0["f2"] = zeros()
    if "chattering" in metrics:
        acc0["df"], acc0["f_last"] = zeros(), zeros()
    if "force_error" in metrics:
        acc0["ferr2"] = zeros(len(force))

    def observe(acc, s, x):
        out = {}
        if "e2" in acc or "e_max" in acc:  # sample k: the true state before the update
            e = pick(each(lambda a, b: a - b, fm.phi(s.q), x.phi_ref), motion)
            if "e2" in acc:
                out["e2"] = each(lambda a, v: a + v * v, acc["e2"], e)
            if "e_max" in acc:
                out["e_max"] = each(lambda a, v: jnp.maximum(a, jnp.abs(v)), acc["e_max"], e)
        if "f2" in acc:
            out["f2"] = each(lambda a, f: a + f * f, acc["f2"], s.force)
        if "df" in acc:
            out["df"] = each(lambda a, f, fl: a + jnp.where(x.k == 0, 0.0, jnp.abs(f - fl)),
                             acc["df"], s.force, acc["f_last"])
            out["f_last"] = s.force
        if "ferr2" in acc:
            ferr = pick(each(lambda a, b: a - b, fm.to_function(s.q, s.f_env), x.f_ref), force)
            out["ferr2"] = each(lambda a, v: a + v * v, acc["ferr2"], ferr)
        return out, None

    return acc0, observe


def _finish(acc: dict, n: int, n_axes: int) -> dict:
    """Means over the n samples and the n_axes axes or the coordinates each metric covers."""
    out = {}
    if "e2" in acc:
        out["rms_error"] = safe_sqrt(total(acc["e2"]) / (len(acc["e2"]) * n))
    if "e_max" in acc:
        out["max_error"] = functools.reduce(jnp.maximum, acc["e_max"])
    if "f2" in acc:
        out["rms_force"] = safe_sqrt(total(acc["f2"]) / (n_axes * n))
    if "df" in acc:
        out["chattering"] = total(acc["df"]) / (n_axes * max(n - 1, 1))
    if "ferr2" in acc:
        out["force_error"] = safe_sqrt(total(acc["ferr2"]) / (len(acc["ferr2"]) * n))
    return out


def rollout_metrics(plant: Plant, gains: Gains, scenario: Scenario, key: jax.Array,
                    environment: Environment | None, controller: Controller,
                    segment: int | None = None,
                    metrics: Sequence[str] = METRICS) -> dict[str, jax.Array]:
    """Unchecked, untransformed core of `evaluate`, over whatever batch the records carry.

    Each record may have leading batch axes before its per-axis axis, broadcasting against
    the others and the key array's shape; every returned metric, ``diverged`` and
    ``invalid`` has the broadcast batch shape. ``segment`` is the checkpointed scan's
    segment length (default about sqrt(N); ``scenario.n_steps`` for a plain scan).
    """
    metrics = tuple(metrics)
    loop = Loop.of(controller, scenario, environment)
    p = loop.prepare(plant, gains, scenario, key, environment)
    state0 = loop.init(p, scenario)
    xs = loop.inputs(scenario)
    n = scenario.n_steps
    n_axes = len(state0.q)
    acc0, observe = _accumulator(metrics, controller.function_map, n_axes, p.shape,
                                 state0.q[0].dtype, controller.roles)
    seg = default_segment(n) if segment is None else int(segment)
    _, diverged, acc, _ = rollout(loop, p, state0, xs, observe, acc0, segment=seg)
    out = {m: jnp.where(diverged, jnp.inf, v) for m, v in _finish(acc, n, n_axes).items()}
    out["diverged"] = diverged
    out["invalid"] = p.invalid
    return out


def check_metrics(metrics: Sequence[str]) -> tuple[str, ...]:
    if isinstance(metrics, str):
        metrics = (metrics,)
    metrics = tuple(metrics)
    if not metrics:
        raise ValueError("metrics must name at least one metric")
    for m in metrics:
        if m not in METRICS:
            raise ValueError(f"unknown metric {m!r}; choose from {METRICS}")
    return tuple(dict.fromkeys(metrics))


@functools.partial(jax.jit, static_argnames=("controller", "metrics", "segment"))
def _evaluate(plant, gains, scenario, key, environment, controller, metrics, segment):
    return rollout_metrics(plant, gains, scenario, key, environment, controller, segment, metrics)


def evaluate(plant: Plant, gains: Gains, scenario: Scenario, *,
             controller: Controller = Controller(), key: jax.Array | None = None,
             metrics: Sequence[str] = ("rms_error",), environment: Environment | None = None,
             segment: int | None = None, operator=None) -> dict[str, jax.Array]:
    """Metrics of one run without storing its trajectory; differentiable, jit/vmap-able.

    Returns a dict metric name -> scalar, plus ``"diverged"`` and ``"invalid"`` (bools).
    Metrics: ``rms_error`` and ``max_error`` [m] (function space, true state), ``rms_force``
    [N], ``chattering`` [N/sample], ``force_error`` [N] (RMS of ``J f_env - f_ref``). With
    `fsmc.Controller.roles` the errors cover the motion coordinates and the force error the
    force coordinates (a bilateral pair: the position error ``x1 - x2`` and ``F_h - F_e``). A run
    that diverged, or whose (traced) values break their rules, scores ``inf`` in every
    metric. ``segment`` sets the checkpointed scan segment (default ~sqrt(N)).

    Example:
        >>> m = fsmc.evaluate(plant, gains, scenario, key=jax.random.key(0),
        ...                   metrics=("rms_error", "rms_force"))
        >>> jax.grad(lambda g: fsmc.evaluate(plant, g, scenario)["rms_error"])(gains)
    """
    metrics = check_metrics(metrics)
    environment = Environment.combine(environment, operator, getattr(plant, "n", None) or 0)
    check_inputs(plant, gains, scenario, controller, environment, key)
    if segment is not None and (not isinstance(segment, int) or isinstance(segment, bool) or segment < 1):
        raise ValueError(f"segment must be a positive int, got {segment!r}")
    if key is None:
        key = jax.random.key(0)
    return _evaluate(plant, gains, scenario, key, environment, controller, metrics, segment)
