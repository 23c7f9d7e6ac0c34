"""Frequency-domain constraints on the tuned gains, enforced by a penalty on the training loss.

``constraints={"peak_sensitivity": 2.0, "phase_margin": 45.0}`` bounds criteria of
`fsmc.analysis.criteria`, computed on the linearised loop of the nominal plant with the
run's controller (its sensor model included: with the quantised sensor, the velocity filter
``g_v`` is part of the loop) and the scenario's sample time (and, for a bilateral pair, the
operator's hand on its master: `loop_environment`):

    peak_sensitivity <= limit     gain_margin >= limit [dB]     phase_margin >= limit [deg]
    bandwidth >= limit [Hz]       max_pole_real <= limit [1/s] (negative: a decay rate)
    disk_margin >= limit (multiloop, at the plant input)   loop_disk_margin >= limit
    delay_margin_samples >= limit [samples]                delay_margin >= limit [s]
    hybrid_deviation <= limit (a bilateral pair's hybrid matrix from ideal over 0.1-10 Hz)

Each name with the suffix ``_worst`` (``disk_margin_worst``) bounds the worst case over the
ensemble the run tunes over (`worst_plants`): the nominal plant, the two corners of its plant
spread (every perturbed field at 1 - s, and at 1 + s) and `ENSEMBLE_DRAWS` draws of the
ensemble's own distribution (`fsmc.tuning.problem.perturb_plant`, each field of each axis
uniform in 1 +- s, from a fixed key: the same set at every evaluation, so the bound is
deterministic and differentiable).

A violation adds ``PENALTY * relative violation`` to the training loss ``log(risk)`` of the
gain set (the relative violation of Ms = 2.2 against 2.0 is 0.1; for ``max_pole_real`` the
violation is relative to ``|limit|``), so that a point just outside is worse than any point
inside whose error is within a factor exp(PENALTY * 0.1) = 2.7. The penalty is
differentiable, and its gradient joins every gradient estimate. It costs no simulation (it is
an analysis, not a rollout). The result reports each criterion of the tuned gains.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

PENALTY = 10.0
BASE_KINDS = {"peak_sensitivity": "max", "gain_margin": "min", "phase_margin": "min",
              "bandwidth": "min", "max_pole_real": "max",
              # robustness of the multivariable loop at the plant input
              "disk_margin": "min", "loop_disk_margin": "min", "delay_margin_samples": "min",
              "delay_margin": "min",
              # transparency of a bilateral pair (its hybrid matrix over 0.1-10 Hz)
              "hybrid_deviation": "max"}
WORST = "_worst"  # suffix: the worst case over the ensemble's plants (`worst_plants`)
ENSEMBLE_DRAWS = 8  # draws of the ensemble's distribution in the worst case
WORST_SEED = 20260  # the fixed key of those draws (the same set in every run)
KINDS = {**BASE_KINDS, **{k + WORST: v for k, v in BASE_KINDS.items()}}
POSITIVE = ("bandwidth", "phase_margin", "disk_margin", "loop_disk_margin",
            "delay_margin_samples", "delay_margin", "hybrid_deviation")


def parse(constraints) -> tuple[tuple[str, float], ...]:
    """``{criterion: limit}`` checked, as a sorted tuple of pairs (hashable)."""
    if constraints is None:
        return ()
    if not isinstance(constraints, dict):
        raise ValueError(f"constraints must be a mapping criterion -> limit, got {constraints!r}")
    out = []
    for name, limit in constraints.items():
        if name not in KINDS:
            raise ValueError(f"constraints: unknown criterion {name!r}; choose from {tuple(KINDS)}")
        if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit):
            raise ValueError(f"constraints.{name} must be a finite number, got {limit!r}")
        if name.startswith("peak_sensitivity") and limit <= 1.0:
            raise ValueError(f"constraints.peak_sensitivity = {limit!r} must exceed 1 (Ms >= 1 always)")
        base = name[:-len(WORST)] if name.endswith(WORST) else name
        if base in POSITIVE and limit <= 0:
            raise ValueError(f"constraints.{name} = {limit!r} must be positive")
        if base in ("disk_margin", "loop_disk_margin") and limit >= 2.0:
            raise ValueError(f"constraints.{name} = {limit!r} must be below 2 (a disk margin of "
                             "2 is an infinite gain margin)")
        if base == "max_pole_real" and limit >= 0:
            raise ValueError(f"constraints.max_pole_real = {limit!r} must be negative (a stable loop)")
        out.append((name, float(limit)))
    return tuple(sorted(out))


def corner_plants(plant, spread: float) -> list:
    """The nominal plant and the two corners of the ensemble's spread: every field the
    ensemble perturbs (`fsmc.tuning.problem.spread_fields`) scaled by 1 - spread and by
    1 + spread."""
    from fsmc.tuning.problem import spread_fields

    if spread == 0.0:
        return [plant]
    fields = spread_fields(plant)
    return [plant] + [plant.replace(**{f: getattr(plant, f) * c for f in fields})
                      for c in (1.0 - spread, 1.0 + spread)]


def worst_plants(plant, spread: float):
    """The plants a ``_worst`` criterion is the worst over, as one batch (leading axis):
    `corner_plants` and `ENSEMBLE_DRAWS` draws of the ensemble's distribution
    (`fsmc.tuning.problem.perturb_plant` with fixed keys); the nominal plant alone (no batch
    axis) without a spread."""
    from fsmc.tuning.problem import perturb_plant

    if spread == 0.0:
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], plant)
    keys = jax.random.split(jax.random.key(WORST_SEED), ENSEMBLE_DRAWS)
    draws = jax.vmap(lambda k: perturb_plant(plant, k, spread))(keys)
    corners = corner_plants(plant, spread)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.broadcast_to(x, jnp.shape(a[0]))
                                                           for x in a]), *corners)
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), stacked, draws)


def loop_environment(environment):
    """The environment the constraints' loop is linearised with: the operator's hand alone
    (free of any surface) when the run has one, so that a bilateral pair's common mode is held
    as in use; else none (the free loop)."""
    if environment is None or getattr(environment, "operator", None) is None:
        return None
    from fsmc.model.environment import Environment

    n = int(jnp.shape(environment.stiffness)[-1]) if jnp.ndim(environment.stiffness) else None
    if n is None:
        raise ValueError("constraints with an operator need an environment of (n,) arrays")
    return Environment.free(n).with_operator(environment.operator)


def values(plant, gains, controller, scenario, constraints, spread: float = 0.0,
           environment=None) -> dict:
    """Each constrained criterion of ``gains`` (jit/vmap-able); a ``_worst`` criterion is the
    worst over `corner_plants`. ``environment``: the run's (`loop_environment` picks what the
    loop is linearised with)."""
    env = loop_environment(environment)
    from fsmc.analysis import criteria

    out = {}
    for name, _ in constraints:
        if name.endswith(WORST):
            base = name[:-len(WORST)]
            crit = getattr(criteria, base)
            each = jax.vmap(lambda p: crit(p, gains, controller, scenario, environment=env))(
                worst_plants(plant, spread))
            out[name] = jnp.max(each) if KINDS[name] == "max" else jnp.min(each)
        else:
            out[name] = getattr(criteria, name)(plant, gains, controller, scenario,
                                                environment=env)
    return out


def penalty(plant, gains, controller, scenario, constraints, spread: float = 0.0,
            environment=None):
    """The penalty (module docstring) of ``gains``: 0 inside every bound."""
    total = 0.0
    for name, limit in constraints:
        v = values(plant, gains, controller, scenario, ((name, limit),), spread,
                   environment)[name]
        if KINDS[name] == "max":
            excess = (v - limit) / abs(limit)
        else:
            excess = (limit - v) / abs(limit)
        excess = jnp.where(jnp.isnan(v), jnp.inf, excess)
        total = total + PENALTY * jax.nn.relu(excess)
    return total
