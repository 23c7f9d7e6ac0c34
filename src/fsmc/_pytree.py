"""Immutable parameter records that are JAX pytrees, with their field rules declared once.

Each record is a frozen dataclass registered with `jax.tree_util.register_dataclass`. A field
declared with `spec(...)` is an array leaf and carries, in its metadata, everything the rest
of the package needs to know about it: its per-sample shape (`AXES`, i.e. (n,), per axis or
function coordinate, with n the machine's number of axes; () scalar; None when it depends on
the data), the rule its values obey (`RULES`), its unit and
whether the tuner may move it. Fields declared with `static(...)` are hashable metadata.

The constructor stores what it is given unchanged (JAX rebuilds records with tracers or
sentinel leaves while transforming), so conversion happens in `replace` and in the
factories; value checks happen in `fsmc.rollout.validate` at the public entry points.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# rule -> (predicate on a float array, NumPy or JAX, words for an error message); every rule
# also requires finite values
RULES = {
    "pos": (lambda x: x > 0, "positive"),
    "nonneg": (lambda x: x >= 0, ">= 0"),
    "unit": (lambda x: (x >= 0) & (x < 1), "in [0, 1)"),
    "any": (lambda x: x == x, "finite"),
}


N = "n"  # the machine's number of axes in a declared shape
AXES = (N,)  # per axis or per function coordinate


def concrete(shape: tuple, n: int | None) -> tuple:
    """``shape`` with the axis count `N` replaced by ``n``."""
    if N in shape and n is None:
        raise ValueError("the number of axes is not known here")
    return tuple(n if d == N else d for d in shape)


@dataclasses.dataclass(frozen=True)
class Spec:
    """What a record's array field is: per-sample shape, value rule, unit, tunability."""

    shape: tuple[int, ...] | None
    rule: str = "any"
    unit: str = ""
    tunable: bool = False
    doc: str = ""

    @property
    def per_axis(self) -> bool:
        """Whether the field has one entry per axis (its last dimension is n)."""
        return bool(self.shape) and self.shape[-1] == N


def spec(shape, rule: str = "any", *, unit: str = "", tunable: bool = False, doc: str = "",
         default: Any = dataclasses.MISSING):
    """A dataclass field holding an array, with its `Spec` in the metadata."""
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}")
    return dataclasses.field(default=default, metadata={"spec": Spec(shape, rule, unit, tunable, doc)})


def static(default: Any = dataclasses.MISSING, doc: str = ""):
    """A dataclass field that is hashable metadata of the pytree (not a leaf)."""
    return dataclasses.field(default=default, metadata={"static": True, "doc": doc})


def is_number_like(value: Any) -> bool:
    """True for real numbers and real numeric arrays (not bool, str, complex, None, dicts)."""
    if isinstance(value, jax.core.Tracer):
        return jnp.issubdtype(value.dtype, jnp.floating) or jnp.issubdtype(value.dtype, jnp.integer)
    if isinstance(value, (bool, np.bool_)) or value is None or isinstance(value, (str, bytes, dict)):
        return False
    if isinstance(value, numbers.Number):
        return isinstance(value, numbers.Real)
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - anything numpy cannot read is not a number
        return False
    return arr.dtype.kind in "fiu"


_FLOAT32_MAX = float(np.finfo(np.float32).max)


def _check_float32_range(value, where: str) -> None:
    """A finite value past float32's largest (JAX's default precision) would read as inf and
    be refused as that: name the value written instead. (Values below float32's smallest
    round to 0, as a signal's tails should; a field that must be positive refuses the 0.)"""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if not (math.isfinite(value) and abs(value) > _FLOAT32_MAX):
            return
        bad = float(value)
    else:
        wide = np.asarray(value, dtype=np.float64)
        lost = np.isfinite(wide) & (np.abs(wide) > _FLOAT32_MAX)
        if not lost.any():
            return
        bad = float(wide[lost].ravel()[0])
    raise ValueError(f"{where} = {bad!r} is out of float32's range (largest {_FLOAT32_MAX:.2e}); "
                     "rescale it, or run in float64 (JAX_ENABLE_X64=1, or "
                     "jax.config.update('jax_enable_x64', True))")


def coerce(value: Any, shape: tuple | None, where: str = "value", n: int | None = None) -> Any:
    """A float array of the default dtype; a scalar is broadcast to ``shape`` (with the axis
    count ``n`` where the shape says `N`; a scalar stays a scalar while n is unknown).

    Rejects what is not a real number or array of them (bool, str, complex, None, dict),
    naming ``where`` (e.g. ``"Gains.C"``).
    """
    if isinstance(value, jax.core.Tracer):
        arr = value
    else:
        if not is_number_like(value):
            kind = type(value).__name__
            if hasattr(value, "dtype"):
                kind = f"array of dtype {value.dtype}"
            raise ValueError(f"{where} must be a real number or array of real numbers, got {kind}: {value!r}")
        if not jax.config.jax_enable_x64 and not isinstance(value, jax.Array):
            _check_float32_range(value, where)
        arr = jnp.asarray(value, dtype=float)
    if shape and arr.ndim == 0 and (N not in shape or n is not None):
        arr = jnp.broadcast_to(arr, concrete(shape, n))
    return arr


class Record:
    """Base for the immutable records: `replace`, `specs`, a readable `repr`."""

    @classmethod
    def specs(cls) -> dict[str, Spec]:
        """Array field name -> `Spec`, in declaration order."""
        return {f.name: f.metadata["spec"] for f in dataclasses.fields(cls) if "spec" in f.metadata}

    @property
    def n(self) -> int | None:
        """The number of axes: the last size of the first per-axis field (None if none)."""
        for name, sp in self.specs().items():
            if sp.per_axis:
                shape = jnp.shape(getattr(self, name))
                if shape:
                    return int(shape[-1])
        return None

    @classmethod
    def static_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("static"))

    def replace(self, **fields: Any):
        """A copy with ``fields`` changed; scalars broadcast to the record's n axes.

        A value that is not a real number (or array of them) is a `ValueError` naming the field.
        """
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(fields) - names)
        if unknown:
            raise ValueError(
                f"{type(self).__name__} has no field {unknown[0]!r}; fields are {sorted(names)}"
            )
        specs, n = self.specs(), self.n
        new = {
            k: (coerce(v, specs[k].shape, f"{type(self).__name__}.{k}", n) if k in specs else v)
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
    """Class decorator: frozen dataclass + pytree registration (`static` fields are meta)."""
    cls = dataclasses.dataclass(frozen=True, eq=False, repr=False)(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    meta = list(cls.static_names())
    data = [n for n in names if n not in meta]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    return cls
