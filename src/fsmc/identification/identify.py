"""Identification: fit plant parameters to a recorded run, by Gauss-Newton through the model.

Two replays (`identify(..., mode=...)`):

- ``"open_loop"`` (default): the recorded axis forces drive the plant model (eq. 1, RK4, ZOH,
  through the axis interface `fsmc.model.axes.RIGID`, the one the closed loop integrates)
  and its positions are compared with the recorded ones. A double integrator drifts when
  replayed open loop, so the record is cut into segments (multiple shooting): each segment
  starts from its own position and velocity, fitted with the plant parameters.
- ``"closed_loop"``: the recorded references and the recorded controller (gains and
  `Controller`) drive the whole closed loop (the simulator's one step), and the simulated
  positions are compared with the recorded ones. Unrecorded disturbances then enter the
  residual; use it where forces were not recorded.

The fit is Levenberg-Marquardt on the position residuals (metres) in normalised parameters
(the log of positive ones, the gravity load relative to its start), with the Jacobian by
forward-mode differentiation (per segment in open loop). Quantisation of the recorded
positions acts as measurement noise of variance ``quantum^2 / 12`` and is not modelled.
The last ``holdout`` fraction of the record is left out of the fit and reported as validation.

Uncertainty: the Gauss-Newton covariance ``s^2 (J^T J)^-1`` of the plant parameters (the
segment states marginalised), with ``s^2`` the residual variance, inflated by the residuals'
integrated autocorrelation time (so that correlated quantisation error does not pass for
independent samples). Reported as one standard deviation per parameter and axis.

Any number of axes n >= 1: n is the plant's (``plant0.n``), and every signal of the record
must have n columns (`fsmc.identification.records.read_record` reads records of any n).

Example:
    >>> rec = fsmc.identification.records.read_record("run.csv")
    >>> fit = fsmc.identify(fsmc.paper_plant(), rec)
    >>> fit.plant.mass, fit.std["mass"]
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model import axes as axesmod
from fsmc.model.controller import Controller
from fsmc.model.gains import Gains
from fsmc.model.plant import AxisDynamics, Plant
from fsmc.model.scenario import Scenario
from fsmc.rollout.validate import check_plant

AXIS = axesmod.RIGID  # the axis dynamics the open-loop replay integrates (a rigid plant0)
REAL_AXIS = axesmod.RealAxis(True, True)
_SPECS = {**Plant.specs(), **AxisDynamics.specs()}
# the per-axis plant fields that can be fitted: the ones the axis's dynamics declare
# (mass, viscous, coulomb, gravity_load for the rigid axis; the real axis's terms where
# plant0 has them: load_mass, coupling_stiffness, coupling_damping, actuator_bandwidth)
PARAMS = tuple(p for p in AXIS.params if Plant.specs()[p].per_axis)
REAL_PARAMS = tuple(p for p in REAL_AXIS.params if p not in AXIS.params)
# fitted as an offset (a field whose rule allows either sign: the gravity load); the rest in log
LINEAR = tuple(p for p in PARAMS if Plant.specs()[p].rule == "any")
MODES = ("open_loop", "closed_loop")


class IdentificationWarning(UserWarning):
    """A fit whose result needs care: fields the record does not determine, or no
    convergence (`Identification.undetermined`, ``converged``)."""
FORMAT = "fsmc.Identification/1"


# --- JSON codec of the report's arrays ------------------------------------------------------
# The same form as a saved tuning result's arrays (``{"__array__", "dtype", "shape"}``), so
# reports written before keep reading.


def _encode_array(v) -> dict:
    a = np.asarray(v)
    return {"__array__": a.tolist(), "dtype": a.dtype.name, "shape": list(a.shape)}


def _decode_array(v, where: str) -> np.ndarray:
    if not isinstance(v, dict) or "__array__" not in v:
        raise ValueError(f"{where}: not an array")
    try:
        a = np.asarray(v["__array__"], dtype=np.dtype(v.get("dtype", "float64")))
        return a.reshape(v.get("shape", a.shape))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: not an array ({err})") from None


@dataclasses.dataclass(frozen=True, eq=False)
class Identification:
    """What `identify` found: the fitted plant (n axes), one standard deviation of each
    fitted field (per axis), residual RMS per axis [m] on the fitted and the held-out part,
    and the fit's course."""

    plant: Plant
    params: tuple[str, ...]
    std: dict  # field -> (n,) one standard deviation, in the field's unit
    residual_rms: np.ndarray  # (n,) m, fitted part
    validation_rms: np.ndarray  # (n,) m, held-out part (nan without a held-out part)
    mode: str
    iterations: int
    converged: bool
    history: np.ndarray  # residual RMS [m] per iteration
    samples: tuple  # (fitted, held out)
    autocorrelation_time: float
    simulated: np.ndarray | None = None  # (N, n) m, the model's positions (per segment in open loop)
    covariance: np.ndarray | None = None  # (P*n, P*n) of the normalised parameters (`to_normalised`)
    plant0: Plant | None = None  # the start (it defines the normalisation)
    undetermined: tuple = ()  # "field[axis]" (axis from 1) the record does not determine (std inf)

    @property
    def n(self) -> int:
        """The number of axes."""
        return int(np.shape(self.plant.mass)[-1])

    def to_normalised(self, plant: Plant) -> np.ndarray:
        """The normalised parameters (P*n,) of ``plant``'s fitted fields (log ratios to the
        start plant, or offsets over their scale), in which `covariance` is expressed."""
        out = []
        for p in self.params:
            v, b = np.asarray(getattr(plant, p), float), np.asarray(getattr(self.plant0, p), float)
            out.append((v - b) / offset_scale(self.plant0, p) if p in LINEAR else np.log(v / b))
        return np.concatenate(out)

    def mahalanobis(self, plant: Plant) -> float:
        """Squared Mahalanobis distance of ``plant``'s fitted fields from the estimate, over the
        fields the record determines (not `undetermined`): about chi-squared with as many
        degrees of freedom if ``plant`` is the truth."""
        d = self.to_normalised(plant) - self.to_normalised(self.plant)
        ok = np.isfinite(np.diag(self.covariance))  # the fields the record determines
        return float(d[ok] @ np.linalg.pinv(self.covariance[np.ix_(ok, ok)]) @ d[ok])

    def report(self) -> dict:
        """A JSON-ready report (``"format"`` versioned; `load_identification` reads it)."""
        return {"format": FORMAT, "mode": self.mode, "params": list(self.params), "axes": self.n,
                "plant": {f: _encode_array(getattr(self.plant, f)) for f in _present(self.plant)},
                "estimate": {p: np.asarray(getattr(self.plant, p)).tolist() for p in self.params},
                # null: a field the record does not determine (listed in "undetermined")
                "std": {p: [x if math.isfinite(x) else None for x in np.asarray(v, float).tolist()]
                        for p, v in self.std.items()},
                "undetermined": list(self.undetermined),
                "residual_rms_m": self.residual_rms.tolist(),
                "validation_rms_m": [None if not math.isfinite(v) else v for v in self.validation_rms.tolist()],
                "iterations": self.iterations, "converged": self.converged,
                "history_rms_m": self.history.tolist(), "samples": list(self.samples),
                "autocorrelation_time": self.autocorrelation_time}

    def plant_toml(self) -> str:
        """The fitted plant as a study fragment (a ``[plant]`` table with every field; per-axis
        fields as arrays of n values)."""
        lines = [f"# identified by fsmc identify ({self.n} axes); one standard deviation in the "
                 "comments", "[plant]"]
        for f in _present(self.plant):
            sp = _SPECS[f]
            v = np.asarray(getattr(self.plant, f), dtype=float)
            val = repr(float(v)) if v.ndim == 0 else "[" + ", ".join(repr(float(x)) for x in v) + "]"
            note = ""
            if f in self.std:
                sd = np.asarray(self.std[f], float)
                note = "  # +- " + ", ".join(f"{x:.3g}" for x in sd) + f" {sp.unit}"
                if not np.all(np.isfinite(sd)):
                    note += (" (inf: not determined by the record; one of many values that "
                             "fit it equally well)")
            lines.append(f"{f} = {val}{note}")
        return "\n".join(lines) + "\n"


def load_identification(path) -> Identification:
    """Read a report written by ``fsmc identify`` (``identify.json``)."""
    from pathlib import Path

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not an identification report (format {FORMAT!r})")
    try:
        plant = Plant(**{f: jnp.asarray(_decode_array(data["plant"][f], f"plant.{f}"))
                         for f in Plant.specs()})
        real = {f: jnp.asarray(_decode_array(data["plant"][f], f"plant.{f}"))
                for f in AxisDynamics.specs() if f in data["plant"]}
        if real:
            plant = plant.replace(**real)
        n = check_plant(plant)
        for p, v in data["std"].items():
            if np.shape(v) != (n,):
                raise ValueError(f"std.{p} has shape {np.shape(v)}, the plant has n = {n} axes")
        return Identification(
            plant=plant, params=tuple(data["params"]),
            std={p: np.array([np.inf if x is None else x for x in v], float)
                 for p, v in data["std"].items()},
            undetermined=tuple(data.get("undetermined", ())),
            residual_rms=np.asarray(data["residual_rms_m"], float),
            validation_rms=np.asarray([np.nan if v is None else v for v in data["validation_rms_m"]]),
            mode=data["mode"], iterations=int(data["iterations"]), converged=bool(data["converged"]),
            history=np.asarray(data["history_rms_m"], float), samples=tuple(data["samples"]),
            autocorrelation_time=float(data["autocorrelation_time"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: a field is missing or malformed ({err})") from None


# --- parameterisation ----------------------------------------------------------------------


def _present(plant: Plant) -> tuple[str, ...]:
    """The plant's fields: every `Plant` field and the real-axis terms it has."""
    real = () if plant.dynamics is None else tuple(
        f for f in AxisDynamics.specs() if getattr(plant.dynamics, f) is not None)
    return tuple(Plant.specs()) + real


GRAVITY = 9.81  # m/s^2: an offset parameter's scale is at least the weight of the axis's masses


def offset_scale(plant0: Plant, p: str) -> np.ndarray:
    """The scale of an offset parameter ``p`` (of `LINEAR`: the gravity load, N) in the
    normalised parameters: ``max(|start|, weight of the axis's masses, 1 N)`` per axis. The
    trust region (`MAX_STEP`) moves it by at most half that per iteration, so a start of 0 N
    reaches the weight of a heavy axis in a few iterations (with a scale of 1 N a 5 kg axis
    hanging at 49 N took 30 iterations to reach 15 N)."""
    moved = np.asarray(plant0.mass, float)
    if plant0.dynamics is not None and plant0.dynamics.load_mass is not None:
        moved = moved + np.asarray(plant0.dynamics.load_mass, float)
    return np.maximum(np.maximum(np.abs(np.asarray(getattr(plant0, p), float)), GRAVITY * moved), 1.0)


def _pack(plant0: Plant, params):
    """theta -> plant: normalised parameters (log ratio, or offset over a scale)."""
    base = {p: jnp.asarray(getattr(plant0, p)) for p in params}
    scale = {p: jnp.asarray(offset_scale(plant0, p)) for p in params if p in LINEAR}

    def to_plant(theta):  # theta (P, n)
        fields = {}
        for i, p in enumerate(params):
            fields[p] = base[p] + scale[p] * theta[i] if p in LINEAR else base[p] * jnp.exp(theta[i])
        return plant0.replace(**fields)

    return to_plant


def _autocorrelation_time(r: np.ndarray, max_lag: int = 200) -> float:
    """Integrated autocorrelation time of residuals (N, n), averaged over axes (>= 1)."""
    taus = []
    for x in np.asarray(r).reshape(r.shape[0], -1).T:
        x = x - x.mean()
        var = float(np.dot(x, x))
        if var <= 0:
            continue
        tau = 1.0
        for lag in range(1, min(max_lag, len(x) // 4)):
            rho = float(np.dot(x[:-lag], x[lag:])) / var
            if rho <= 0.05:  # truncate at the first small correlation (Sokal's window)
                break
            tau += 2.0 * rho
        taus.append(tau)
    return max(1.0, float(np.mean(taus))) if taus else 1.0


# --- open-loop replay (multiple shooting) --------------------------------------------------


def _segments(n: int, length: int) -> np.ndarray:
    """Start indices of segments of ``length`` samples covering ``n`` (the last may be
    shorter: dropped if under half a segment)."""
    starts = np.arange(0, n - length // 2, length)
    return starts if len(starts) else np.array([0])


def axis_of(plant0: Plant):
    """The axis strategy the replay integrates: the closed loop's for ``plant0``'s terms."""
    fields = {} if plant0.dynamics is None else {
        k: getattr(plant0.dynamics, k) for k in AxisDynamics.specs()}
    return axesmod.for_plant(fields)


def _open_loop_model(plant0, params, dt, n_sub, sensor_location="motor"):
    """The model of one segment, ``(theta (P, n), state (S, n), F (L, n), f_dis (L, n)) ->
    q (L, n)``: the axis strategy's own sample (``axis.integrate``), every axis at once (the
    axis kernels are elementwise, so the (n,) parameter arrays act per axis); S the axis's
    states, the position seen by the sensor (the motor's or the load's)."""
    to_plant = _pack(plant0, params)
    h = dt / n_sub
    axis = axis_of(plant0)
    motor = sensor_location == "motor" and getattr(axis, "compliant", False)

    def segment(theta, state, F, fd):
        pl = to_plant(theta)
        fields = {k: getattr(pl, k) for k in (*axis.params, "v_s")}
        p = axesmod.axis_params(axis, fields)

        def step(carry, inp):
            f, d = inp
            seen = carry[0] if motor else axis.output(carry)[0]
            return axis.integrate(p, carry, f, d, None, h, n_sub), seen

        _, qs = jax.lax.scan(step, tuple(state[i] for i in range(state.shape[0])), (F, fd))
        return qs  # (length, n): the sensed position at each sample of the segment

    return segment


def _state_scale(axis) -> np.ndarray:
    """Normalisation of the segment states: m, m/s (twice for a compliant axis), N."""
    names = axis.states if hasattr(axis, "compliant") else ("q", "qd")
    unit = {"q": 1e-6, "qd": 1e-4, "q_motor": 1e-6, "qd_motor": 1e-4, "force_actuator": 1.0}
    return np.array([unit[k] for k in names])[:, None]


def _expand_states(axis, pv: np.ndarray, force_start: np.ndarray) -> np.ndarray:
    """Segment start states (M, S, n) from position and velocity (M, 2, n): motor and load
    together, the lag's force at the recorded command (at rest in the lag)."""
    if not hasattr(axis, "compliant"):
        return pv
    parts = [pv[:, 0], pv[:, 1]]
    if axis.compliant:
        parts += [pv[:, 0], pv[:, 1]]
    if axis.lagging:
        parts.append(force_start)
    return np.stack(parts, axis=1)


def _initial_states(q_meas, starts, length, dt) -> np.ndarray:
    """Each segment's start position and velocity from a straight-line fit to its first
    samples (quantised positions make a two-sample difference useless)."""
    out = []
    w = max(5, min(length // 4, 200))
    for s in starts:
        seg = q_meas[s:s + w]
        t = np.arange(len(seg)) * dt
        A = np.stack([np.ones_like(t), t], 1)
        coef, *_ = np.linalg.lstsq(A, seg, rcond=None)
        out.append(coef)  # (2, n): position, velocity
    return np.asarray(out)


MAX_STEP = 0.5  # most a plant parameter may move in one iteration (log ratio, or scaled offset)


def _lm(residual_and_jac, x0, n_plant, *, iterations, tol, progress, label,
        max_step: float = MAX_STEP):
    """Levenberg-Marquardt on a residual vector; returns (x, history, converged, J, r).

    A trust region on the plant parameters (the first ``n_plant`` entries): a step that moves
    one of them by more than ``max_step`` is shortened along itself to that length (on the
    shipped record it changes the path, not the minimum). Without it a weakly determined
    field can be thrown far in its log by the first step: on a six-axis record with Coulomb
    and viscous friction nearly collinear (velocities near ``v_s``) the first step moved one
    log(viscous) by 12 and a later one left it at ~0, where its Jacobian column vanishes and
    it never comes back. ``max_step=inf`` gives the plain Levenberg-Marquardt step."""
    from tqdm.auto import tqdm

    x, lam = np.asarray(x0, float), 1e-3
    r, J = residual_and_jac(x)
    cost = float(r @ r)
    history = [math.sqrt(cost / len(r))]
    converged = False
    bar = tqdm(total=iterations, desc=label, unit="iteration", disable=not progress)
    for _ in range(iterations):
        JtJ, g = J.T @ J, J.T @ r
        d = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
        while True:
            A = JtJ / np.outer(d, d) + lam * np.eye(len(x))
            try:
                step = -np.linalg.solve(A, g / d) / d
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            big = float(np.max(np.abs(step[:n_plant]))) if n_plant else 0.0
            if big > max_step:  # outside the trust region: shorten the step along itself
                step = step * (max_step / big)
            r_new, J_new = residual_and_jac(x + step)
            cost_new = float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            lam *= 10.0
            if lam > 1e12:
                break
        bar.update(1)
        if not (np.isfinite(cost_new) and cost_new <= cost):
            converged = True  # no step lowers the cost: at the minimum (to rounding)
            break
        rel = (cost - cost_new) / max(cost, 1e-300)
        x, r, J, cost = x + step, r_new, J_new, cost_new
        history.append(math.sqrt(cost / len(r)))
        bar.set_postfix_str(f"residual {history[-1] * 1e9:.3g} nm")
        lam = max(lam / 3.0, 1e-9)
        if rel < tol and (n_plant == 0 or np.max(np.abs(step[:n_plant])) < 1e-6):
            converged = True
            break
    bar.close()
    return x, np.asarray(history), converged, J, r


def _signal(data: dict, name: str, N: int, n: int, columns: str) -> np.ndarray:
    """``data[name]`` as an (N, n) float array, or a `ValueError` naming both shapes."""
    a = np.asarray(data[name], float)
    if a.shape != (N, n):
        raise ValueError(f"data[{name!r}] has shape {a.shape}, but a record of {N} samples of a "
                         f"plant with n = {n} axes needs ({N}, {n}) ({columns})")
    bad = ~np.isfinite(a)
    if bad.any():
        i, j = (int(k) for k in np.argwhere(bad)[0])
        raise ValueError(f"data[{name!r}][{i}, {j}] (sample {i}, axis {j + 1}) is {float(a[i, j])!r}: "
                         "a record's signals must be finite")
    return a


def check_settings(plant0: Plant, params, holdout, *, sensor_location: str = "motor",
                   mode: str = MODES[0], n_sub: int = 1, iterations: int = 30,
                   segment: float = 0.1) -> tuple:
    """The checks of `identify`'s settings (``params`` against the fields ``plant0`` can fit,
    ``holdout``, ``sensor_location``, ``mode``, ``n_sub``, ``iterations``, ``segment``), before
    any work: ``fsmc identify`` runs them before it creates its output folder. Returns
    ``params`` as a tuple."""
    check_plant(plant0)
    params = tuple(params)
    allowed = PARAMS + tuple(p for p in REAL_PARAMS if plant0.dynamics is not None
                             and getattr(plant0.dynamics, p, None) is not None)
    if not params or any(p not in allowed for p in params) or len(set(params)) != len(params):
        extra = "" if allowed != PARAMS else (
            f" (the real-axis terms {REAL_PARAMS} can be fitted where plant0 has them: "
            "plant0.replace(load_mass=..., coupling_stiffness=..., actuator_bandwidth=...))")
        raise ValueError(f"params must name distinct fields of {allowed}, got {params!r}{extra}")
    if sensor_location not in ("motor", "load"):
        raise ValueError(f"sensor_location must be 'motor' or 'load', got {sensor_location!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if isinstance(holdout, bool) or not (isinstance(holdout, (int, float)) and 0.0 <= holdout < 0.9):
        raise ValueError(f"holdout must be in [0, 0.9), got {holdout!r}")
    for name, v, lo in (("n_sub", n_sub, 1), ("iterations", iterations, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= 100_000:
            raise ValueError(f"{name} must be an integer in {lo}..100000, got {v!r}")
    if (isinstance(segment, bool) or not isinstance(segment, (int, float, np.floating))
            or not (math.isfinite(segment) and segment > 0)):
        raise ValueError(f"segment must be a positive, finite length in seconds, got {segment!r}")
    for p in params:
        v = np.asarray(getattr(plant0, p))
        if p not in LINEAR and np.any(v <= 0):
            raise ValueError(f"plant0.{p} = {v.tolist()} must be positive to be fitted "
                             "(log parameterisation); start from a rough positive guess")
    return params


def check_data(plant0: Plant, data, holdout, *, mode: str = MODES[0], gains=None,
               controller=None) -> tuple:
    """The checks of a record against ``plant0`` and the replay (`identify`'s ``data``), before
    any work: ``fsmc identify`` runs them before it creates its output folder. Returns ``(dt,
    q_meas, signals, N, N_fit)``."""
    if not isinstance(data, dict) or "q_meas" not in data or "dt" not in data:
        raise ValueError("data must be a record with dt and q_meas (fsmc.identification.records.read_record)")
    n_axes = check_plant(plant0)
    dt = data["dt"]
    if (isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer))
            or not (math.isfinite(dt) and dt > 0)):
        raise ValueError(f"data['dt'] must be a positive, finite sample time in seconds, got {dt!r}")
    dt = float(dt)
    q_meas = np.asarray(data["q_meas"], float)
    if q_meas.ndim != 2:
        raise ValueError(f"data['q_meas'] must have shape (N, n), one column per axis, got {q_meas.shape}")
    n = q_meas.shape[0]
    q_meas = _signal(data, "q_meas", n, n_axes, _columns("q", n_axes))
    n_fit = int(round(n * (1.0 - holdout)))
    if n_fit < 10:
        raise ValueError(f"the record has {n} samples; {n_fit} to fit is too few (at least 10, "
                         f"holdout {holdout:g})")
    sig = {}
    for name, col in (("force", "F"), ("f_dis", "f_dis"), ("q_ref", "q_ref"), ("qd_ref", "qd_ref"),
                      ("qdd_ref", "qdd_ref")):
        if name in data:
            sig[name] = _signal(data, name, n, n_axes, _columns(col, n_axes))
    if mode == "open_loop" and "force" not in sig:
        raise ValueError("open-loop replay needs the recorded axis forces "
                         f"({_columns('F', n_axes)})")
    if mode != "open_loop" and (gains is None or controller is None or "q_ref" not in sig):
        raise ValueError(f"closed-loop replay needs the recorded references ({_columns('q_ref', n_axes)}), "
                         "gains and controller")
    return dt, q_meas, sig, n, n_fit


def _columns(prefix: str, n: int) -> str:
    """How the columns of a per-axis signal are named: ``F1`` or ``F1..F3``."""
    return f"column {prefix}1" if n == 1 else f"columns {prefix}1..{prefix}{n}"


def identify(plant0: Plant, data: dict, params: Sequence[str] = PARAMS, *,
             mode: str = "open_loop", gains: Gains | None = None,
             controller: Controller | None = None, holdout: float = 0.25,
             segment: float = 0.1, n_sub: int = 1, iterations: int = 30, tol: float = 1e-10,
             progress: bool = True, sensor_location: str = "motor") -> Identification:
    """Fit ``params`` (per-axis fields of `PARAMS`) of ``plant0`` (n axes) to a recorded run.

    ``data``: a record (`fsmc.identification.records.read_record`) of the same n axes:
    ``dt``, ``q_meas`` (N, n) and, for the open-loop replay, ``force`` (``f_dis`` if known);
    for the closed-loop replay, ``q_ref`` (``qd_ref``, ``qdd_ref`` optional) with the
    recorded ``gains`` (n coordinates) and ``controller`` (its ``function_map`` the machine's
    (n, n) map; the default `Controller()` carries the paper's eq. 26 and fits n = 3 only).
    ``holdout``: the fraction at the end kept for validation. ``segment`` [s]: length of the
    open-loop shooting segments. Returns an `Identification` (module docstring).

    A plant0 with real-axis terms (`fsmc.Plant.dynamics`: a two-inertia transmission, an
    actuator lag) is replayed through the real axis, and its terms can be fitted
    (``params=("coupling_stiffness", "coupling_damping", "actuator_bandwidth")``); the
    recorded positions are the motor's (``sensor_location="motor"``) or the load's, and
    each open-loop segment's start state includes the load side and the lag's force. The
    record needs excitation around the resonance and the lag (a multisine or a chirp).
    """
    params = check_settings(plant0, params, holdout, sensor_location=sensor_location, mode=mode,
                            n_sub=n_sub, iterations=iterations, segment=segment)
    dt, q_meas, sig, n, n_fit = check_data(plant0, data, holdout, mode=mode, gains=gains,
                                           controller=controller)
    n_axes = q_meas.shape[1]
    theta0 = np.zeros((len(params), n_axes))
    if mode == "open_loop":
        run = _open_loop(plant0, params, dt, n_sub, sig, q_meas, n_fit, segment, theta0,
                         iterations, tol, progress, sensor_location)
    else:
        run = _closed_loop(plant0, params, dt, n_sub, sig, q_meas, n_fit, gains, controller,
                           theta0, iterations, tol, progress, sensor_location)
    theta, hist, converged, J, r, r_val, simulated = run
    P = len(params)
    to_plant = _pack(plant0, params)
    plant = jax.tree_util.tree_map(np.asarray, to_plant(jnp.asarray(theta[: P * n_axes]
                                                                     .reshape(P, n_axes))))
    # covariance of all parameters, then the plant block (segment states marginalised)
    m = len(r)
    n_par = J.shape[1]
    tau = _autocorrelation_time(r.reshape(-1, n_axes))
    # sandwich (heteroscedasticity-robust) covariance: quantisation error is not uniform in
    # time (near velocity reversals an axis dwells on one quantum), so weight each sample by its
    # own squared residual instead of the mean variance
    k = P * n_axes
    bread, free = _bread(J)
    meat = (J * (r * r)[:, None]).T @ J
    cov = bread @ meat @ bread * tau * m / max(m - n_par, 1)
    # plant parameters the record does not determine: along a direction without information,
    # or known to worse than a factor e^STD_MAX (log) or STD_MAX times their scale (offset)
    free = free[:k] | (np.sqrt(np.maximum(np.diag(cov)[:k], 0.0)) > STD_MAX)
    cov_theta = cov[:k, :k].copy()
    cov_theta[free, :] = 0.0
    cov_theta[:, free] = 0.0
    cov_theta[free, free] = np.inf
    sd_theta = np.sqrt(np.maximum(np.diag(cov_theta), 0.0)).reshape(P, n_axes)
    undetermined = tuple(f"{p}[{j + 1}]" for i, p in enumerate(params) for j in range(n_axes)
                         if free.reshape(P, n_axes)[i, j])
    if undetermined:
        warnings.warn(IdentificationWarning(f"the record does not determine {', '.join(undetermined)} (axis numbers "
                      "from 1): their columns of the Jacobian vanish or are combinations of "
                      "others, so their values are one of many that fit equally well (standard "
                      "deviation inf). Fit fewer fields (params) or record motion that excites them "
                      "(both directions of travel for coulomb against gravity_load, "
                      "accelerations for mass)."), stacklevel=2)
    if not converged:
        warnings.warn(IdentificationWarning(
            f"the fit did not converge in {iterations} iterations (residual RMS {hist[-1]:.3g} "
            "m): raise iterations or start closer"), stacklevel=2)
    std = {}
    for i, p in enumerate(params):
        v = np.asarray(getattr(plant, p))
        base = np.asarray(getattr(plant0, p))
        std[p] = sd_theta[i] * (offset_scale(plant0, p) if p in LINEAR else v)
    rr = r.reshape(-1, n_axes)
    res_rms = np.sqrt(np.mean(rr**2, axis=0))
    val_rms = (np.sqrt(np.mean(r_val.reshape(-1, n_axes) ** 2, axis=0))
               if r_val is not None and r_val.size else np.full(n_axes, np.nan))
    return Identification(plant=plant, params=params, std=std, residual_rms=res_rms,
                          validation_rms=val_rms, mode=mode, iterations=len(hist) - 1,
                          converged=converged, history=hist, samples=(n_fit, n - n_fit),
                          autocorrelation_time=tau, simulated=simulated, covariance=cov_theta,
                          plant0=plant0, undetermined=undetermined)


RANK_RTOL = 1e-8  # a singular value of the Jacobian below this fraction of the largest: no information
STD_MAX = 10.0  # a normalised standard deviation above this (a factor e^10): not determined


def _bread(J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(J^T J)^-1`` on the directions the residuals determine, and the parameters that lie
    along the others. ``J`` is in the normalised parameters (log ratios, offsets over their
    scale, states in micrometres and 0.1 mm/s), so a direction whose singular value is below
    `RANK_RTOL` of the largest moves the residuals a hundred million times less than the best
    determined one: the record holds no information on it. Exactly proportional columns
    (Coulomb friction and the gravity load of an axis that never reverses) give about 1e-16
    there, a column of zeros (the mass of an axis that never accelerates) 0, where a plain
    pseudo-inverse reports a variance of zero. Returns the bread and a mask of the parameters
    with a component above 1e-3 along such a direction."""
    # the singular values and right vectors of J are R's (J = Q R): a QR first keeps the SVD
    # to the parameters' size (a dense open-loop Jacobian has many more rows than columns)
    r = np.linalg.qr(J, mode="r") if J.shape[0] > J.shape[1] else J
    _, sv, vt = np.linalg.svd(r, full_matrices=False)
    keep = sv > RANK_RTOL * sv[0] if sv.size and sv[0] > 0 else np.zeros(sv.shape, bool)
    v = vt[keep].T / sv[keep]
    null = vt[~keep]
    free = np.sum(null * null, axis=0) > 1e-6 if null.size else np.zeros(J.shape[1], bool)
    return v @ v.T, free


def _open_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, segment, theta0, iterations,
               tol, progress, sensor_location="motor"):
    force = data["force"]
    f_dis = data.get("f_dis", np.zeros_like(force))
    length = max(10, int(round(segment / dt)))
    model = _open_loop_model(plant0, params, dt, n_sub, sensor_location)
    P, n_axes = theta0.shape
    axis = axis_of(plant0)
    scale = _state_scale(axis)  # state normalisation: m, m/s (, N)
    n_st = scale.shape[0]
    S = n_st * n_axes  # each segment's start state: every axis state of every axis

    def batches(lo, hi):
        starts = _segments(hi - lo, length) + lo
        idx = np.minimum(starts[:, None] + np.arange(length)[None, :], hi - 1)
        valid = (starts[:, None] + np.arange(length)[None, :]) < hi
        return starts, idx, valid

    simulated = np.full_like(q_meas, np.nan)

    def place(lo, hi, r):
        _, idx, valid = batches(lo, hi)
        rows = r.reshape(idx.shape + (n_axes,))
        simulated[idx[valid]] = rows[valid] + q_meas[idx[valid]]

    def make(lo, hi):
        starts, idx, valid = batches(lo, hi)
        F, fd, qm = (jnp.asarray(a[idx]) for a in (force, f_dis, q_meas))
        w = jnp.asarray(valid, float)[..., None]

        @jax.jit
        def res_jac(theta, states):
            # per segment: d r_m / d (theta, state_m), forward mode (P*n + 2n tangents)
            def one(s, f, d, q, ww):
                fn = lambda th, st: ((model(th, st * scale, f, d) - q) * ww).reshape(-1)
                r = fn(theta, s)
                jt = jax.jacfwd(fn, argnums=(0, 1))(theta, s)
                return r, jt[0].reshape(r.shape[0], -1), jt[1].reshape(r.shape[0], -1)
            return jax.vmap(one)(states, F, fd, qm, w)

        states0 = _expand_states(axis, _initial_states(q_meas, starts, length, dt),
                                 force[starts]) / scale
        return starts, res_jac, states0

    def assemble(res_jac, theta, states, fit_plant):
        r, jt, js = (np.asarray(a) for a in res_jac(jnp.asarray(theta), jnp.asarray(states)))
        M, L = r.shape
        blocks = []
        if fit_plant:
            blocks.append(jt.reshape(M * L, -1))
        bd = np.zeros((M * L, M * S))
        for mi in range(M):
            bd[mi * L:(mi + 1) * L, mi * S:(mi + 1) * S] = js[mi]
        blocks.append(bd)
        return r.reshape(-1), np.concatenate(blocks, axis=1)

    starts, res_jac, states0 = make(0, n_fit)
    M = len(starts)
    k = P * n_axes
    x0 = np.concatenate([theta0.reshape(-1), states0.reshape(-1)])

    def rj(x):
        th, st = x[:k].reshape(P, n_axes), x[k:].reshape(M, n_st, n_axes)
        return assemble(res_jac, th, st, True)

    x, hist, conv, J, r = _lm(rj, x0, k, iterations=iterations, tol=tol, progress=progress,
                              label="identify (open loop)")
    theta = x[:k].reshape(P, n_axes)
    place(0, n_fit, r)
    r_val = None
    if n_fit < q_meas.shape[0] - length // 2:  # validation: fit only the segments' states
        _, res_jac_v, sv0 = make(n_fit, q_meas.shape[0])
        Mv = sv0.shape[0]

        def rj_v(s):
            return assemble(res_jac_v, theta, s.reshape(Mv, n_st, n_axes), False)

        sv, _, _, _, r_val = _lm(rj_v, sv0.reshape(-1), 0, iterations=10, tol=tol,
                                 progress=False, label="validate")
        place(n_fit, q_meas.shape[0], r_val)
    return x, hist, conv, J, r, r_val, simulated


def _closed_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, gains, controller, theta0,
                 iterations, tol, progress, sensor_location="motor"):
    from fsmc.rollout.simulation import run_trajectory
    from fsmc.rollout.validate import check_inputs

    q_ref = data["q_ref"]
    if "qd_ref" in data and "qdd_ref" in data:
        from fsmc.model.references import Reference

        ref = Reference(q_ref, data["qd_ref"], data["qdd_ref"])
    else:
        ref = q_ref
    f_dis = data.get("f_dis", np.zeros_like(q_ref))
    sc = Scenario.from_reference(ref, dt, f_dis=f_dis, n_sub=n_sub, q0=q_meas[0])
    to_plant = _pack(plant0, params)
    key = jax.random.key(0)
    P, n_axes = theta0.shape
    # the simulator's own checks before anything compiles: gains of n coordinates, and the
    # controller's function map must act on n axes (the default, eq. 26, only on three)
    check_inputs(plant0, gains, sc, controller, None, key)
    qm = jnp.asarray(q_meas)

    # the recorded positions are the motor's or the load's (the same on a rigid axis)
    motor = sensor_location == "motor"

    def sim(theta):
        traj = run_trajectory(to_plant(theta), gains, sc, key, None, controller)
        return (traj.q_motor if motor else traj.q) - qm

    @jax.jit
    def res_jac(theta):
        r = sim(theta)
        return r, jax.jacfwd(sim)(theta)

    def rj_part(x, lo, hi):
        r, j = (np.asarray(a) for a in res_jac(jnp.asarray(x.reshape(P, n_axes))))
        return r[lo:hi].reshape(-1), j[lo:hi].reshape((hi - lo) * n_axes, -1)

    x, hist, conv, J, r = _lm(lambda x: rj_part(x, 0, n_fit), theta0.reshape(-1), P * n_axes,
                              iterations=iterations, tol=tol, progress=progress,
                              label="identify (closed loop)")
    r_val = rj_part(x, n_fit, q_meas.shape[0])[0] if n_fit < q_meas.shape[0] else None
    simulated = np.asarray(sim(jnp.asarray(x.reshape(P, n_axes)))) + q_meas
    return x, hist, conv, J, r, r_val, simulated
