"""Tuning objectives (per ensemble member) and risk measures (over the members)."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.rollout.evaluation import METRICS, rollout_metrics

ALIASES = {"effort": "rms_force"}
# frequency-domain criteria an objective may add (`fsmc.analysis.criteria`, smaller is better):
# each is a property of the gain set, not of a rollout, so it adds to every member's value
CRITERIA = ("hybrid_deviation", "peak_sensitivity", "max_pole_real")


@dataclasses.dataclass(frozen=True)
class Objective:
    """``fn(plant, gains, scenario, keys, environment, controller) -> values`` with a name,
    over whatever batch the records and keys carry (leading axes, broadcasting; see
    `fsmc.rollout.evaluation.rollout_metrics`). A run that diverged scores ``inf``."""

    name: str
    fn: Callable
    # ``values = from_metrics(rollout_metrics(...))`` where the objective is a function of the
    # metrics (every named objective): the tuner then takes the objective and the held-out
    # report from one rollout, with one compiled program for both.
    from_metrics: Callable | None = None
    # ((criterion, weight), ...): frequency-domain criteria of the gain set (`CRITERIA`),
    # weighted and added to every member's value by the tuner (`fsmc.tuning.problem`)
    criteria: tuple = ()
    # the user's ``Trajectory -> scalar`` of a callable objective (None for named metrics)
    trajectory_fn: Callable | None = None

    def __call__(self, *args):
        return self.fn(*args)

    def check(self, plant, gains, scenario, environment, controller) -> None:
        """Refuse a callable objective that does not give one real number per run, before
        anything compiles (its shape is traced on one run, `jax.eval_shape`)."""
        if self.trajectory_fn is None:
            return
        from fsmc.rollout.simulation import run_trajectory

        def value():
            traj = run_trajectory(plant, gains, scenario, jax.random.key(0), environment,
                                  controller)
            return self.trajectory_fn(traj)

        try:
            out = jax.eval_shape(value)
        except Exception as e:  # the callable itself failed on a Trajectory
            raise ValueError(f"objective {self.name!r} failed on a Trajectory: "
                             f"{type(e).__name__}: {e}") from e
        leaves = jax.tree_util.tree_leaves(out)
        if (len(leaves) != 1 or not hasattr(leaves[0], "shape") or leaves[0].shape != ()
                or not (jnp.issubdtype(leaves[0].dtype, jnp.floating)
                        or jnp.issubdtype(leaves[0].dtype, jnp.integer))):
            got = (", ".join(f"{getattr(x, 'dtype', type(x).__name__)}{list(getattr(x, 'shape', ()))}"
                             for x in leaves) or "nothing")
            raise ValueError(f"objective {self.name!r} must return one real scalar per "
                             f"Trajectory (its value for that run), got {got}")


def _metric_reduce(names: tuple[str, ...], weights: tuple[float, ...]) -> Callable:
    def reduce(out):
        value = sum(w * out[n] for n, w in zip(names, weights))
        # a diverged run freezes its state, and a frozen state can score well: reject it
        return jnp.where(out["diverged"], jnp.inf, value)

    return reduce


def _metric_objective(names: tuple[str, ...], weights: tuple[float, ...]) -> Callable:
    reduce = _metric_reduce(names, weights)

    def fn(plant, gains, scenario, keys, env, ctrl):
        return reduce(rollout_metrics(plant, gains, scenario, keys, env, ctrl, metrics=names))

    return fn


def _trajectory_objective(f: Callable) -> Callable:
    from fsmc.rollout.simulation import run_trajectory

    def one(plant, gains, scenario, key, env, ctrl):
        traj = run_trajectory(plant, gains, scenario, key, env, ctrl)
        return jnp.where(traj.diverged, jnp.inf, f(traj))

    def fn(plant, gains, scenario, keys, env, ctrl):
        # full trajectories are not leg-first: flatten the batch and vmap single runs
        shape = tuple(np.broadcast_shapes(keys.shape, batch_shape(plant), batch_shape(gains)))
        out = jax.vmap(lambda p, g, k: one(p, g, scenario, k, env, ctrl))(
            flatten_batch(plant, shape), flatten_batch(gains, shape),
            jnp.broadcast_to(keys, shape).reshape(-1))
        return out.reshape(shape)

    return fn


def batch_shape(rec) -> tuple:
    """The leading batch shape of a record (its fields' shapes before their per-sample shape)."""
    shapes = []
    for n, sp in type(rec).specs().items():
        if getattr(rec, n) is None:  # an absent optional term
            continue
        a = jnp.shape(getattr(rec, n))
        shapes.append(a[: len(a) - len(sp.shape)])
    if getattr(rec, "dynamics", None) is not None:  # a plant's real-axis terms
        shapes.append(batch_shape(rec.dynamics))
    return tuple(np.broadcast_shapes(*shapes))


def flatten_batch(rec, shape: tuple):
    """``rec`` with every field broadcast to ``shape`` + its per-sample shape and the batch
    flattened to one leading axis."""
    fields = {}
    for n, sp in type(rec).specs().items():
        if getattr(rec, n) is None:  # an absent optional term
            continue
        size = rec.n if sp.per_axis else None
        want = tuple(size if d == "n" else d for d in sp.shape) if size else sp.shape
        a = jnp.broadcast_to(jnp.asarray(getattr(rec, n)), shape + want)
        fields[n] = a.reshape((-1,) + want)
    if getattr(rec, "dynamics", None) is not None:  # a plant's real-axis terms
        fields["dynamics"] = flatten_batch(rec.dynamics, shape)
    return dataclasses.replace(rec, **fields)


def make_objective(objective, weights=None) -> Objective:
    """A metric name, several names with ``weights`` (sequence or dict), or a callable
    ``Trajectory -> scalar`` (which rolls out the full trajectory). Among several names,
    criteria of `CRITERIA` (``"hybrid_deviation"``: a bilateral pair's distance from
    transparency) weight a property of the gain set's linearised loop, added to every
    member's value: ``objective=("force_error", "hybrid_deviation"), weights=(1.0, 0.1)``
    scores each member ``force_error + 0.1 * hybrid_deviation``."""
    if callable(objective) and not isinstance(objective, str):
        if weights is not None:
            raise ValueError("weights apply to metric names, not to a callable objective")
        return Objective(getattr(objective, "__name__", "callable"), _trajectory_objective(objective),
                         trajectory_fn=objective)
    def as_weights(values):
        try:
            if isinstance(values, (str, bytes)):
                raise TypeError
            out = tuple(float(w) for w in values)
        except (TypeError, ValueError):
            raise ValueError(f"weights must be numbers, one per objective (a sequence or a dict "
                             f"name -> weight), got {weights!r}") from None
        if any(isinstance(w, bool) for w in values):
            raise ValueError(f"weights must be numbers, got {weights!r}")
        return out

    if isinstance(weights, dict):
        names, ws = tuple(weights), as_weights(list(weights.values()))
    else:
        if not isinstance(objective, str) and not (
                isinstance(objective, (list, tuple)) and all(isinstance(n, str) for n in objective)):
            raise ValueError(f"objective must be a metric name, a sequence of names or a callable "
                             f"Trajectory -> scalar, got {objective!r}")
        names = (objective,) if isinstance(objective, str) else tuple(objective)
        ws = (1.0,) * len(names) if weights is None else as_weights(weights)
    if not names:
        raise ValueError("objective must name at least one metric")
    if len(ws) != len(names):
        raise ValueError(f"weights has {len(ws)} entries for {len(names)} objectives {names}")
    names = tuple(ALIASES.get(n, n) for n in names)
    for n in names:
        if n not in METRICS and n not in CRITERIA:
            raise ValueError(f"unknown objective {n!r}; choose from {METRICS + tuple(ALIASES)}, "
                             f"the criteria {CRITERIA} beside a metric, or a callable")
    for w in ws:
        if not (math.isfinite(w) and w >= 0):
            raise ValueError(f"objective weights must be finite and >= 0, got {w!r}")
    if not any(w > 0 for w in ws):
        raise ValueError(f"at least one objective weight must be positive, got {ws}")
    metric = tuple((n, w) for n, w in zip(names, ws) if n in METRICS)
    crit = tuple((n, w) for n, w in zip(names, ws) if n in CRITERIA)
    if not any(w > 0 for _, w in metric):
        raise ValueError(f"objective {names} needs a metric of {METRICS} with a positive weight: "
                         f"the criteria {tuple(n for n, _ in crit)} score the gain set, not a "
                         "rollout")
    return _metric(tuple(n for n, _ in metric), tuple(w for _, w in metric), crit)


@functools.lru_cache(maxsize=256)
def _metric(names: tuple, ws: tuple, criteria: tuple = ()) -> Objective:
    """One `Objective` per (names, weights, criteria), so that compiled rollouts are shared."""
    both = tuple(zip(names, ws)) + criteria
    label = (names[0] if len(both) == 1 and ws == (1.0,) else
             "+".join(f"{w:g}*{n}" for n, w in both))
    return Objective(label, _metric_objective(names, ws), _metric_reduce(names, ws), criteria)


def parse_risk(risk: str) -> tuple[str, float]:
    """``"mean"``, ``"max"`` or ``"cvar:ALPHA"`` (0 < ALPHA < 1) -> (kind, alpha)."""
    if risk in ("mean", "max"):
        return (risk, 0.0)
    if isinstance(risk, str) and risk.startswith("cvar:"):
        try:
            alpha = float(risk[5:])
        except ValueError:
            alpha = float("nan")
        if 0.0 < alpha < 1.0:
            return ("cvar", alpha)
    raise ValueError(f"risk must be 'mean', 'max' or 'cvar:ALPHA' with 0 < ALPHA < 1, got {risk!r}")


def cvar(losses: jax.Array, alpha: float) -> jax.Array:
    """Mean of the worst ``ceil((1 - alpha) n)`` members (at least one) of ``losses`` (..., n)."""
    n = losses.shape[-1]
    k = max(1, math.ceil((1.0 - alpha) * n - 1e-9))
    return jnp.mean(jnp.sort(losses, axis=-1)[..., n - k:], axis=-1)


def risk_reduce(losses: jax.Array, risk: tuple[str, float]) -> jax.Array:
    """The risk measure of ``losses`` over their last axis (the ensemble members)."""
    kind, alpha = risk
    if kind == "mean":
        return jnp.mean(losses, axis=-1)
    if kind == "max":
        return jnp.max(losses, axis=-1)
    return cvar(losses, alpha)
