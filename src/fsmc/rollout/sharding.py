"""Batches of independent rollouts split over every device, also across `jax.distributed`.

A batch whose leading axis holds independent rows (gain sets, or gain sets paired with
disturbance keys) runs as one program per device: `rows_over_devices` wraps the row function
in `jax.shard_map` over a one-axis mesh of all devices, so each device scans its own share and
nothing passes between devices during the scan. `put_rows` places a host batch on that mesh
(every process passes the same whole batch and keeps its devices' shares); `fetch` brings a
result back whole to every process. With one device all three are the plain calls.
"""

from __future__ import annotations

from typing import Callable

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def batch_mesh() -> Mesh:
    """A one-axis mesh (``"batch"``) of every device of every process."""
    return Mesh(np.asarray(jax.devices()), (AXIS,))


def rows_over_devices(fn: Callable, mesh: Mesh | None, batched: int) -> Callable:
    """``fn`` with its first ``batched`` arguments split along their leading axis over
    ``mesh`` (a multiple of its size) and the others replicated; every output is split along
    its leading axis. ``mesh`` None or of one device: ``fn`` itself."""
    if mesh is None or mesh.size == 1:
        return fn

    def wrapped(*args):
        specs = tuple(PartitionSpec(AXIS) if i < batched else PartitionSpec()
                      for i in range(len(args)))
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(AXIS),
                             check_vma=False)(*args)

    return wrapped


def padded_rows(m: int, mesh: Mesh | None) -> int:
    """The smallest multiple of the mesh size that holds ``m`` rows."""
    size = 1 if mesh is None else mesh.size
    return size * max(1, -(-m // size))


def put_rows(x, mesh: Mesh | None):
    """A host array (or pytree of arrays) with a leading row axis, split over ``mesh``."""
    if mesh is None or mesh.size == 1:
        return x
    sharding = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, sharding), x)


def fetch(x) -> np.ndarray:
    """All of ``x`` as a NumPy array on this host, also when it spans several processes
    (under `jax.distributed` each process holds only its devices' shards)."""
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
