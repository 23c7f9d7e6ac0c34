"""Axis reference signals with their exact derivatives, for `Scenario.from_reference`.

Each helper returns a `Reference` ``(q, qd, qdd)`` of (N, n) arrays [m, m/s, m/s^2], one
column per axis; an amplitude-like argument is a scalar (every axis) or n values (per axis).
n is the keyword ``n``, else the length of any per-axis argument, else 3 (the paper's legs).
Times are ``k * dt`` for ``k = 0 .. N-1`` with ``N = horizon / dt`` (a whole number).

Example:
    >>> ref = fsmc.references.min_jerk(0.5, 1e-4, start=0.0, end=[2e-6, 1e-6, 0.0], duration=0.2)
    >>> sc = fsmc.Scenario.from_reference(ref, 1e-4)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fsmc.model.scenario import positive_number, whole_samples


class Reference(NamedTuple):
    """Axis positions, velocities and accelerations, each (N, n)."""

    q: np.ndarray  # m
    qd: np.ndarray  # m/s
    qdd: np.ndarray  # m/s^2


def times(horizon: float, dt: float) -> np.ndarray:
    """The sample times (N,) [s] of a horizon."""
    dt = positive_number("dt", dt)
    n = whole_samples("horizon", positive_number("horizon", horizon), dt)
    return np.arange(n) * dt


PAPER_AXES = 3  # n when neither ``n`` nor a per-axis argument says otherwise


def _width(n, *values) -> int:
    """The number of axes: ``n``, else the length of the first 1-D value, else `PAPER_AXES`."""
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be an int >= 1 (the number of axes), got {n!r}")
        return int(n)
    for v in values:
        shape = np.shape(v)
        if len(shape) == 1:
            return shape[0]
    return PAPER_AXES


def _legs(name: str, value, n: int, *, allow_negative: bool = True) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape not in ((), (n,)) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite number or {n} of them (one per axis), got {value!r}")
    if not allow_negative and np.any(v < 0):
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return np.broadcast_to(v, (n,)).astype(float)


def sine(horizon: float, dt: float, amplitude=2e-6, frequency=1.0, phase=0.0, *,
         n: int | None = None) -> Reference:
    """``amplitude * sin(frequency * t + phase)``: amplitude [m], frequency [rad/s], phase [rad]
    (the paper's reference is ``sine(h, dt, 2e-6, 1.0)``)."""
    t = times(horizon, dt)[:, None]
    n = _width(n, amplitude, frequency, phase)
    a, w, p = (_legs("amplitude", amplitude, n),
               _legs("frequency", frequency, n, allow_negative=False), _legs("phase", phase, n))
    s, c = np.sin(w * t + p), np.cos(w * t + p)
    return Reference(a * s, a * w * c, -a * w * w * s)


def step(horizon: float, dt: float, amplitude, time: float = 0.0, start=0.0, *,
         n: int | None = None) -> Reference:
    """A step from ``start`` to ``start + amplitude`` [m] at ``time`` [s] (velocity and
    acceleration references zero: the step's derivative is not a signal)."""
    t = times(horizon, dt)[:, None]
    n = _width(n, amplitude, start)
    a, s0 = _legs("amplitude", amplitude, n), _legs("start", start, n)
    q = s0 + a * (t >= positive_number("time", time, allow_zero=True))
    return Reference(q, np.zeros_like(q), np.zeros_like(q))


def ramp(horizon: float, dt: float, speed, start: float = 0.0, stop: float | None = None,
         offset=0.0, *, n: int | None = None) -> Reference:
    """Constant ``speed`` [m/s] from ``start`` to ``stop`` [s] (default: the end), holding
    before and after, from ``offset`` [m]."""
    t = times(horizon, dt)[:, None]
    n = _width(n, speed, offset)
    v, q0 = _legs("speed", speed, n), _legs("offset", offset, n)
    t0 = positive_number("start", start, allow_zero=True)
    t1 = float(t[-1, 0]) + dt if stop is None else positive_number("stop", stop)
    if t1 < t0:
        raise ValueError(f"ramp stop={stop!r} is before start={start!r}")
    tau = np.clip(t, t0, t1) - t0
    moving = (t >= t0) & (t < t1)
    return Reference(q0 + v * tau, v * moving, np.zeros_like(tau * v))


def multisine(horizon: float, dt: float, amplitudes, frequencies, phases=None, *,
              n: int | None = None) -> Reference:
    """A sum of sines: ``sum_i a_i sin(2 pi f_i t + p_i)`` with ``frequencies`` in Hz; each
    ``a_i`` a scalar or per leg. Phases default to Schroeder's (low crest factor)."""
    f = np.asarray(frequencies, dtype=float).reshape(-1)
    if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f < 0):
        raise ValueError(f"multisine frequencies must be finite numbers >= 0 [Hz], got {frequencies!r}")
    amps = np.asarray(amplitudes, dtype=float)
    if n is None:
        n = amps.shape[1] if amps.ndim == 2 else PAPER_AXES
    n = _width(n)
    if amps.ndim == 1 and amps.shape[0] == f.size:
        amps = amps[:, None]
    if amps.ndim > 2 or not np.all(np.isfinite(amps)):
        amps = None
    try:
        amps = np.broadcast_to(amps, (f.size, n))
    except ValueError:
        amps = None
    if amps is None:
        raise ValueError(f"multisine amplitudes must be a number, one per frequency, or (F, {n}) per "
                         f"frequency and axis, got {amplitudes!r}")
    k = np.arange(f.size)
    p = -math.pi * k * (k + 1) / f.size if phases is None else np.asarray(phases, dtype=float).reshape(-1)
    if p.shape != f.shape:
        raise ValueError(f"multisine needs one phase per frequency, got {phases!r}")
    t = times(horizon, dt)[:, None, None]  # (N, 1, 1) against (F, n)
    w = 2.0 * math.pi * f[:, None]
    arg = w * t + p[:, None]
    q = np.sum(amps * np.sin(arg), axis=1)
    qd = np.sum(amps * w * np.cos(arg), axis=1)
    qdd = np.sum(-amps * w * w * np.sin(arg), axis=1)
    return Reference(q, qd, qdd)


def min_jerk(horizon: float, dt: float, start, end, duration: float, t0: float = 0.0, *,
             n: int | None = None) -> Reference:
    """A minimum-jerk point-to-point move from ``start`` to ``end`` [m] over ``duration`` [s]
    beginning at ``t0``: ``start + (end - start)(10 u^3 - 15 u^4 + 6 u^5)``, ``u`` in [0, 1]."""
    t = times(horizon, dt)[:, None]
    n = _width(n, start, end)
    a, b = _legs("start", start, n), _legs("end", end, n)
    T = positive_number("duration", duration)
    u = np.clip((t - positive_number("t0", t0, allow_zero=True)) / T, 0.0, 1.0)
    inside = (u > 0.0) & (u < 1.0)
    s = 10 * u**3 - 15 * u**4 + 6 * u**5
    sd = (30 * u**2 - 60 * u**3 + 30 * u**4) / T * inside
    sdd = (60 * u - 180 * u**2 + 120 * u**3) / T**2 * inside
    return Reference(a + (b - a) * s, (b - a) * sd, (b - a) * sdd)
