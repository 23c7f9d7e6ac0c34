"""Gradients of run metrics with respect to gains, by whichever mode is cheaper.

Reverse mode (`jax.grad` through the checkpointed scan) costs a fixed multiple of the forward
pass whatever the number of parameters, but its backward sweep has several times the forward
pass's operations. Forward mode carries one tangent per parameter entry through the same
fused loop: when the batch is small (one run, or a tuner's few candidates), the loop's cost is
dominated by per-operation overhead rather than arithmetic, so a dozen tangents cost little
more than the primal. `row_gradient` picks forward mode when ``tangents * batch`` is at most
`FORWARD_MODE_LIMIT` (measured on a 2-core CPU by ``fsmc bench``; README "Performance"),
reverse mode otherwise.
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.gains import FIELDS, Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.evaluation import METRICS, check_metrics, rollout_metrics
from fsmc.rollout.validate import check_inputs

FORWARD_MODE_LIMIT = 512  # tangents x configurations up to which forward mode is used
MODES = ("auto", "forward", "reverse")


def choose_mode(mode: str, tangents: int, configurations: int) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode != "auto":
        return mode
    return "forward" if tangents * configurations <= FORWARD_MODE_LIMIT else "reverse"


def row_gradient(f: Callable, x: jax.Array, mode: str = "auto", configurations: int | None = None):
    """Values and gradients of ``f: (R, ...) -> (R,)`` whose row r depends only on ``x[r]``.

    Returns ``(f(x), grad)`` with ``grad[r] = d f(x)[r] / d x[r]``. Forward mode pushes one
    one-hot tangent per entry of a row, applied to every row at once; reverse mode takes the
    gradient of the sum. ``configurations`` (default: the number of rows) sizes the batch
    for ``mode="auto"``.
    """
    per_row = math.prod(x.shape[1:])
    mode = choose_mode(mode, per_row, configurations or x.shape[0])
    if mode == "reverse":
        def total(z):
            v = f(z)
            return jnp.sum(v), v

        grad, value = jax.grad(total, has_aux=True)(x)
        return value, grad
    eye = jnp.eye(per_row, dtype=x.dtype).reshape((per_row, 1) + x.shape[1:])
    tangents = jnp.broadcast_to(eye, (per_row,) + x.shape)
    values, cols = jax.vmap(lambda t: jax.jvp(f, (x,), (t,)))(tangents)  # (T, R) each
    return values[0], jnp.moveaxis(cols, 0, -1).reshape(x.shape)


@functools.partial(jax.jit, static_argnames=("controller", "metric", "wrt", "mode"))
def _value_and_grad(plant, gains, scenario, key, environment, controller, metric, wrt, mode):
    x = jnp.stack([getattr(gains, f) for f in wrt])  # (P, n)

    def f(xs):  # (1, P, n) -> (1,)
        g = gains.replace(**{n: xs[0, i] for i, n in enumerate(wrt)})
        return rollout_metrics(plant, g, scenario, key, environment, controller,
                               metrics=(metric,))[metric][None]

    value, grad = row_gradient(f, x[None], mode)
    return value[0], {n: grad[0, i] for i, n in enumerate(wrt)}


def value_and_grad(plant: Plant, gains: Gains, scenario: Scenario, *, metric: str = "rms_error",
                   wrt: Sequence[str] = ("C", "D", "g", "g_v"),
                   controller: Controller = Controller(), key: jax.Array | None = None,
                   environment: Environment | None = None, mode: str = "auto"):
    """A metric of one run and its gradient with respect to the gain fields ``wrt``.

    Returns ``(value, {field: d value / d field})`` (each gradient (n,), per coordinate).
    The same numbers as `jax.grad` of `fsmc.evaluate` (to rounding); ``mode`` ``"auto"``
    takes forward mode for one run (cheaper: module docstring), or force ``"forward"`` /
    ``"reverse"``.

    Example:
        >>> v, g = fsmc.value_and_grad(plant, fsmc.paper_gains(), scenario, key=jax.random.key(0))
        >>> g["C"]     # d rms_error / d C, per coordinate [m per (1/s)]
    """
    (metric,) = check_metrics((metric,))
    wrt = tuple(wrt)
    if not wrt or any(n not in FIELDS for n in wrt) or len(set(wrt)) != len(wrt):
        raise ValueError(f"wrt must name distinct gain fields from {FIELDS}, got {wrt!r}")
    check_inputs(plant, gains, scenario, controller, environment, key)
    choose_mode(mode, 1, 1)
    if key is None:
        key = jax.random.key(0)
    return _value_and_grad(plant, gains, scenario, key, environment, controller, metric, wrt, mode)


__all__ = ["value_and_grad", "row_gradient", "choose_mode", "METRICS"]
