"""Figures of an identification: measured against simulated positions, and the residuals.

One row per axis (n rows for a machine of n axes), each labelled with the axis's name (default
``axis 1 .. axis n``; ``names=`` gives your own, e.g. ``("leg 1", "leg 2", "leg 3")``) and the
unit. Every figure function returns a `matplotlib.figure.Figure` (never shown).

Example:
    >>> fig = fsmc.viz.identify_plots.fit(t, q_meas, q_sim, names=("x", "y", "z"))
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure


def axis_names(n: int, names: Sequence[str] | None = None) -> tuple[str, ...]:
    """``names`` checked against the n axes, or ``("axis 1", ..., "axis n")``."""
    if names is None:
        return tuple(f"axis {i + 1}" for i in range(n))
    if isinstance(names, str):
        names = (names,)
    names = tuple(str(x) for x in names)
    if len(names) != n:
        raise ValueError(f"names has {len(names)} entries {names!r}, but the signals have "
                         f"n = {n} axes")
    return names


def _signals(t, *arrays) -> tuple:
    """``t`` (N,) and each array as (N, n) with one n (a 1-D array is one axis)."""
    t = np.asarray(t, float).reshape(-1)
    out = []
    for a in arrays:
        a = np.asarray(a, float)
        a = a[:, None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[0] != t.shape[0]:
            raise ValueError(f"signals must have shape (N, n) with N = {t.shape[0]} samples (the "
                             f"times), got {a.shape}")
        out.append(a)
    widths = {a.shape[1] for a in out}
    if len(widths) > 1:
        raise ValueError(f"the signals have different numbers of axes: {sorted(widths)}")
    return (t, *out)


def _rows(n: int, height_per_row: float, extra: float) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(8.5, max(2.8, extra + height_per_row * n)))
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    return fig, axes


def fit(t, q_meas, q_sim, title: str = "", *, split: float | None = None,
        names: Sequence[str] | None = None) -> Figure:
    """Measured and simulated axis positions [um] against time [s], one row per axis
    (``q_meas``, ``q_sim``: (N, n) [m]); ``split`` [s] marks where the held-out part begins;
    ``names``: the n axis names (default ``axis 1 .. axis n``)."""
    t, q_meas, q_sim = _signals(t, q_meas, q_sim)
    n = q_meas.shape[1]
    labels = axis_names(n, names)
    fig, axes = _rows(n, 1.6, 1.2)
    for i, ax in enumerate(axes):
        ax.plot(t, 1e6 * q_meas[:, i], lw=0.8, label="measured")
        ax.plot(t, 1e6 * q_sim[:, i], lw=0.8, ls="--", label="simulated (fitted plant)")
        if split is not None:
            ax.axvline(split, color="0.4", lw=0.8, ls=":", label="held out from here")
        ax.set_ylabel(f"{labels[i]} [\u00b5m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "Measured and simulated axis positions")
    fig.tight_layout()
    return fig


def residuals(t, res, title: str = "", *, quantum: float | None = None,
              split: float | None = None, names: Sequence[str] | None = None) -> Figure:
    """Residuals (simulated minus measured, (N, n) [m]) in nm per axis against time [s], one
    row per axis, with the sensor quantum's +-q/2 band if given; ``names``: the n axis names
    (default ``axis 1 .. axis n``)."""
    t, res = _signals(t, res)
    n = res.shape[1]
    labels = axis_names(n, names)
    fig, axes = _rows(n, 1.3, 1.1)
    for i, ax in enumerate(axes):
        ax.plot(t, 1e9 * res[:, i], lw=0.5)
        if quantum:
            ax.axhspan(-0.5e9 * quantum, 0.5e9 * quantum, color="0.85", zorder=0,
                       label="\u00b1 half a sensor quantum")
        if split is not None:
            ax.axvline(split, color="0.4", lw=0.8, ls=":", label="held out from here")
        finite = res[:, i][np.isfinite(res[:, i])]
        rms = float(np.sqrt(np.mean(finite ** 2))) if finite.size else float("nan")
        ax.set_ylabel(f"{labels[i]} [nm]")
        ax.set_title(f"RMS {1e9 * rms:.3g} nm", fontsize=8, loc="right")
        ax.grid(True, alpha=0.3)
    if quantum or split is not None:
        axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title or "Residuals, simulated minus measured")
    fig.tight_layout()
    return fig
