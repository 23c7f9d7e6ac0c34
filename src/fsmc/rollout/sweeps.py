"""Batch sweeps: many gain sets x many disturbance draws, chunked and sharded over devices.

Each chunk of the gains axis runs as one leg-first rollout (`rollout_metrics` with gains of
shape (B, 1, n) against keys of shape (1, K): every loop quantity is a (B, K) array per axis).
With several devices the chunk is split over them with `jax.shard_map`, so each device scans
its own share and nothing passes between devices during the scan. Results come back as
NumPy arrays.
"""

from __future__ import annotations

import functools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.gains import DEFAULTS, FIELDS, Gains, paper_gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.evaluation import check_metrics, rollout_metrics
from fsmc.rollout.sharding import batch_mesh, fetch, padded_rows, put_rows, rows_over_devices
from fsmc.rollout.validate import check_inputs, check_keys


def _has_bool(v) -> bool:
    """Whether ``v`` (an array or nested lists) holds a bool, which is not a gain."""
    if isinstance(v, (bool, np.bool_)):
        return True
    if isinstance(v, (list, tuple)):
        return any(_has_bool(x) for x in v)
    return getattr(v, "dtype", None) == np.bool_


def batch_gains(base: Gains | None = None, **axes) -> Gains:
    """A gains batch from ``base`` (default the paper gains) with the named fields varied
    together.

    Each keyword is a 1-D array of length B (same value in all n coordinates) or a (B, n)
    array; the other fields keep their ``base`` values (n is ``base``'s number of coordinates).

    Example:
        >>> C, D = np.meshgrid(np.geomspace(3, 300, 8), np.geomspace(5, 500, 8))
        >>> gb = fsmc.batch_gains(C=C.ravel(), D=D.ravel())     # 64 gain sets
    """
    base = paper_gains() if base is None else base
    if not axes:
        raise ValueError(f"batch_gains needs at least one field to vary; fields: {sorted(DEFAULTS)}")
    unknown = sorted(set(axes) - set(FIELDS))
    if unknown:
        raise ValueError(f"batch_gains: Gains has no field {unknown[0]!r}; fields: {sorted(FIELDS)}")
    n = base.n
    for k, v in axes.items():
        if _has_bool(v):
            raise ValueError(f"batch_gains: {k} must be numbers, got bools {v!r}")
        shape = np.shape(v)
        if len(shape) not in (1, 2) or shape[0] < 1 or (len(shape) == 2 and shape[1] != n):
            raise ValueError(f"batch_gains: {k} must be a (B,) or (B, {n}) array with B >= 1 "
                             f"(base has n = {n} coordinates), got shape {shape}")
    sizes = {k: np.shape(v)[0] for k, v in axes.items()}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch_gains axes must have equal lengths, got {sizes}")
    b = next(iter(sizes.values()))
    fields = {}
    for name in FIELDS:
        if name in axes:
            v = jnp.asarray(axes[name], dtype=float)
            fields[name] = jnp.broadcast_to(v[:, None], (b, n)) if v.ndim == 1 else v
        else:
            fields[name] = jnp.broadcast_to(jnp.asarray(getattr(base, name))[None, :], (b, n))
    return Gains(**fields)


@functools.partial(jax.jit, static_argnames=("controller", "metrics", "mesh"))
def sweep_chunk(gains, plant, scenario, keys, environment, controller, metrics, mesh=None):
    """Metrics (B, K) of a chunk of B gain sets (leading axis) under K keys. With a ``mesh``
    of several devices the gain sets (a multiple of the mesh size) are split over it."""

    def run(g, p, s, k):
        g = jax.tree_util.tree_map(lambda a: a[:, None, :], g)  # (B, 1, n) against keys (1, K)
        out = rollout_metrics(p, g, s, k[None, :], environment, controller,
                              segment=s.n_steps, metrics=metrics)
        return {m: out[m] for m in metrics}

    return rows_over_devices(run, mesh, batched=1)(gains, plant, scenario, keys)


def sweep(plant: Plant, gains_batch: Gains, scenario: Scenario, *,
          controller: Controller = Controller(), keys: jax.Array,
          metrics: Sequence[str] = ("rms_error",), environment: Environment | None = None,
          chunk_size: int | None = None, progress: bool = True) -> dict[str, np.ndarray]:
    """Metrics of every gain set in ``gains_batch`` (leading axis B) under every key (K,).

    Returns a dict metric name -> array (B, K); ``"rms_error"`` is always included,
    ``"diverged"`` flags runs that left the finite region and ``"invalid"`` runs whose values
    broke their rules (both score ``inf``). The batch is processed in chunks of
    ``chunk_size`` gain sets (default: about 4096 rollouts per chunk), each one leg-first
    rollout sharded over all devices.

    Example:
        >>> out = fsmc.sweep(plant, fsmc.batch_gains(C=[10., 30., 90.]), scenario,
        ...                  keys=jax.random.split(jax.random.key(0), 4))
        >>> out["rms_error"].shape
        (3, 4)
    """
    metrics = tuple(dict.fromkeys(("rms_error",) + check_metrics(metrics) + ("diverged", "invalid")))
    check_inputs(plant, gains_batch, scenario, controller, environment, gains_batch_ndim=1)
    n_keys = check_keys(keys)
    b = gains_batch.C.shape[0]
    if chunk_size is None:
        chunk_size = max(1, 4096 // n_keys)
    if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    chunk_size = min(chunk_size, b)
    mesh = batch_mesh()
    chunk_size = padded_rows(chunk_size, mesh)  # a multiple of the device count

    from tqdm.auto import tqdm

    results: dict[str, list[np.ndarray]] = {m: [] for m in metrics}
    starts = range(0, b, chunk_size)
    for start in tqdm(starts, desc="sweep", unit="chunk", disable=not progress or len(starts) < 2):
        idx = np.minimum(np.arange(start, start + chunk_size), b - 1)  # pad with the last set
        part = put_rows(jax.tree_util.tree_map(lambda a: jnp.asarray(a)[idx], gains_batch), mesh)
        out = sweep_chunk(part, plant, scenario, keys, environment, controller, metrics, mesh=mesh)
        valid = min(chunk_size, b - start)
        for m in metrics:
            results[m].append(fetch(out[m])[:valid])
    return {m: np.concatenate(v, axis=0) for m, v in results.items()}
