"""Figures of the closed loop's frequency domain (matplotlib, object-oriented API; every
function returns a `matplotlib.figure.Figure` and never shows it).

- `bode`: magnitude [dB] and phase [deg] against frequency [Hz] of a per-coordinate
  transfer (S, T, disturbance to error, ...) for several controllers or gain sets, one panel
  per coordinate (or axis): n of them, at most `MAX_COLUMNS` to a row of panels;
- `bode_of`: the same, computed from `fsmc.analysis.LinearModel`s by name of the transfer,
  the panels titled with the machine's coordinate (axis) names;
- `pole_map`: continuous-equivalent poles [rad/s] of several models (symmetric-log axes,
  since the poles span -30 to -1e5 rad/s);
- `overview`: S, T and disturbance-to-error of one coordinate, magnitude and phase.

Example:
    >>> models = {lab: fsmc.linearize(plant, gains, controller=c)
    ...           for lab, c in fsmc.analysis.compare.configurations().items()}
    >>> fig = fsmc.analysis_plots.bode_of(models, "S", title="input sensitivity")
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from matplotlib.figure import Figure

from fsmc import analysis as an
from fsmc.analysis.linear import PAPER_COORDINATES
from fsmc.rollout.metrics import coordinate_names
from fsmc.viz.plots import FUNCTIONS

KINDS = {  # name -> (the model-level function, what it is, its symbol, unit of the magnitude)
    "S": (an.sensitivity, "input sensitivity S = 1 - T", "S", ""),
    "T": (an.complementary_sensitivity, "complementary sensitivity T = u / d_in", "T", ""),
    "L": (an.loop_gain, "loop gain L = T / (1 - T)", "L", ""),
    "disturbance_to_error": (an.disturbance_to_error, "error per function-space disturbance",
                             "error / d_phi", "m/(m/s^2)"),
    "noise_to_force": (an.noise_to_force, "axis force per sensor noise on the axis",
                       "force / noise", "N/m"),
    "estimate": (an.estimate_response, "DOB estimate of an axis disturbance", "d_hat / f_dis", ""),
}
PER_AXIS = ("noise_to_force", "estimate")
PER_LEG = PER_AXIS  # the paper's word
STYLES = ("-", "--", "-.", ":")
MAX_COLUMNS = 3  # panels to a row; a machine of more coordinates wraps onto further rows


def coordinate_labels(model: an.LinearModel, n: int | None = None) -> tuple[str, ...]:
    """Panel titles of the model's function coordinates: the paper's ``translation z``,
    ``rotation AM3``, ``rotation BM2`` for eq. 26, else the coordinate names (``phi1 ..
    phin`` for a model without names, of ``n`` coordinates)."""
    coords = tuple(model.coordinates)
    if coords == PAPER_COORDINATES:
        return FUNCTIONS
    return coords or coordinate_names(int(n or 0))


def axis_labels(model: an.LinearModel, n: int | None = None) -> tuple[str, ...]:
    """Panel titles of the model's axes (`fsmc.analysis.axis_labels`: ``leg 1 ..`` for the
    paper's machine, ``axis 1 ..`` for default names, else the names)."""
    axes = tuple(model.axes) or an.axis_names(int(n or 0))
    return an.axis_labels(axes, model.coordinates)


def panel_grid(n: int, max_columns: int = MAX_COLUMNS) -> tuple[int, int]:
    """(rows, columns) of panels for n curves' panels: one row of up to ``max_columns``,
    then further rows (n = 1: (1, 1); 3: (1, 3); 6: (2, 3))."""
    if n < 1:
        raise ValueError(f"panel_grid needs n >= 1 panels, got {n}")
    cols = min(n, max_columns)
    return math.ceil(n / cols), cols


def _db(h):
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(np.abs(h))


def _phase(h):
    return np.degrees(np.unwrap(np.angle(h), axis=0))


def _style(i: int, label: str) -> dict:
    # colour and line style both cycle: curves that coincide (the two DOB placements at
    # equal bandwidths) stay visible
    return {"color": f"C{i % 10}", "linestyle": STYLES[i % len(STYLES)], "label": str(label)}


def bode(freqs, curves: Mapping[str, np.ndarray], title: str = "", *, quantity: str = "",
         unit: str = "", columns=None, phase: bool = True,
         max_columns: int = MAX_COLUMNS) -> Figure:
    """Magnitude [dB] (and phase [deg]) of ``curves[label]`` (complex (n_f, n), one column per
    coordinate or axis) against ``freqs`` [Hz]: one panel (magnitude above phase) per column,
    titled with ``columns`` (n names; default ``phi1 .. phin``), at most ``max_columns`` to a
    row of panels."""
    f = np.asarray(freqs, dtype=float)
    curves = {str(k): np.asarray(h).reshape(f.shape[0], -1) for k, h in curves.items()}
    if not curves:
        raise ValueError("bode needs at least one curve")
    widths = {h.shape[-1] for h in curves.values()}
    if len(widths) != 1:
        raise ValueError(f"bode: the curves have different numbers of columns {sorted(widths)}")
    n = widths.pop()
    columns = coordinate_names(n) if columns is None else tuple(columns)
    if len(columns) != n:
        raise ValueError(f"bode: {len(columns)} column names for curves of {n} columns")
    grid_rows, cols = panel_grid(n, max_columns)
    per = 2 if phase else 1
    fig = Figure(figsize=(4.2 * cols, (2.8 * per) * grid_rows + 0.6), layout="constrained")
    axes = np.asarray(fig.subplots(grid_rows * per, cols, squeeze=False))
    for ax in axes.flat[1:]:
        ax.sharex(axes.flat[0])
    mag_label = f"|{quantity}| [dB" + (f" re 1 {unit}" if unit else "") + "]"
    panels = []
    for c in range(n):
        r, k = divmod(c, cols)
        panels.append((axes[r * per, k], axes[r * per + 1, k] if phase else None))
    for c in range(n, grid_rows * cols):  # the empty panels of the last row
        r, k = divmod(c, cols)
        for j in range(per):
            axes[r * per + j, k].set_visible(False)
    for i, (label, h) in enumerate(curves.items()):
        style = _style(i, label)
        for c, (mag, ph) in enumerate(panels):
            mag.semilogx(f, _db(h[:, c]), **style)
            if ph is not None:
                ph.semilogx(f, _phase(h[:, c]), **style)
    for name, (mag, ph) in zip(columns, panels):
        mag.set_title(str(name))
        mag.set_ylabel(mag_label)
        (ph if ph is not None else mag).set_xlabel("frequency [Hz]")
        if ph is not None:
            ph.set_ylabel("phase [deg]")
            mag.tick_params(labelbottom=False)
        for ax in (mag, ph):
            if ax is not None:
                ax.grid(True, which="both", alpha=0.3)
    panels[min(n, cols) - 1][0].legend(fontsize="small", loc="best")
    if title:
        fig.suptitle(str(title))
    return fig


def responses(models: Mapping[str, an.LinearModel], kind: str, freqs) -> dict[str, np.ndarray]:
    """``{label: complex (n_f, n)}``: the transfer ``kind`` (a key of `KINDS`) of each model
    (`fsmc.analysis.compare.transfers`: one frequency response per model, the models padded
    to one size so that they share one compiled response). The models must be of one
    machine size n."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {tuple(KINDS)}, got {kind!r}")
    if not models:
        raise ValueError("responses needs at least one model")
    sizes = {m.n_axes for m in models.values()}
    if len(sizes) != 1:
        raise ValueError(f"responses: the models are of machines of different sizes "
                         f"n = {sorted(sizes)}")
    n = max(m.n_states for m in models.values())
    return {str(k): an.compare.transfers(m.padded(n), freqs)[kind] for k, m in models.items()}


def default_freqs(models: Mapping[str, an.LinearModel], n: int = 400) -> np.ndarray:
    """0.1 Hz to 80 % of the Nyquist frequency [Hz]: the sampled loops have a zero at
    z = -1 (the zero-order hold of a double integrator) that would dominate the scale."""
    first = next(iter(models.values()))
    return np.geomspace(0.1, 0.4 / float(np.asarray(first.dt).reshape(-1)[0]), n)


def bode_of(models: Mapping[str, an.LinearModel], kind: str, freqs=None, title: str = "",
            *, phase: bool = True) -> Figure:
    """`bode` of the transfer ``kind`` of each model (``freqs`` [Hz], default
    `default_freqs`)."""
    if freqs is None:
        freqs = default_freqs(models)
    curves = responses(models, kind, freqs)  # checks kind and sizes
    _, what, symbol, unit = KINDS[kind]
    first = next(iter(models.values()))
    n = first.n_axes
    columns = axis_labels(first, n) if kind in PER_AXIS else coordinate_labels(first, n)
    return bode(freqs, curves, title or what, quantity=symbol, unit=unit, columns=columns,
                phase=phase)


def pole_map(poles: Mapping[str, np.ndarray], title: str = "", *, linthresh: float = 10.0) -> Figure:
    """Continuous-equivalent poles ``poles[label]`` (complex, rad/s; non-finite entries, the
    pure delays, are left out) in the s-plane, on symmetric-log axes."""
    fig = Figure(figsize=(7.0, 4.6), layout="constrained")
    ax = fig.subplots()
    markers = "oxs^vD+*"
    lo = -linthresh
    for i, (label, s) in enumerate(poles.items()):
        s = np.asarray(s)
        s = s[np.isfinite(s)]
        ax.plot(s.real, s.imag, linestyle="none", marker=markers[i % len(markers)],
                markersize=7, markerfacecolor="none", color=f"C{i % 10}", label=str(label))
        if s.size:
            lo = min(lo, float(s.real.min()) * 1.5)
    ax.set_xscale("symlog", linthresh=linthresh)
    ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xlim(lo, linthresh)
    ax.axvline(0.0, color="k", linewidth=0.8)
    ax.set_xlabel("Re s [rad/s]")
    ax.set_ylabel("Im s [rad/s]")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small", loc="best")
    ax.set_title(str(title) if title else "continuous-equivalent poles, log(z)/dt")
    return fig


def pole_map_of(models: Mapping[str, an.LinearModel], title: str = "") -> Figure:
    """`pole_map` of the models' continuous-equivalent poles (`fsmc.analysis.poles`)."""
    return pole_map({k: np.asarray(an.poles(m).s) for k, m in models.items()}, title)


def overview(models: Mapping[str, an.LinearModel], freqs=None, coordinate: int | str = 0,
             title: str = "") -> Figure:
    """S, T and disturbance-to-error of one coordinate (magnitude [dB] and phase [deg]
    against frequency [Hz]) for several models: one column per transfer, two rows.
    ``coordinate``: its index (0 .. n-1) or name (one of ``model.coordinates``)."""
    if freqs is None:
        freqs = default_freqs(models)
    f = np.asarray(freqs, dtype=float)
    first = next(iter(models.values()))
    if isinstance(coordinate, str):
        if coordinate not in first.coordinates:
            raise ValueError(f"overview: no coordinate {coordinate!r}; coordinates are "
                             f"{list(first.coordinates)}")
        coordinate = first.coordinates.index(coordinate)
    n = first.n_axes
    if not 0 <= int(coordinate) < n:
        raise ValueError(f"overview: coordinate {coordinate} is not in 0 .. {n - 1}")
    coordinate = int(coordinate)
    kinds = ("S", "T", "disturbance_to_error")
    fig = Figure(figsize=(13.0, 6.2), layout="constrained")
    axes = fig.subplots(2, len(kinds), sharex=True, squeeze=False)
    for j, kind in enumerate(kinds):
        _, what, symbol, unit = KINDS[kind]
        for i, (label, h) in enumerate(responses(models, kind, f).items()):
            style = _style(i, label)
            axes[0, j].semilogx(f, _db(h[:, coordinate]), **style)
            axes[1, j].semilogx(f, _phase(h[:, coordinate]), **style)
        axes[0, j].set_title(what)
        axes[0, j].set_ylabel(f"|{symbol}| [dB{' re 1 ' + unit if unit else ''}]")
        axes[1, j].set_ylabel("phase [deg]")
        axes[1, j].set_xlabel("frequency [Hz]")
        for ax in axes[:, j]:
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize="small", loc="best")
    name = coordinate_labels(first, n)[coordinate]
    fig.suptitle(str(title) if title else f"{name}: sensitivities and disturbance rejection")
    return fig
