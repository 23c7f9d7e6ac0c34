"""Frequency-domain comparisons of controllers and gain sets: the logic behind
``fsmc analyze``, notebook 05 and the README's tables.

- `configurations`: the estimators x DOB discretisations, as labelled `Controller`s;
- `exact_model`: the plant with the controller's own model (the setting of eq. 7);
- `eq7_sampled_poles`, `eq7_poles`, `eq7_sampled_model`: closed forms of the no-estimator
  loop under sampling, per coordinate (its poles, and its discrete transfers from ``d_phi[c]``
  to ``error[c]`` and ``u[c]`` for any n);
- `summarise` / `analyse`: one linearised loop as a JSON-ready record (poles, delays,
  margins, Ms, bandwidth); `pole_table_markdown`: the poles of several as a table;
- `quantisation_force_rms`: the leg force that a quantised sensor causes, predicted from
  the linear model with quantisation as white noise;
- `placements`, `rejection_table`: the two DOB placements with unequal bandwidths.

Everything works for a machine of any n axes (n from the plant; the coordinate and axis
names from the models).
- `jsonable`: numbers and arrays as JSON values (non-finite as ``None``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping

import jax.numpy as jnp
import numpy as np

from fsmc.analysis.frequency import frequency_response, poles, white_noise_rms
from fsmc.analysis.margins import loop_report
from fsmc.analysis.linear import (
    LinearModel, axis_labels, axis_names, coordinate_names, linearize,
)
from fsmc.model.controller import Controller
from fsmc.model.estimators import ESTIMATORS as _STRATEGIES
from fsmc.model.plant import Plant
from fsmc.rollout import metrics

ESTIMATORS = ("previous", "dob_function", "dob_robot", "none")
FORMS = ("sampled", "exact")
POLE_DECIMALS = 1  # rad/s: poles are grouped (and shown) to this precision


def label(controller: Controller) -> str:
    """``"dob_function/exact"``; ``"previous"`` and ``"none"`` have no DOB form."""
    if _STRATEGIES[controller.estimator].is_observer:
        return f"{controller.estimator}/{controller.dob_discretisation}"
    return controller.estimator


def configurations(estimators: Iterable[str] = ESTIMATORS, forms: Iterable[str] = FORMS,
                   **controller_fields) -> dict[str, Controller]:
    """Labelled controllers: every estimator with every DOB discretisation (once for the
    estimators without a DOB, whose form does not apply). ``controller_fields`` go to every
    `Controller` (default: ``ideal_sensor=True``, linear reaching)."""
    fields = {"ideal_sensor": True, **controller_fields}
    out: dict[str, Controller] = {}
    for est in estimators:
        for form in forms:
            c = Controller(estimator=est, dob_discretisation=form, **fields)
            out.setdefault(label(c), c)
    return out


def exact_model(plant: Plant) -> Plant:
    """``plant`` with the controller's own model: true mass = nominal, no friction, no gravity
    load, no quantisation or position noise (the setting of eq. 7's poles)."""
    return plant.replace(mass=plant.mass_nominal, viscous=0.0, coulomb=0.0, gravity_load=0.0,
                         quantum=0.0, pos_noise=0.0)


def eq7_sampled_matrices(C, Q, D, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The closed form of one coordinate of the loop without estimator (exact model, ideal
    sensor, linear reaching, zero reference), sampled with a zero-order hold: ``(A, B, Cy,
    Dy)`` of ``x_(k+1) = A x_k + B d_k``, ``y_k = Cy x_k + Dy d_k`` with the state ``x = (e,
    v)`` (the coordinate's error and its rate), the input ``d = d_phi[c]`` [m/s^2] (held
    over the sample, opposing the motion) and the outputs ``y = (error[c], u[c])``.

    The virtual plant ``phidd = u - d`` over one sample: ``e+ = e + dt v + dt^2/2 (u - d)``,
    ``v+ = v + dt (u - d)``, with the control ``u = -(D C/Q) e - (C/Q + D) v`` (eqs. 3, 6, 7),
    computed from the state at the start of the sample.
    """
    C, Q, D, dt = (float(x) for x in (C, Q, D, dt))
    lam, k = C / Q + D, D * C / Q
    A = np.array([[1.0 - 0.5 * dt * dt * k, dt - 0.5 * dt * dt * lam],
                  [-dt * k, 1.0 - dt * lam]])
    B = np.array([[-0.5 * dt * dt], [-dt]])
    Cy = np.array([[1.0, 0.0], [-k, -lam]])
    return A, B, Cy, np.zeros((2, 1))


def eq7_sampled_poles(C, Q, D, dt) -> np.ndarray:
    """Continuous-equivalent poles [1/s] (2,) of one coordinate of the loop without estimator,
    exact model, ideal sensor, linear reaching, sampled with a zero-order hold (closed form,
    the eigenvalues of `eq7_sampled_matrices`).

    The virtual plant ``phidd = u`` over one sample: ``e+ = e + dt v + dt^2/2 u``,
    ``v+ = v + dt u``, with ``u = -(D C/Q) e - (C/Q + D) v`` (eqs. 3, 6, 7). In continuous
    time the poles are ``-D`` and ``-C/Q``; sampling moves them by O(D dt).
    """
    z = np.linalg.eigvals(eq7_sampled_matrices(C, Q, D, dt)[0]).astype(complex)
    return np.sort_complex(np.log(z) / float(dt))


def _per_coordinate(gains) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    C, Q, D = (np.atleast_1d(np.asarray(getattr(gains, k), dtype=float)) for k in ("C", "Q", "D"))
    if not (C.ndim == Q.ndim == D.ndim == 1 and C.shape == Q.shape == D.shape):
        raise ValueError(f"expected one gain set with (n,) fields C, Q, D, got shapes "
                         f"{C.shape}, {Q.shape}, {D.shape}")
    return C, Q, D


def eq7_poles(gains, dt) -> np.ndarray:
    """`eq7_sampled_poles` of every coordinate of one gain set (``gains.C``, ``.Q``, ``.D`` of
    shape (n,)): complex (n, 2) [1/s], row c the poles of coordinate c."""
    C, Q, D = _per_coordinate(gains)
    return np.stack([eq7_sampled_poles(C[c], Q[c], D[c], dt) for c in range(C.shape[0])])


def eq7_sampled_model(gains, dt, coordinates=None) -> LinearModel:
    """The closed form of the loop without estimator for every coordinate of one gain set
    (n of them), as a `LinearModel` of 2n states (``e[c]``, ``v[c]``), the inputs
    ``d_phi[c]`` and the outputs ``error[c]``, ``u[c]`` (`eq7_sampled_matrices`, block
    diagonal: with an exact model and a linear map the coordinates decouple). It is the
    reference of ``linearize(exact_model(plant), gains, Controller(estimator="none",
    ideal_sensor=True, function_map=...))`` for any n and any full-rank map: the same
    transfers between these signals. ``coordinates``: n names (default ``phi1 .. phin``).
    """
    C, Q, D = _per_coordinate(gains)
    n = C.shape[0]
    coords = metrics.coordinate_names(n) if coordinates is None else tuple(coordinates)
    if len(coords) != n:
        raise ValueError(f"eq7_sampled_model: {len(coords)} coordinate names for n = {n}")
    A, B, Cy, Dy = (np.zeros(s) for s in ((2 * n, 2 * n), (2 * n, n), (2 * n, 2 * n), (2 * n, n)))
    for c in range(n):
        a, b, cy, dy = eq7_sampled_matrices(C[c], Q[c], D[c], dt)
        x = [c, n + c]  # e[c], v[c]
        A[np.ix_(x, x)], B[np.ix_(x, [c])] = a, b
        Cy[np.ix_([c, n + c], x)], Dy[np.ix_([c, n + c], [c])] = cy, dy  # error[c], u[c]
    m = LinearModel.from_matrices(
        A, B, Cy, Dy, dt, inputs=[f"d_phi[{c}]" for c in coords],
        outputs=[f"error[{c}]" for c in coords] + [f"u[{c}]" for c in coords],
        states=[f"e[{c}]" for c in coords] + [f"v[{c}]" for c in coords])
    return dataclasses.replace(m, coordinates=coords, axes=axis_names(n))


def _finite(x):
    x = float(x)
    return x if math.isfinite(x) else None


def jsonable(x):
    """Arrays, numbers, complex numbers, dicts and lists as JSON values: complex as
    ``[re, im]``, non-finite as ``None``."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (str, bool)) or x is None:
        return x
    a = np.asarray(x)
    if a.ndim:
        return [jsonable(v) for v in a]
    if np.iscomplexobj(a):
        return [_finite(a.real), _finite(a.imag)]
    if a.dtype.kind == "b":
        return bool(a)
    if a.dtype.kind in "iu":
        return int(a)
    return _finite(a)


def unique_poles(s: np.ndarray, decimals: int = POLE_DECIMALS) -> list[tuple[complex, int]]:
    """Distinct poles (rounded to ``decimals``) with their multiplicities, slowest first."""
    s = np.asarray(s)
    s = s[np.isfinite(s)]
    rounded = np.round(s.real, decimals) + 1j * np.round(s.imag, decimals)
    values, counts = np.unique(rounded, return_counts=True)
    order = np.lexsort((values.imag, -values.real))
    return [(complex(values[i]), int(counts[i])) for i in order]


def format_pole(p: complex, count: int = 1) -> str:
    """``-50.3`` or ``-406.4 +- 72.9j`` (a conjugate pair is shown once), with ``(x3)``."""
    if abs(p.imag) > 0:
        text = f"{p.real:.1f} +- {abs(p.imag):.1f}j"
    else:
        text = f"{p.real:.1f}"
    return text + (f" (x{count})" if count > 1 else "")


def format_poles(s: np.ndarray) -> str:
    """Distinct poles, conjugate pairs once: ``-50.3 (x3), -29.9 (x3)``."""
    parts = []
    for p, c in unique_poles(s):
        if p.imag < 0:
            continue
        parts.append(format_pole(p, c))
    return ", ".join(parts)


def summarise(model: LinearModel, freqs=None, *, pad_to: int | None = None) -> dict:
    """A JSON-ready record of one linearised loop: continuous-equivalent poles (the pure
    delays at z = 0 counted apart), the spectral abscissa and, per coordinate, the margins,
    the peak sensitivity and the bandwidth. ``pad_to``: analyse the model padded to that many
    states (`LinearModel.padded`), so that models of several estimators share one compiled
    `loop_report`; the poles are those of the model itself."""
    p = poles(model)
    r = loop_report(model if pad_to is None else model.padded(pad_to), freqs)
    delay = np.asarray(p.delay)
    s = np.asarray(p.s)[~delay]
    rep = {k: np.asarray(v) for k, v in r._asdict().items()}
    out = {
        "poles": s,
        "poles_text": format_poles(s),
        "delays": int(delay.sum()),
        "max_pole_real": float(np.max(s.real)) if s.size else -math.inf,
        "stable": bool(np.all(np.abs(np.asarray(p.z)) < 1.0)),
        "coordinates": list(model.coordinates),
        "axes": list(model.axes),
    }
    names = {"gm": "gain_margin", "gm_db": "gain_margin_db", "gm_up_db": "gain_margin_increase_db",
             "gm_down_db": "gain_margin_decrease_db", "f_pc": "phase_crossover_hz",
             "pm": "phase_margin_deg", "f_gc": "gain_crossover_hz", "ms": "peak_sensitivity",
             "f_ms": "peak_sensitivity_hz", "bandwidth": "bandwidth_hz"}
    for k, v in rep.items():
        out[names[k]] = v
    out.update(robustness_record(model if pad_to is None else model.padded(pad_to), freqs))
    return out


def robustness_record(model: LinearModel, freqs=None) -> dict:
    """The multivariable loop's robustness at the plant input (`fsmc.analysis.robustness`):
    disk margins (loop at a time per axis, multiloop) with their gain and phase margins, the
    peaks of sigma_max(S) and sigma_max(T), and the delay margin; ``{}`` for a model without
    the plant-input channels."""
    from fsmc.analysis import robustness as rb

    if not model.names("f_in"):
        return {}
    dm = rb.disk_margins(model, freqs=freqs)
    sp = rb.sigma_peaks(model, freqs)
    de = rb.delay_margin(model)
    return {
        "disk_margin_loop": np.asarray(dm.loop_at_a_time),
        "disk_margin_multiloop": float(dm.multiloop),
        "disk_gain_margin_db": float(dm.multiloop_gain_db),
        "disk_phase_margin_deg": float(dm.multiloop_phase_deg),
        "disk_margin_hz": float(dm.multiloop_frequency),
        "sigma_s_peak": float(sp.s_peak),
        "sigma_t_peak": float(sp.t_peak),
        "delay_margin_s": float(de.seconds),
        "delay_margin_samples": float(de.samples),
    }


def robustness_table_markdown(records: Mapping[str, Mapping[str, dict]]) -> str:
    """A Markdown table of `robustness_record` entries: ``records[gain_set][config]``."""
    head = ("| gain set | configuration | disk margin, loop at a time (per axis) | multiloop "
            "| its gain margin [dB] | its phase margin [deg] | max sigma(S) | max sigma(T) "
            "| delay margin [samples] |")
    rows = [head, "|" + "---|" * 9]
    fmt = lambda v, p=3: "inf" if v is not None and math.isinf(v) else (
        "none" if v is None or not math.isfinite(v) else f"{v:.{p}f}")
    for gset, by_cfg in records.items():
        for cfg, r in by_cfg.items():
            if "disk_margin_multiloop" not in r:
                continue
            lat = ", ".join(fmt(float(v)) for v in np.asarray(r["disk_margin_loop"]))
            rows.append(f"| {gset} | `{cfg}` | {lat} | {fmt(r['disk_margin_multiloop'])} | "
                        f"{fmt(r['disk_gain_margin_db'], 1)} | {fmt(r['disk_phase_margin_deg'], 1)} | "
                        f"{fmt(r['sigma_s_peak'])} | {fmt(r['sigma_t_peak'])} | "
                        f"{fmt(r['delay_margin_samples'], 1)} |")
    return "\n".join(rows)


def analyse(plant: Plant, gains, controller: Controller, scenario=None, freqs=None) -> dict:
    """`summarise` of ``linearize(plant, gains, controller, scenario)``."""
    return summarise(linearize(plant, gains, controller, scenario), freqs)


def pole_table_markdown(records: Mapping[str, Mapping[str, dict]], *, delays: bool = True) -> str:
    """A Markdown table of continuous-equivalent poles: ``records[config][gain_set]`` is a
    `summarise` record; one row per configuration, one column per gain set."""
    sets = list(next(iter(records.values())).keys())
    head = "| configuration | " + " | ".join(f"poles [1/s], {g}" for g in sets) + " |"
    rows = [head, "|---|" + "---|" * len(sets)]
    for cfg, by_set in records.items():
        cells = []
        for g in sets:
            rec = by_set[g]
            text = rec["poles_text"]
            if delays and rec["delays"]:
                text += f"; {rec['delays']} at z = 0"
            cells.append(text)
        rows.append(f"| `{cfg}` | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def transfers(model: LinearModel, freqs) -> dict[str, np.ndarray]:
    """The per-coordinate (or per-leg) transfers of `fsmc.analysis.frequency` at ``freqs``
    [Hz], each complex (n_f, n), from one frequency response of the whole model: ``S``,
    ``T``, ``L``, ``disturbance_to_error`` (error[c]/d_phi[c]), ``noise_to_force``
    (force[i]/noise[i]) and ``estimate`` (d_hat[i]/f_dis[i])."""
    h = np.asarray(frequency_response(model, freqs))

    def diag(out_group, in_group):
        rows = [model.output_index(n) for n in model.names(out_group, "output")]
        cols = [model.input_index(n) for n in model.names(in_group)]
        return h[:, rows, cols]

    T = diag("u", model.loop_input)
    return {"S": 1.0 - T, "T": T, "L": T / (1.0 - T),
            "disturbance_to_error": diag("error", "d_phi"),
            "noise_to_force": diag("force", "noise"), "estimate": diag("d_hat", "f_dis")}


def placements(plant: Plant, gains, g_high: float, g_low: float, *, coordinates=None,
               axes=None, **controller_fields) -> dict[str, LinearModel]:
    """The two DOB placements with one high and n - 1 low observer bandwidths, linearised:
    the function-space DOB with the high bandwidth on the first coordinate or on the second
    (the translation z or the rotation AM3 of the paper's machine; ``g`` per coordinate), the
    robot-space DOB with it on the first axis (leg 1; ``g`` per axis: it cannot give a
    coordinate a bandwidth of its own), and both references with one bandwidth everywhere
    (where the placements are the same controller). A machine of one axis has no second
    coordinate. ``coordinates``/``axes``: names for the labels and models (`linearize`)."""
    hi, lo = float(g_high), float(g_low)
    n = int(np.shape(plant.mass)[-1])
    fields = {"ideal_sensor": True, **controller_fields}
    probe = Controller(**fields)
    coords = coordinate_names(probe, n) if coordinates is None else tuple(
        getattr(c, "name", c) for c in coordinates)
    ax = axis_names(n) if axes is None else tuple(getattr(a, "name", a) for a in axes)
    one = lambda i: tuple(hi if j == i else lo for j in range(n))
    cases = {f"function DOB, g = {hi:g} on {coords[0]}": ("dob_function", one(0))}
    if n > 1:
        cases[f"function DOB, g = {hi:g} on {coords[1]}"] = ("dob_function", one(1))
    cases[f"robot DOB, g = {hi:g} on {axis_labels(ax, coords)[0]}"] = ("dob_robot", one(0))
    cases[f"either DOB, g = {lo:g} everywhere"] = ("dob_function", (lo,) * n)
    cases[f"either DOB, g = {hi:g} everywhere"] = ("dob_function", (hi,) * n)
    return {name: linearize(plant, gains.replace(g=list(g)),
                            Controller(estimator=est, **fields), coordinates=coords, axes=ax)
            for name, (est, g) in cases.items()}


def rejection_table(models: Mapping[str, LinearModel], freq: float) -> str:
    """A Markdown table of ``|error[c] / d_phi[c]|`` at ``freq`` [Hz] for a disturbance in each
    coordinate c (smaller is better), and the largest leak ``|error[c'] / d_phi[c]|``,
    ``c' != c``, into the other coordinates; in m per m/s^2."""
    first = next(iter(models.values()))
    coords = first.coordinates
    n = max(m.n_states for m in models.values())
    head = ("| DOB | " + " | ".join(f"disturbance in {c}" for c in coords)
            + " | largest leak into another coordinate |")
    rows = [head, "|---|" + "---|" * (len(coords) + 1)]
    for name, m in models.items():
        full = np.abs(np.asarray(frequency_response(m.padded(n), [freq])))[0]  # one compilation
        h = full[np.ix_([m.output_index(k) for k in m.names("error", "output")],
                        [m.input_index(k) for k in m.names("d_phi")])]
        leak = np.max(h - np.diag(np.diag(h)))
        leak_text = "0" if leak <= 1e-12 * np.max(h) else f"{leak:.2g}"  # rounding: none
        rows.append(f"| {name} | " + " | ".join(f"{h[c, c]:.3g}" for c in range(len(coords)))
                    + f" | {leak_text} |")
    return "\n".join(rows)


def quantisation_force_rms(model: LinearModel, quantum: float) -> jnp.ndarray:
    """Predicted RMS axis force [N] (n,) caused by position quantisation alone: the quantiser
    read as independent white noise of std ``quantum / sqrt(12)`` on each axis's position
    (valid while the position moves through many quanta between samples or dithers across
    them; the model must have a sensor, ``Controller(ideal_sensor=False)``)."""
    return white_noise_rms(model, model.names("noise"), quantum / math.sqrt(12.0),
                           outputs=model.names("force", "output"))
