"""The environment the axes can touch (paper eq. 2): a unilateral spring-damper per axis,
and the operator's hand that holds the master of a bilateral pair.

With penetration ``p = q - position``, ``f_env = max(0, stiffness p + damping qd)`` where
``p > 0`` and zero elsewhere (mode "exact"). Mode "smooth" replaces both switches with
softplus/sigmoid of width ``width`` [m] so that gradients see the contact; it tends to "exact"
as the width goes to zero.

The operator (`Operator`) is the master's environment: a two-sided spring-damper pulled along
the hand path ``x_h(t)`` of the scenario (held over the sample), ``f = -(stiffness (x_h - q) +
damping (x_h' - q'))`` on its axis, in the same sign as the contact force (positive opposes
positive q), so the hand's own force on the master is ``F_h = -f``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

import numpy as np

from fsmc._pytree import AXES, Record, coerce, record, spec, static

MODES = ("exact", "smooth")


@record
class Operator(Record):
    """The operator's hand on one axis (the master, axis 0 by default): a spring-damper of
    ``stiffness`` [N/m] and ``damping`` [N s/m] pulled along the scenario's hand path
    (`fsmc.Scenario.from_arrays(..., hand_path=...)`; without one the hand holds still at the
    axis's initial position). ``axis`` is static.

    Example:
        >>> op = fsmc.Operator.create(stiffness=200.0, damping=5.0)
    """

    stiffness: jax.Array = spec((), "nonneg", unit="N/m", doc="the hand's stiffness")
    damping: jax.Array = spec((), "nonneg", unit="N s/m", doc="the hand's damping")
    axis: int = static(0, doc="the axis the hand holds (the master)")

    @classmethod
    def create(cls, stiffness, damping=0.0, *, axis: int = 0) -> "Operator":
        if isinstance(axis, (bool, np.bool_)) or not isinstance(axis, (int, np.integer)) or axis < 0:
            raise ValueError(f"Operator.axis must be an axis index >= 0, got {axis!r}")
        out = {}
        for k, v in (("stiffness", stiffness), ("damping", damping)):
            a = coerce(v, (), f"Operator.{k}")
            if not isinstance(a, jax.core.Tracer):
                x = np.asarray(a)
                if x.ndim or not (np.isfinite(x) and x >= 0):
                    raise ValueError(f"Operator.{k} must be a finite number >= 0, got {v!r}")
            out[k] = a
        return cls(**out, axis=int(axis))

    def force(self, x_h, v_h, q, qd):
        """The hand's force on its axis in the contact force's sign [N]."""
        return hand_force(self.stiffness, self.damping, x_h, v_h, q, qd)


def hand_force(stiffness, damping, x_h, v_h, q, qd):
    """`Operator.force` on lanes (elementwise)."""
    return -(stiffness * (x_h - q) + damping * (v_h - qd))


@record
class Environment(Record):
    """A surface under each axis (arrays (n,); scalars stand for every axis); ``mode`` and
    ``width`` are static.

    Example:
        >>> env = fsmc.Environment.create(position=1e-6, stiffness=1e6, damping=1e3)
    """

    position: jax.Array = spec(AXES, "any", unit="m", doc="axis position where contact begins")
    stiffness: jax.Array = spec(AXES, "nonneg", unit="N/m")
    damping: jax.Array = spec(AXES, "nonneg", unit="N s/m")
    mode: str = static("exact", doc="'exact' or 'smooth' switches")
    width: float = static(1e-9, doc="m, smoothing length of mode 'smooth'")
    operator: "Operator | None" = None  # the hand on the master (None: no operator)

    @classmethod
    def free(cls, n: int) -> "Environment":
        """No surface under any of n axes (zero stiffness and damping): the environment of a
        pair whose only contact is the operator's hand."""
        z = jnp.zeros((int(n),))
        return cls(position=z, stiffness=z, damping=z, mode="exact", width=1e-9)

    def with_operator(self, operator: "Operator | None") -> "Environment":
        """This environment with the operator's hand on its axis (None removes it)."""
        if operator is not None and not isinstance(operator, Operator):
            raise ValueError(f"operator must be a fsmc.Operator or None, got "
                             f"{type(operator).__name__}")
        return dataclasses.replace(self, operator=operator)

    @classmethod
    def create(cls, position, stiffness, damping, *, mode: str = "exact",
               width: float = 1e-9, n: int | None = None) -> "Environment":
        """Checks the mode and width; scalars broadcast to the n axes (n from ``n`` or the
        arrays given; with scalars alone they stay scalars and stand for every axis of the
        plant the environment meets). Arrays of different lengths are refused, naming them."""
        if not isinstance(mode, str) or mode not in MODES:
            raise ValueError(f"Environment.mode must be one of {MODES}, got {mode!r}")
        given = width
        try:  # a number, a NumPy or JAX scalar (the width is static: a concrete value)
            real = (not isinstance(width, (bool, np.bool_, str, bytes)) and np.ndim(width) == 0
                    and np.issubdtype(np.asarray(width).dtype, np.number)
                    and not np.iscomplexobj(width))
            width = float(width) if real else None
        except (TypeError, jax.errors.ConcretizationTypeError):
            width = None
        if width is None or not (math.isfinite(width) and width > 0):
            raise ValueError(f"Environment.width must be a positive number, got {given!r}")
        raw = {k: coerce(v, None, f"Environment.{k}") for k, v in
               (("position", position), ("stiffness", stiffness), ("damping", damping))}
        sizes = {k: v.shape[-1] for k, v in raw.items() if v.ndim}
        if n is None and sizes:
            n = next(iter(sizes.values()))
        for k, v in raw.items():
            if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n):
                raise ValueError(f"Environment.{k} has shape {tuple(v.shape)} but the environment "
                                 f"has n = {n} axes ({', '.join(f'{a}: {b}' for a, b in sizes.items())})")
        return cls(**{k: coerce(v, AXES, f"Environment.{k}", n) for k, v in raw.items()},
                   mode=mode, width=float(width))

    @classmethod
    def combine(cls, environment: "Environment | None", operator: "Operator | None",
                n: int) -> "Environment | None":
        """``environment`` with ``operator``'s hand (a free environment of n axes if there is
        none); ``environment`` itself without an operator."""
        if operator is None:
            return environment
        base = cls.free(n) if environment is None else environment
        return base.with_operator(operator)

    def for_axes(self, n: int) -> "Environment":
        """This environment with scalar fields broadcast to n axes."""
        return self.replace(**{k: jnp.broadcast_to(jnp.asarray(getattr(self, k)), (n,))
                               for k in self.specs() if np.ndim(getattr(self, k)) == 0})


def contact(mode: str, width: float, position, stiffness, damping, q, qd):
    """Contact force [N] on one axis (elementwise), pushing back (positive opposes positive q)."""
    p = q - position
    raw = stiffness * p + damping * qd
    if mode == "exact":
        return jnp.where(p > 0, jnp.maximum(raw, 0.0), 0.0)
    if mode != "smooth":
        raise ValueError(f"Environment.mode must be one of {MODES}, got {mode!r}")
    w = jnp.asarray(width, jnp.result_type(q))
    fw = jnp.maximum(stiffness * w, 1e-12)  # force scale of the smoothing [N]
    gate = jax.nn.sigmoid(p / w)
    return gate * fw * jax.nn.softplus(raw / fw)


def contact_force(env: Environment, q: jax.Array, qd: jax.Array) -> jax.Array:
    """Contact force (n,) [N] of every axis at positions ``q`` and velocities ``qd`` (n,)."""
    return contact(env.mode, env.width, env.position, env.stiffness, env.damping, q, qd)
