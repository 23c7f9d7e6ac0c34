"""Immutable parameter records that are JAX pytrees.

Each record is a frozen dataclass registered with `jax.tree_util.register_dataclass`; array
fields are pytree leaves, fields named in ``_static`` are hashable metadata. The constructor
stores what it is given unchanged (JAX rebuilds records with tracers or sentinel leaves while
transforming), so conversion to arrays happens in `replace` and in the factories, and value
checks happen in `fsmc.validate` at the public entry points.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp


def _coerce(value: Any, shape: tuple[int, ...] | None) -> Any:
    """Float array of the default dtype; a scalar is broadcast to a per-leg ``shape``."""
    if isinstance(value, jax.core.Tracer):
        arr = value
    else:
        arr = jnp.asarray(value, dtype=float)
    if shape and arr.ndim == 0:
        arr = jnp.broadcast_to(arr, shape)
    return arr


class Record:
    """Base for the immutable records: `replace`, a readable `repr`, no array equality."""

    _static: ClassVar[tuple[str, ...]] = ()
    # per-sample shape of each array field; None where it depends on the data (e.g. (N, 3))
    _shapes: ClassVar[dict[str, tuple[int, ...] | None]] = {}

    def replace(self, **fields: Any):
        """A copy with ``fields`` changed; scalars broadcast to per-leg (3,) arrays."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ValueError(
                f"{type(self).__name__} has no field {unknown[0]!r}; fields are {sorted(names)}"
            )
        new = {
            k: (v if k in self._static else _coerce(v, self._shapes.get(k)))
            for k, v in fields.items()
        }
        return dataclasses.replace(self, **new)

    def __repr__(self) -> str:
        parts = []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if hasattr(v, "shape") and getattr(v, "size", 0) > 3:
                parts.append(f"{f.name}=<{v.dtype}{list(v.shape)}>")
            else:
                parts.append(f"{f.name}={v!r}")
        return f"{type(self).__name__}({', '.join(parts)})"


def record(cls):
    """Class decorator: frozen dataclass + pytree registration (``_static`` fields are meta)."""
    cls = dataclasses.dataclass(frozen=True, eq=False, repr=False)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    meta = [n for n in names if n in cls._static]
    data = [n for n in names if n not in cls._static]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    return cls
