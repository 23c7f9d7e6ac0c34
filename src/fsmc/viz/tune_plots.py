"""Figures of gain sweeps and tuning runs (matplotlib, object-oriented API; every function
returns a `matplotlib.figure.Figure` and never shows it). The simulator never imports this
module.

- `heatmap`: a metric over a 2-D grid of two gains (e.g. RMS error over C x D from
  `fsmc.sweep`), log colour scale and log gain axes, with the best cell and an optional
  reference point (the paper gains) marked;
- `sweep_curves`: a metric against one swept gain for several settings (mean over the
  disturbance draws, with their min-max band);
- `loss_curve`: a `TuneResult`'s best training loss (log risk) against simulations spent;
- `gains_history`: the incumbent gains over the run, one panel per tuned field;
- `convergence`: several tuners' best training loss against simulations, one line each;
- `pareto`: a Pareto front of held-out error against effort, start gains marked;
- `tracking` / `holdout_trajectories`: function-space tracking error ``phi - phi_ref`` [nm]
  of several runs on shared axes, per coordinate, and their leg forces [N].

Example:
    >>> C, D = np.geomspace(3, 300, 12), np.geomspace(5, 500, 12)
    >>> CC, DD = np.meshgrid(C, D)                           # rows: D, columns: C
    >>> out = fsmc.sweep(plant, fsmc.batch_gains(C=CC.ravel(), D=DD.ravel()), scenario,
    ...                  keys=jax.random.split(jax.random.key(0), 4))
    >>> rms = out["rms_error"].mean(axis=1).reshape(DD.shape)
    >>> fig = fsmc.tune_plots.heatmap(1e9 * rms, C, D, "C [1/s]", "D [1/s]",
    ...                               "RMS error", cbar_label="nm", mark=(30, 50))
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from fsmc.viz.plots import FUNCTIONS, LEGS, NM, stride_for

COORD_STYLES = ("-", "--", ":", "-.")  # function coordinate / axis 1, 2, 3, ... (cycled)


def _style(j: int) -> str:
    return COORD_STYLES[j % len(COORD_STYLES)]


# ---------------------------------------------------------------- sweeps

def _edges(c: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around sorted centres ``c``: geometric (``log``) or arithmetic midpoints."""
    if c.size == 1:
        return c * np.array([0.5, 2.0]) if log else c + np.array([-0.5, 0.5])
    v = np.log(c) if log else c
    mid = 0.5 * (v[1:] + v[:-1])
    e = np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])
    return np.exp(e) if log else e


def _axis(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim != 1 or a.size < 1 or not np.all(np.isfinite(a)):
        raise ValueError(f"heatmap {name} must be a 1-D array of finite values, got shape {a.shape}")
    if a.size > 1 and not np.all(np.diff(a) > 0):
        raise ValueError(f"heatmap {name} must be strictly increasing, got {a}")
    return a


def heatmap(values, x, y, xname: str, yname: str, title: str = "", *, log: bool = True,
            cbar_label: str = "", mark: tuple[float, float] | None = None,
            mark_label: str = "paper gains", log_axes: bool = True,
            best: str | None = "min") -> Figure:
    """A metric over a grid: ``values[i, j]`` belongs to ``(x[j], y[i])``, i.e. the layout
    of ``np.meshgrid(x, y)`` (rows vary ``y``). Reshape a sweep's flat ``(B,)`` result with
    ``.reshape(len(y), len(x))``.

    ``log``: logarithmic colour scale (errors and forces span decades); ``log_axes``: log
    gain axes, cell edges at geometric midpoints. Non-finite cells (diverged runs) are drawn
    grey. The best finite cell (``best="min"`` or ``"max"``; None: no marker, for a map where
    neither end is better) is marked with a star and its value; ``mark=(x0, y0)`` adds a
    reference point, labelled ``mark_label``.
    """
    x, y = _axis(x, "x"), _axis(y, "y")
    v = np.asarray(values, dtype=float)
    if v.shape != (y.size, x.size):
        raise ValueError(f"heatmap values must have shape (len(y), len(x)) = {(y.size, x.size)}, "
                         f"got {v.shape}")
    if best not in ("min", "max", None):
        raise ValueError(f"heatmap best must be 'min', 'max' or None, got {best!r}")
    if log_axes and (np.any(x <= 0) or np.any(y <= 0)):
        raise ValueError("heatmap log_axes needs positive x and y; pass log_axes=False")
    ok = np.isfinite(v) & ((v > 0) if log else True)
    data = np.ma.masked_array(v, mask=~ok)

    fig = Figure(figsize=(6.4, 5.0), layout="constrained")
    ax = fig.add_subplot()
    if ok.any():
        lo, hi = float(v[ok].min()), float(v[ok].max())
        norm = LogNorm(lo, hi if hi > lo else lo * 1.01) if log else Normalize(lo, hi)
    else:
        norm = LogNorm(1.0, 10.0) if log else Normalize(0.0, 1.0)
    cmap = _cmap()
    mesh = ax.pcolormesh(_edges(x, log_axes), _edges(y, log_axes), data, cmap=cmap, norm=norm)
    fig.colorbar(mesh, ax=ax, label=cbar_label)
    if log_axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
    ax.set_xlabel(xname)
    ax.set_ylabel(yname)
    ax.set_title(title)
    if ok.any() and best is not None:
        flat = np.where(ok, v, np.inf if best == "min" else -np.inf)
        i, j = np.unravel_index(np.argmin(flat) if best == "min" else np.argmax(flat), v.shape)
        ax.plot([x[j]], [y[i]], marker="*", ms=16, color="white", mec="black", ls="none",
                label=f"best: {v[i, j]:.3g} at ({x[j]:.3g}, {y[i]:.3g})")
    if mark is not None:
        ax.plot([mark[0]], [mark[1]], marker="o", ms=9, mfc="none", mec="red", mew=2,
                ls="none", label=mark_label)
    if (ok.any() and best is not None) or mark is not None:
        fig.legend(loc="outside lower center", ncol=2, fontsize="small")
    if not ok.all():
        ax.text(0.99, 0.01, "grey: diverged / non-finite", transform=ax.transAxes,
                ha="right", va="bottom", fontsize="x-small")
    return fig


def _cmap():
    import matplotlib

    return matplotlib.colormaps["viridis"].with_extremes(bad="0.75")


def sweep_curves(x, curves: Mapping[str, np.ndarray], xname: str, yname: str,
                 title: str = "", *, logx: bool = True, logy: bool = True) -> Figure:
    """One metric against a swept gain ``x`` (B,) for several settings: ``curves`` maps a
    label to a `fsmc.sweep` result (B, K); each is drawn as its mean over the K draws with a
    min-max band."""
    x = _axis(x, "x")
    fig = Figure(figsize=(7.0, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for i, (label, vals) in enumerate(curves.items()):
        a = np.asarray(vals, dtype=float)
        if a.ndim == 1:
            a = a[:, None]
        if a.shape[0] != x.size:
            raise ValueError(f"sweep_curves {label!r} has {a.shape[0]} rows for {x.size} x values")
        style = _style(i)
        ax.plot(x, a.mean(axis=1), color=f"C{i}", ls=style, marker="o", ms=3, label=label)
        if a.shape[1] > 1:
            ax.fill_between(x, a.min(axis=1), a.max(axis=1), color=f"C{i}", alpha=0.15, lw=0)
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xname)
    ax.set_ylabel(yname)
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    return fig


# ---------------------------------------------------------------- tuning runs

def _history(result):
    h = np.asarray(result.history, dtype=float)
    n = np.asarray(result.history_simulations, dtype=float)
    if h.ndim != 1 or len(h) == 0 or len(n) != len(h):
        raise ValueError("result has no history (history is empty)")
    return n, h


def loss_curve(result, title: str = "") -> Figure:
    """The best training loss ``log(risk)`` so far against the simulations spent, with the
    end of each stage of the tuner marked."""
    n, h = _history(result)
    fig = Figure(figsize=(7.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(n, h, color="C3", lw=2.0, drawstyle="steps-post", label="best so far")
    seen = set()
    for st in result.stages:
        name = st.get("stage")
        if name in ("probe", "gradient", "restart", "select"):
            ax.axvline(st.get("simulations", 0), color={"probe": "0.6", "gradient": "C0",
                                                         "restart": "C1", "select": "C2"}[name],
                       ls=":", lw=1.0, label=f"end of {name}" if name not in seen else None)
            seen.add(name)
    ax.set_xlabel("simulations spent")
    ax.set_ylabel("best training loss  log(risk of objective)")
    ax.set_title(title or f"Tuning: selected {', '.join(map(str, result.selected))}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return fig


def gains_history(result, title: str = "", *, gains0=None) -> Figure:
    """The incumbent gains (CMA-ES mean, gradient iterate) against the simulations spent:
    one panel per tuned field (log y), a line style per coordinate; ``gains0`` (a `Gains`)
    adds the start gains as grey horizontal lines and ``result.gains`` is marked at the end."""
    hist = result.gains_history
    if not hist:
        raise ValueError("result has no gains history")
    n, _ = _history(result)
    fields = [p for p in result.params if p in hist] or list(hist)
    fig = Figure(figsize=(7.5, 2.1 * len(fields) + 0.6), layout="constrained")
    axes = fig.subplots(len(fields), 1, sharex=True, squeeze=False)[:, 0]
    for ax, f in zip(axes, fields):
        a = np.asarray(hist[f], dtype=float)  # (points, n)
        for j in range(a.shape[1]):
            ax.plot(n[:len(a)], a[:, j], color=f"C{j}", ls=_style(j), lw=1.2)
            ax.plot([n[-1]], [float(np.asarray(getattr(result.gains, f))[j])], "o", color=f"C{j}")
        if gains0 is not None:
            for j, v in enumerate(np.asarray(getattr(gains0, f), dtype=float)):
                ax.axhline(v, color="0.5", ls=_style(j), lw=0.8)
        ax.set_yscale("log")
        ax.set_ylabel(f)
        ax.grid(alpha=0.3, which="both")
    n_coord = np.asarray(result.gains.C).shape[-1]
    handles = [Line2D([], [], color=f"C{j}", ls=_style(j), label=f"coordinate {j + 1}")
               for j in range(n_coord)]
    handles += [Line2D([], [], color="0.5", lw=0.8, label="start gains"),
                Line2D([], [], color="0.2", marker="o", ls="", label="result")]
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize="small")
    axes[-1].set_xlabel("simulations spent")
    fig.suptitle(title or "Gains over the tuning run")
    return fig


def convergence(results: Mapping[str, object], title: str = "", *, curves=None) -> Figure:
    """Left: best training loss against simulations spent, one line per method (``results``:
    name -> `TuneResult`). Right (with ``curves``: name -> `fsmc.tuning.search.holdout_curve`
    output): held-out RMS error [nm] of each method's incumbent against simulations; the
    final answer's held-out error is the marker at the end."""
    fig = Figure(figsize=(11 if curves else 7.5, 4.5), layout="constrained")
    axes = fig.subplots(1, 2 if curves else 1, squeeze=False)[0]
    for i, (name, r) in enumerate(results.items()):
        n, h = _history(r)
        err = r.holdout_after.get("rms_error")
        label = name + (f" (held-out {err * NM:.3g} nm)" if err is not None and np.isfinite(err) else "")
        lw = 2.0 if name == "tuned" else 1.2
        axes[0].plot(n, h, drawstyle="steps-post", lw=lw, color=f"C{i}", label=label)
        if curves and name in curves and curves[name]["simulations"]:
            c = curves[name]
            axes[1].plot(c["simulations"], np.asarray(c["rms_error"]) * NM, "-", lw=lw,
                         color=f"C{i}", label=name)
            axes[1].plot([r.simulations], [err * NM], "o", color=f"C{i}")
    axes[0].set_xlabel("simulations spent")
    axes[0].set_ylabel("best training loss  log(risk of objective)")
    axes[0].legend(fontsize="small")
    if curves:
        axes[1].set_xscale("log")
        axes[1].set_yscale("log")
        axes[1].set_xlabel("simulations spent")
        axes[1].set_ylabel("held-out RMS error of the incumbent [nm]")
        axes[1].legend(fontsize="small")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(title or "Convergence at equal simulations")
    return fig


def pareto(front: Mapping, title: str = "") -> Figure:
    """A Pareto front (`fsmc.ParetoFront.to_dict()`): held-out error (position errors in nm,
    a force error in N) against effort, every weighting's answer, the non-dominated ones
    joined, the start gains marked."""
    from fsmc.rollout.evaluation import UNITS

    err, eff = front["error"], front["effort"]
    scale, err_unit = (NM, "nm") if UNITS[err] == "m" else (1.0, UNITS[err])
    pts = front["points"]
    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.add_subplot()
    x = np.array([p[eff] for p in pts], dtype=float)
    y = np.array([p[err] for p in pts], dtype=float) * scale
    nd = np.array([p["non_dominated"] for p in pts], dtype=bool)
    ax.plot(x[~nd], y[~nd], "x", color="0.5", label="dominated")
    order = np.argsort(x[nd])
    ax.plot(x[nd][order], y[nd][order], "o-", color="C3", label="non-dominated")
    ax.plot([front["start"][eff]], [front["start"][err] * scale], "*", ms=12, color="C0",
            label="start gains")
    unit = "N" if eff == "rms_force" else "N/sample"
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"{eff.replace('_', ' ')} [{unit}] (held-out)")
    ax.set_ylabel(f"{err.replace('_', ' ')} [{err_unit}] (held-out)")
    ax.set_title(title or "Accuracy against effort")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize="small")
    return fig


# ---------------------------------------------------------------- trajectories

def tracking(trajs: Mapping[str, object], title: str = "", *, stride: int | None = None,
             linthresh_nm: float | None = None, coordinates=None, axes_names=None) -> Figure:
    """Several runs (label -> `Trajectory`) on shared axes: the function-space tracking error
    ``phi - phi_ref`` [nm] of each of the n coordinates and the axis forces F [N] (line style
    per axis). The RMS error of each run is in its legend entry. ``linthresh_nm`` switches the
    error axes to symmetric-log, linear within that band. ``coordinates`` and ``axes_names``
    name them (default: eq. 26's and the paper's legs for n = 3, ``phi1..n`` and
    ``axis 1..n`` otherwise)."""
    if not trajs:
        raise ValueError("tracking needs at least one trajectory, got none")
    n = np.asarray(next(iter(trajs.values())).phi).shape[-1]
    paper = n == len(FUNCTIONS)
    coordinates = tuple(coordinates or (FUNCTIONS if paper else [f"phi{i + 1}" for i in range(n)]))
    axes_names = tuple(axes_names or (LEGS if paper else [f"axis {i + 1}" for i in range(n)]))
    fig = Figure(figsize=(11.0, 2.0 * (n + 1) + 0.5), layout="constrained")
    axes = fig.subplots(n + 1, 1, sharex=True)
    fig.suptitle(title or "Function-space tracking error and axis forces")
    for c, (label, traj) in enumerate(trajs.items()):
        t = np.asarray(traj.t)
        s = stride_for(t.shape[0]) if stride is None else int(stride)
        err = np.asarray(traj.phi) - np.asarray(traj.phi_ref)
        rms = NM * np.sqrt(np.mean(err**2))
        force = np.asarray(traj.force)
        for i in range(n):
            axes[i].plot(t[::s], NM * err[::s, i], color=f"C{c}", lw=0.8,
                         label=f"{label}: RMS {rms:.3g} nm" if i == 0 else None)
        for j in range(n):
            axes[n].plot(t[::s], force[::s, j], color=f"C{c}", lw=0.6, ls=_style(j),
                         alpha=0.8)
    for i, c in enumerate(coordinates):  # names, or `fsmc.machines.machine.Name`s with units
        name, unit = getattr(c, "name", c), getattr(c, "unit", "m")
        axes[i].set_ylabel(f"{name}\nphi - phi_ref [n{unit}]")
        if linthresh_nm is not None:
            axes[i].set_yscale("symlog", linthresh=linthresh_nm)
    axes[n].set_ylabel("axis forces F [N]")
    axes[n].set_xlabel("t [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="0.5", lw=0.5)
    axes[0].legend(fontsize="small", loc="upper right")
    axes[n].legend(handles=[Line2D([], [], color="0.3", lw=0.8, ls=_style(j), label=axes_names[j])
                            for j in range(n)], fontsize="x-small", loc="upper right",
                   ncol=min(n, 6))
    return fig


def holdout_trajectories(traj_before, traj_after, title: str = "", *,
                         labels: tuple[str, str] = ("before (gains0)", "after (tuned)"),
                         stride: int | None = None, coordinates=None, axes_names=None) -> Figure:
    """`tracking` of the starting and the tuned gains on one held-out disturbance."""
    return tracking({labels[0]: traj_before, labels[1]: traj_after},
                    title or "Held-out disturbance: before and after tuning", stride=stride,
                    coordinates=coordinates, axes_names=axes_names)

