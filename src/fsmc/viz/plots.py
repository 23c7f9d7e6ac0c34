"""Figures of simulated runs (matplotlib, object-oriented API; every function returns a
`matplotlib.figure.Figure` and never shows it). The simulator never imports this module.

`paper_figures` draws the paper's Figs. 2-5 for one `Trajectory`:

- Fig. 2, positions with disturbance in robot space: each leg's ``q`` against ``q_ref``;
- Fig. 3, error and control output in robot space: ``q - q_ref`` and the leg force ``F``;
- Fig. 4, positions in function space: ``phi`` against ``phi_ref`` for the translation along
  z and the rotations about AM3 and BM2 (eq. 26);
- Fig. 5, error and control output in function space: ``phi - phi_ref`` and ``Tm @ F``.

`comparison` overlays several runs (the four estimators) on shared axes, with a log-scale
bar chart of their RMS errors and forces. Positions are drawn in um, errors in nm.

Example:
    >>> figs = fsmc.plots.paper_figures(traj, title="DOB in function space")
    >>> figs["fig4"].savefig("fig4.png")
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from fsmc.rollout import metrics
from fsmc.model.function_map import EQ26

UM = 1e6  # m -> um
NM = 1e9  # m -> nm
LEGS = ("leg 1", "leg 2", "leg 3")
FUNCTIONS = ("translation z", "rotation AM3", "rotation BM2")
MAX_POINTS = 10_000  # samples per curve after downsampling


def stride_for(n: int, max_points: int = MAX_POINTS) -> int:
    """Sample stride that leaves at most ``max_points`` of ``n`` samples."""
    return max(1, -(-n // max_points))


class Labels:
    """What the figures call the axes and coordinates, their units, and the linear map that
    turns axis forces into the function-space control output ``J @ F``: the paper's (legs,
    eq. 26) for three axes, else the machine's (``machine=``, a `fsmc.Machine`)."""

    def __init__(self, n: int, machine=None):
        if machine is None:
            if n != 3:
                raise ValueError(f"figures of a machine with n = {n} axes need its names and "
                                 "role map: pass machine=fsmc.machines.get(...) (or the study's "
                                 "machine)")
            self.axes = LEGS
            self.coords, self.units, self.matrix = FUNCTIONS, ("m",) * 3, np.asarray(EQ26)
            self.short = ("z", "AM3", "BM2")
            return
        if machine.n != n:
            raise ValueError(f"the machine has n = {machine.n} axes, the trajectory {n}")
        if not machine.function_map.is_linear:
            raise ValueError("figures of the function-space control output need a linear role "
                             "map (J @ F); this machine's map is nonlinear")
        self.axes = tuple(a.name for a in machine.axes)
        self.coords = tuple(c.name for c in machine.coordinates)
        self.short = self.coords
        self.units = tuple(c.unit for c in machine.coordinates)
        self.matrix = np.asarray(machine.function_map.matrix, dtype=float)

    def force_unit(self, i: int) -> str:
        return {"m": "N", "rad": "N m"}.get(self.units[i], f"N ({self.units[i]})")


def _arrays(traj, stride: int | None, smooth: int = 0, names: Labels | None = None) -> dict[str, np.ndarray]:
    """The trajectory's fields as numpy arrays, every ``stride``-th sample; with ``smooth``
    > 1 also the running means (over ``smooth`` full-rate samples) of the forces."""
    n = int(np.shape(traj.t)[0])
    s = stride_for(n) if stride is None else int(stride)
    if s < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")
    full = {name: np.asarray(getattr(traj, name))
            for name in ("t", "q", "q_ref", "force", "phi", "phi_ref")}
    matrix = (names or Labels(full["force"].shape[-1])).matrix
    full["f_phi"] = full["force"] @ matrix.T  # function-space control output J @ F
    out = {k: v[::s] for k, v in full.items()}
    if smooth > 1:
        for k in ("force", "f_phi"):
            out[f"{k}_mean"] = _running_mean(full[k], smooth)[::s]
    return out


def _running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Causal running mean over ``window`` samples (fewer at the start), per column."""
    c = np.cumsum(x, axis=0)
    out = c.copy()
    out[window:] = c[window:] - c[:-window]
    counts = np.minimum(np.arange(1, x.shape[0] + 1), window)
    return out / counts[:, None]


def _scale(x: np.ndarray, unit: str = "m") -> tuple[float, str]:
    """u (micro) for signals of 0.1 u and more, n (nano) below (the rotations stay near
    zero): um or nm for metres, urad or nrad for radians."""
    return (UM, "u" + unit) if np.max(np.abs(x), initial=0.0) >= 1e-7 else (NM, "n" + unit)


def _figure(heading: str, title: str, ncols: int, width: float,
            rows: int = 3) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(width, 6.8 * max(rows, 3) / 3), layout="constrained")
    axes = fig.subplots(rows, ncols, sharex=True, squeeze=False)
    fig.suptitle(f"{heading}\n{title}" if title else heading)
    return fig, axes


def _tracking(axes, t, x, x_ref, names, units) -> None:
    for i, ax in enumerate(axes[:, 0]):
        k, unit = _scale(x_ref[:, i], units[i])
        ax.plot(t, k * x_ref[:, i], color="0.3", lw=2.5, alpha=0.5, label="reference")
        ax.plot(t, k * x[:, i], color="C0", lw=0.8, label="response")
        ax.set_ylabel(f"{names[i]} [{unit}]")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize="small")
    axes[-1, 0].set_xlabel("t [s]")


def _error_force(axes, t, err, force, force_mean, names, err_labels, force_labels,
                 window_ms: float) -> None:
    for i in range(axes.shape[0]):
        axes[i, 0].plot(t, err[:, i], color="C3", lw=0.7)
        axes[i, 0].set_ylabel(f"{names[i]}\n{err_labels[i]}")
        axes[i, 1].plot(t, force[:, i], color="C2", lw=0.5, alpha=0.45, label="per sample")
        if force_mean is not None:
            axes[i, 1].plot(t, force_mean[:, i], color="darkgreen", lw=1.0,
                            label=f"{window_ms:g} ms mean")
        axes[i, 1].set_ylabel(f"{names[i]}\n{force_labels[i]}")
        for ax in axes[i]:
            ax.grid(alpha=0.3)
    axes[0, 0].set_title("error")
    axes[0, 1].set_title("control output")
    if force_mean is not None:
        axes[0, 1].legend(loc="upper right", fontsize="small")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")


def _window(traj, window_s: float) -> tuple[int, float]:
    t = np.asarray(traj.t)
    dt = float(t[1] - t[0]) if t.shape[0] > 1 else window_s
    n = max(1, int(round(window_s / dt)))
    return n, 1e3 * n * dt


def _n(traj) -> int:
    return int(np.shape(traj.q)[-1])


def robot_positions(traj, title: str = "", *, stride: int | None = None, machine=None) -> Figure:
    """Fig. 2: each axis's position q and reference q_ref [um] against t [s] (``machine``:
    the names of a machine other than the paper's three legs)."""
    names = Labels(_n(traj), machine)
    a = _arrays(traj, stride, names=names)
    fig, axes = _figure("Positions with disturbance, robot space", title, 1, 7.5, len(names.axes))
    _tracking(axes, a["t"], a["q"], a["q_ref"], [f"q, {n}" for n in names.axes],
              ("m",) * len(names.axes))
    return fig


def robot_error_force(traj, title: str = "", *, stride: int | None = None,
                      window_s: float = 0.01, machine=None) -> Figure:
    """Fig. 3: each axis's error q - q_ref [nm] and applied force F [N] (per sample, and
    its running mean over ``window_s``) against t [s]."""
    names = Labels(_n(traj), machine)
    n, ms = _window(traj, window_s)
    a = _arrays(traj, stride, n, names)
    k = len(names.axes)
    fig, axes = _figure("Error and control output, robot space", title, 2, 11.0, k)
    _error_force(axes, a["t"], NM * (a["q"] - a["q_ref"]), a["force"], a.get("force_mean"),
                 names.axes, ["q - q_ref [nm]"] * k, ["F [N]"] * k, ms)
    return fig


def function_positions(traj, title: str = "", *, stride: int | None = None,
                       machine=None) -> Figure:
    """Fig. 4: function coordinates phi and phi_ref (the role map: eq. 26 for the paper's
    machine) against t [s]; um (urad), or nm (nrad) for a coordinate whose reference stays
    below 0.1 um."""
    names = Labels(_n(traj), machine)
    a = _arrays(traj, stride, names=names)
    fig, axes = _figure("Positions with disturbance, function space", title, 1, 7.5,
                        len(names.coords))
    _tracking(axes, a["t"], a["phi"], a["phi_ref"], names.coords, names.units)
    return fig


def function_error_force(traj, title: str = "", *, stride: int | None = None,
                         window_s: float = 0.01, machine=None) -> Figure:
    """Fig. 5: function-space error phi - phi_ref [nm or nrad] and control output J @ F [N or
    N m] (per sample, and its running mean over ``window_s``) against t [s]."""
    names = Labels(_n(traj), machine)
    n, ms = _window(traj, window_s)
    a = _arrays(traj, stride, n, names)
    k = len(names.coords)
    fig, axes = _figure("Error and control output, function space", title, 2, 11.0, k)
    _error_force(axes, a["t"], NM * (a["phi"] - a["phi_ref"]), a["f_phi"], a.get("f_phi_mean"),
                 names.coords, [f"phi - phi_ref [n{u}]" for u in names.units],
                 [f"J F [{names.force_unit(i)}]" for i in range(k)], ms)
    return fig


def paper_figures(traj, title: str = "", *, stride: int | None = None,
                  machine=None) -> dict[str, Figure]:
    """The paper's Figs. 2-5 for one run, keyed ``"fig2"`` .. ``"fig5"``; ``title`` (e.g.
    the estimator) is the second line of each figure's heading; ``machine``: a `fsmc.Machine`
    whose axis and coordinate names and role map the figures use (needed for n != 3)."""
    return {
        "fig2": robot_positions(traj, title, stride=stride, machine=machine),
        "fig3": robot_error_force(traj, title, stride=stride, machine=machine),
        "fig4": function_positions(traj, title, stride=stride, machine=machine),
        "fig5": function_error_force(traj, title, stride=stride, machine=machine),
    }


def comparison(trajs: Mapping[str, object], title: str = "", *, stride: int | None = None,
               linthresh_nm: float = 10.0, linthresh_n: float = 10.0,
               linestyles: Mapping[str, str] | None = None, machine=None) -> Figure:
    """Several runs (label -> `Trajectory`) on shared axes: function-space error per
    coordinate [nm] and leg-1 force [N] against t, on symmetric-log scales (linear within
    ``linthresh_nm`` / ``linthresh_n``, about the sensor quantum and the disturbance), and
    log-scale bars of the RMS error per coordinate [nm], the RMS force and the chattering
    (mean |F_k - F_k-1|) [N], all from `fsmc.metrics`.

    The largest curve is drawn first, so smaller ones stay visible on top; ``linestyles``
    (label -> matplotlib style, default solid) tells coinciding runs apart; ``machine``: the
    names of a machine other than the paper's (as `paper_figures`).
    """
    if not trajs:
        raise ValueError("comparison needs at least one trajectory, got none")
    labels = Labels(_n(next(iter(trajs.values()))), machine)
    k_c = len(labels.coords)
    names = list(trajs)
    rms = {k: NM * np.asarray(metrics.rms_error_per_coordinate(v)) for k, v in trajs.items()}
    effort = {k: [float(metrics.rms_force(v)), float(metrics.chattering(v))]
              for k, v in trajs.items()}
    down = {k: _arrays(v, stride, names=labels) for k, v in trajs.items()}
    colours = {k: f"C{i}" for i, k in enumerate(names)}
    styles = {k: (linestyles or {}).get(k, "-") for k in names}

    rows = k_c + 1
    fig = Figure(figsize=(13.0, 8.5 * max(rows, 4) / 4), layout="constrained")
    fig.suptitle(f"Estimator comparison: {title}" if title else "Estimator comparison")
    grid = fig.add_gridspec(rows, 2, width_ratios=(2.2, 1.0))
    left = [fig.add_subplot(grid[0, 0])]
    left += [fig.add_subplot(grid[i, 0], sharex=left[0]) for i in range(1, rows)]
    for i, name in enumerate(labels.coords):
        for k in sorted(names, key=lambda k: -rms[k][i]):
            err = NM * (down[k]["phi"][:, i] - down[k]["phi_ref"][:, i])
            left[i].plot(down[k]["t"], err, color=colours[k], lw=0.7, ls=styles[k])
        left[i].set_yscale("symlog", linthresh=linthresh_nm)
        left[i].set_ylabel(f"{name}\nphi - phi_ref [n{labels.units[i]}]")
    for k in sorted(names, key=lambda k: -effort[k][0]):
        left[-1].plot(down[k]["t"], down[k]["force"][:, 0], color=colours[k], lw=0.5,
                      ls=styles[k])
    left[-1].set_yscale("symlog", linthresh=linthresh_n)
    left[-1].set_ylabel(f"{labels.axes[0]} force F [N]")
    left[-1].set_xlabel("t [s]")
    for ax in left:
        ax.grid(alpha=0.3)
        ax.axhline(0.0, color="0.5", lw=0.5)

    width = 0.8 / len(names)
    offsets = (np.arange(len(names)) - (len(names) - 1) / 2) * width
    half = rows // 2
    ax_e = fig.add_subplot(grid[0:half, 1])
    for j, k in enumerate(names):
        ax_e.bar(np.arange(k_c) + offsets[j], rms[k], width, color=colours[k], label=k)
    ax_e.set_xticks(np.arange(k_c), labels.short)
    ax_e.set_yscale("log")
    units = sorted(set(labels.units))
    ax_e.set_ylabel(f"RMS error [{', '.join('n' + u for u in units)}]")
    ax_e.set_title("RMS function-space error")
    ax_e.grid(alpha=0.3, axis="y", which="both")
    ax_e.legend(fontsize="small")

    ax_f = fig.add_subplot(grid[half:rows, 1])
    for j, k in enumerate(names):
        ax_f.bar(np.arange(2) + offsets[j], effort[k], width, color=colours[k], label=k)
    ax_f.set_xticks(np.arange(2), ["RMS force", "chattering"])
    ax_f.set_yscale("log")
    ax_f.set_ylabel("[N]")
    ax_f.set_title("Control effort")
    ax_f.grid(alpha=0.3, axis="y", which="both")
    return fig
