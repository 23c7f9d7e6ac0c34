"""The search space of a tuning run: which gains move, shared or per coordinate, in a unit box.

Every tuner in the project (`fsmc.tune`, the random search, the CMA-ES and TPE baselines,
the Pareto front) searches the same box, so their results compare. A point ``u`` lies in
``[0, 1]^d``; ``u = 0.5`` is the start gains, and each coordinate maps log-uniformly to
``0.1x .. 10x`` of its start gain (``alpha``, the power reaching law's exponent in (0, 1),
maps to logit(alpha0) +- 1).

``params`` names the tuned gains. A sequence of names tunes each as one value *shared* by the
three function coordinates (z, theta_x, theta_y); a mapping ``{"C": "shared", "g":
"per_coordinate"}`` chooses per gain (``per_coordinate``: n values, d grows by n).

Example:
    >>> sp = Space.of(fsmc.paper_gains(), {"C": "per_coordinate", "D": "shared"})
    >>> sp.d, sp.labels
    (4, ('C[0]', 'C[1]', 'C[2]', 'D'))
    >>> sp.gains(np.full(sp.d, 0.5)).C     # the start gains
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model.gains import TUNABLE, Gains

MODES = ("shared", "per_coordinate")
DECADE = math.log(10.0)  # half-width of the box in log gain: 0.1x .. 10x
LOGIT_HALF = 1.0  # half-width of the box for alpha, in logit units


def to_unconstrained(name: str, value):
    value = jnp.asarray(value)
    return jnp.log(value) - jnp.log1p(-value) if name == "alpha" else jnp.log(value)


def from_unconstrained(name: str, x):
    return jax.nn.sigmoid(x) if name == "alpha" else jnp.exp(x)


def _np_unconstrained(name: str, value) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    return np.log(v) - np.log1p(-v) if name == "alpha" else np.log(v)


def parse_params(params) -> tuple[tuple[str, str], ...]:
    """``params`` (names, or a mapping name -> mode) as ((name, mode), ...), checked."""
    if isinstance(params, str):
        params = (params,)
    if isinstance(params, Mapping):
        items = tuple(params.items())
    else:
        try:
            items = tuple((p, "shared") for p in params)
        except TypeError:
            raise ValueError(f"params must be gain names or a mapping name -> mode, got {params!r}") from None
    if not items:
        raise ValueError("params must name at least one gain to tune")
    names = [n for n, _ in items]
    for n, mode in items:
        if n not in TUNABLE:
            raise ValueError(f"params: {n!r} is not a tunable gain; choose from {TUNABLE}")
        if mode not in MODES:
            raise ValueError(f"params: {n} = {mode!r}; the mode must be one of {MODES}")
    if len(set(names)) != len(names):
        raise ValueError(f"params has duplicates: {names}")
    return items


@dataclasses.dataclass(frozen=True)
class Space:
    """The tuned gains of ``gains0`` and their unit box (module docstring)."""

    gains0: Gains
    params: tuple[tuple[str, str], ...]

    @classmethod
    def of(cls, gains0: Gains, params) -> "Space":
        items = parse_params(params)
        for p, mode in items:
            v = np.asarray(getattr(gains0, p), dtype=float)
            if p == "alpha" and np.any((v <= 0) | (v >= 1)):
                raise ValueError(f"params: gains0.alpha = {v} must lie in (0, 1) to be tuned")
            if p != "alpha" and mode == "shared" and (np.any(v < 0) or not np.any(v > 0)):
                raise ValueError(f"params: gains0.{p} = {v} must be >= 0 with one value > 0 to "
                                 "be tuned shared (log scale: one factor scales the positive "
                                 "values, zeros stay zero); start from a small positive value")
            if p != "alpha" and mode != "shared" and np.any(v <= 0):
                raise ValueError(f"params: gains0.{p} = {v} must be positive to be tuned (log "
                                 "scale); start from a small positive value")
        return cls(gains0, items)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p for p, _ in self.params)

    @property
    def widths(self) -> tuple[int, ...]:
        n = self.gains0.n
        return tuple(n if m == "per_coordinate" else 1 for _, m in self.params)

    @property
    def d(self) -> int:
        return sum(self.widths)

    @property
    def labels(self) -> tuple[str, ...]:
        out = []
        for (p, _), w in zip(self.params, self.widths):
            out += [p] if w == 1 else [f"{p}[{i}]" for i in range(w)]
        return tuple(out)

    def _start(self, p: str) -> np.ndarray:
        return _np_unconstrained(p, getattr(self.gains0, p))

    @staticmethod
    def _half(p: str) -> float:
        return LOGIT_HALF if p == "alpha" else DECADE

    def gains(self, u, gains0: Gains | None = None) -> Gains:
        """Gains of one point ``u`` (d,), jit/vmap-able (vmap for a batch), around ``gains0``
        (default: the space's; pass it as a traced argument to share one compiled function
        between start gains). A shared gain scales its n start values by one factor
        (their ratios are kept; a zero stays zero: a bilateral pair's force gains, zero on
        its motion coordinate)."""
        g0 = self.gains0 if gains0 is None else gains0
        u = jnp.asarray(u)
        fields, i = {}, 0
        dtype = jnp.asarray(g0.C).dtype
        for (p, _), w in zip(self.params, self.widths):
            v0 = jnp.asarray(getattr(g0, p), dtype)
            if p == "alpha":
                start = to_unconstrained(p, v0)
                x = start + (2.0 * u[i:i + w] - 1.0) * self._half(p)
                fields[p] = from_unconstrained(p, x).astype(dtype)
            else:  # v0 * exp(offset): zeros stay zero, with finite gradients
                fields[p] = (v0 * jnp.exp((2.0 * u[i:i + w] - 1.0) * self._half(p))).astype(dtype)
            i += w
        return g0.replace(**fields)

    def point(self, gains: Gains) -> np.ndarray:
        """The point of ``gains`` (a shared gain: the mean of its coordinates' offsets); may
        lie outside [0, 1] when the gains are outside the box."""
        u = []
        for (p, m), w in zip(self.params, self.widths):
            with np.errstate(divide="ignore", invalid="ignore"):
                off = _np_unconstrained(p, getattr(gains, p)) - self._start(p)
            if m != "per_coordinate":  # the coordinates with a positive start value
                live = np.asarray(getattr(self.gains0, p), dtype=float) > 0
                off = np.array([np.mean(off[live] if p != "alpha" else off)])
            u += list(0.5 + 0.5 * off / self._half(p))
        return np.asarray(u)

    def tie(self, u_shared: np.ndarray) -> np.ndarray:
        """Points of the space where every gain is shared (one value per field, (..., len(params)))
        as points of this space (a per-coordinate gain repeats its shared value)."""
        u_shared = np.asarray(u_shared)
        return np.repeat(u_shared, self.widths, axis=-1)

    def shared(self) -> "Space":
        """The same gains, all shared (the tuner's global stage searches there)."""
        return Space(self.gains0, tuple((p, "shared") for p, _ in self.params))
