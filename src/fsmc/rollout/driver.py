"""The scan driver around the one step: divergence freeze, per-sample observation, segments.

`rollout` runs `Loop.step` over the scenario's samples with one `lax.scan`. After each step
it checks the new state (non-finite, or a leg beyond `DIVERGENCE_LIMIT`): a configuration
that diverged keeps its last finite state from then on and is flagged, so a diverging run
ends with finite numbers and a flag instead of silent NaN. The freeze is a select per state
array, run (under `lax.cond`) only in samples where some configuration of the batch has
diverged. A configuration whose values break their rules (`Prepared.invalid`, which matters
under tracing, where values cannot be checked before compiling) starts flagged and frozen.

What is kept of each sample is the caller's: ``observe(acc, sample, x) -> (acc, out)`` folds
running sums (`fsmc.rollout.evaluation`) or returns the rows of a trajectory
(`fsmc.rollout.simulation`). With ``segment`` the scan is split into segments of that many
samples whose insides are recomputed in the backward pass (`jax.checkpoint`), so reverse-mode
memory grows like ``N/S + S`` rather than N. The step is compiled once, inside the segment:
where S does not divide N the samples are padded to whole segments and the padded steps are
skipped (a `lax.cond` on a per-sample flag) rather than run by a second scan after the last
whole segment, which would compile the step a second time (about a quarter of the program's
compile time on the paper loop). The default S is a divisor of N near sqrt(N) where one lies
within a factor of 2, so the usual horizons need no padding.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp

from fsmc.rollout.step import Inputs, Loop, Prepared, State


def default_segment(n: int) -> int:
    """Segment length of the checkpointed scan: about sqrt(N), at least 1.

    The divisor of N nearest sqrt(N) where one lies in [sqrt(N)/2, 2 sqrt(N)] (whole segments,
    no padded steps; memory still within 2.5 sqrt(N) samples), else floor(sqrt(N)).
    """
    n = int(n)
    root = math.isqrt(n)
    if root < 1:
        return 1
    near = [d for d in range(max(1, (root + 1) // 2), 2 * root + 1) if n % d == 0]
    return min(near, key=lambda d: (abs(d * d - n), d)) if near else root


def padded_steps(n: int, segment: int) -> int:
    """The samples `rollout` adds to ``n`` to fill whole segments of ``segment`` (skipped)."""
    return -(-int(n) // int(segment)) * int(segment) - int(n)


def _freeze(diverged, old: State, new: State) -> State:
    return jax.tree_util.tree_map(lambda o, n: jnp.where(diverged, o, n), old, new)


def rollout(loop: Loop, p: Prepared, state0: State, xs: Inputs, observe: Callable, acc0: Any,
            *, segment: int | None = None):
    """Scan ``loop.step`` over ``xs``; returns ``(final_state, diverged, acc, outs)``.

    ``observe(acc, sample, x) -> (acc, out)``; ``outs`` stacks the ``out`` of every sample
    (only without ``segment``). ``diverged`` has the batch shape; it includes
    ``p.invalid``.
    """

    def body(carry, x):
        st, div, acc = carry
        new, sample = loop.step(p, st, x)
        div = div | loop.diverging(new)
        new = jax.lax.cond(jnp.any(div), lambda: _freeze(div, st, new), lambda: new)
        acc, out = observe(acc, sample, x)
        return (new, div, acc), out

    carry = (state0, p.invalid, acc0)
    n = int(xs.k.shape[0])
    if segment is None or segment >= n:
        carry, outs = jax.lax.scan(body, carry, xs)
        return (*carry, outs)

    pad = padded_steps(n, segment)
    n_seg = (n + pad) // segment
    if pad:  # padded samples repeat the last one and are skipped
        xs = jax.tree_util.tree_map(
            lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), xs)
        real = jnp.arange(n_seg * segment) < n

        def inner(cc, xx):
            x, keep = xx
            return jax.lax.cond(keep, lambda: body(cc, x)[0], lambda: cc), None

        xs = (xs, real)
    else:
        def inner(cc, xx):
            return body(cc, xx)[0], None

    def run(c, part):
        return jax.lax.scan(inner, c, part)[0]

    parts = jax.tree_util.tree_map(lambda a: a.reshape((n_seg, segment) + a.shape[1:]), xs)
    seg_fn = jax.checkpoint(run, prevent_cse=False)
    carry = jax.lax.scan(lambda c, part: (seg_fn(c, part), None), carry, parts)[0]
    return (*carry, None)
