"""Lanes: the loop's representation of per-axis and per-coordinate quantities.

A lane tuple holds n arrays of one batch shape (scalars for a single run, (B, K) for B gain
sets under K keys, ...), one per axis or function coordinate; n is the machine's number of
axes, read from the length of the tuple. Elementwise kernels are applied to each entry with
`each`; constant maps are sums of entries (`fsmc.model.function_map.matvec_rows`). Keeping
the entries apart, rather than a trailing axis of n, lets XLA fuse each axis's arithmetic into
flat loops over the batch (README "Performance").
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

Lanes = tuple  # (jax.Array, ...) one per axis or coordinate


def each(fn: Callable, *lanes) -> Lanes:
    """``(fn(a0, b0, ...), fn(a1, b1, ...), ...)`` over the entries."""
    return tuple(fn(*args) for args in zip(*lanes))


def split(x) -> Lanes:
    """A (..., n) array as a tuple of n (...) arrays (a tuple is returned unchanged)."""
    if isinstance(x, tuple):
        return x
    return tuple(x[..., i] for i in range(x.shape[-1]))


def join(t: Lanes) -> jax.Array:
    """A lane tuple as one (..., n) array (entries broadcast to a common shape)."""
    return jnp.stack(jnp.broadcast_arrays(*t), axis=-1)


def total(t: Lanes) -> jax.Array:
    """t0 + t1 + ... (left to right)."""
    return functools.reduce(lambda a, b: a + b, t)


def all_of(t: Lanes) -> jax.Array:
    return functools.reduce(jnp.logical_and, t)


def any_of(t: Lanes) -> jax.Array:
    return functools.reduce(jnp.logical_or, t)


def full(t: Lanes, shape: tuple[int, ...]) -> Lanes:
    """Each entry broadcast to ``shape``."""
    return tuple(jnp.broadcast_to(x, shape) for x in t)


def zeros(n: int, shape: tuple[int, ...], dtype) -> Lanes:
    """n zero arrays of ``shape``."""
    return tuple(jnp.zeros(shape, dtype) for _ in range(n))
