"""Identification: fit plant parameters to a recorded run, by Gauss-Newton through the model.

Two replays (`identify(..., mode=...)`):

- ``"open_loop"`` (default): the recorded leg forces drive the plant model (eq. 1, RK4, ZOH)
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
independent samples). Reported as one standard deviation per parameter and leg.

Example:
    >>> rec = fsmc.identification.records.read_record("run.csv")
    >>> fit = fsmc.identify(fsmc.paper_plant(), rec)
    >>> fit.plant.mass, fit.std["mass"]
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.model import plant as plantmod
from fsmc.model.controller import Controller
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario

PARAMS = ("mass", "viscous", "coulomb", "gravity_load")  # per-leg fields that can be fitted
LINEAR = ("gravity_load",)  # fitted as an offset (may be of either sign); the rest in log
MODES = ("open_loop", "closed_loop")
FORMAT = "fsmc.Identification/1"


@dataclasses.dataclass(frozen=True, eq=False)
class Identification:
    """What `identify` found: the fitted plant, one standard deviation of each fitted field
    (per leg), residual RMS per leg [m] on the fitted and the held-out part, and the fit's
    course."""

    plant: Plant
    params: tuple[str, ...]
    std: dict  # field -> (3,) one standard deviation, in the field's unit
    residual_rms: np.ndarray  # (3,) m, fitted part
    validation_rms: np.ndarray  # (3,) m, held-out part (nan without a held-out part)
    mode: str
    iterations: int
    converged: bool
    history: np.ndarray  # residual RMS [m] per iteration
    samples: tuple  # (fitted, held out)
    autocorrelation_time: float
    simulated: np.ndarray | None = None  # (N, 3) m, the model's positions (per segment in open loop)
    covariance: np.ndarray | None = None  # (P*3, P*3) of the normalised parameters (`to_normalised`)
    plant0: Plant | None = None  # the start (it defines the normalisation)

    def to_normalised(self, plant: Plant) -> np.ndarray:
        """The normalised parameters (P*3,) of ``plant``'s fitted fields (log ratios to the
        start plant, or offsets over their scale), in which `covariance` is expressed."""
        out = []
        for p in self.params:
            v, b = np.asarray(getattr(plant, p), float), np.asarray(getattr(self.plant0, p), float)
            out.append((v - b) / np.maximum(np.abs(b), 1.0) if p in LINEAR else np.log(v / b))
        return np.concatenate(out)

    def mahalanobis(self, plant: Plant) -> float:
        """Squared Mahalanobis distance of ``plant``'s fitted fields from the estimate: about
        chi-squared with P*3 degrees of freedom if ``plant`` is the truth."""
        d = self.to_normalised(plant) - self.to_normalised(self.plant)
        return float(d @ np.linalg.pinv(self.covariance) @ d)

    def report(self) -> dict:
        """A JSON-ready report (``"format"`` versioned; `load_identification` reads it)."""
        from fsmc.tuning.result import _encode

        return {"format": FORMAT, "mode": self.mode, "params": list(self.params),
                "plant": {f: _encode(getattr(self.plant, f)) for f in Plant.specs()},
                "estimate": {p: np.asarray(getattr(self.plant, p)).tolist() for p in self.params},
                "std": {p: np.asarray(v).tolist() for p, v in self.std.items()},
                "residual_rms_m": self.residual_rms.tolist(),
                "validation_rms_m": [None if not math.isfinite(v) else v for v in self.validation_rms.tolist()],
                "iterations": self.iterations, "converged": self.converged,
                "history_rms_m": self.history.tolist(), "samples": list(self.samples),
                "autocorrelation_time": self.autocorrelation_time}

    def plant_toml(self) -> str:
        """The fitted plant as a study fragment (a ``[plant]`` table with every field)."""
        lines = ["# identified by fsmc identify; one standard deviation in the comments", "[plant]"]
        for f, sp in Plant.specs().items():
            v = np.asarray(getattr(self.plant, f), dtype=float)
            val = repr(float(v)) if v.ndim == 0 else "[" + ", ".join(repr(float(x)) for x in v) + "]"
            note = ""
            if f in self.std:
                note = "  # +- " + ", ".join(f"{x:.3g}" for x in np.asarray(self.std[f])) + f" {sp.unit}"
            lines.append(f"{f} = {val}{note}")
        return "\n".join(lines) + "\n"


def load_identification(path) -> Identification:
    """Read a report written by ``fsmc identify`` (``identify.json``)."""
    from pathlib import Path

    from fsmc.tuning.result import _decode

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ValueError(f"{path}: not an identification report (format {FORMAT!r})")
    try:
        plant = Plant(**{f: jnp.asarray(_decode(data["plant"][f], f)) for f in Plant.specs()})
        return Identification(
            plant=plant, params=tuple(data["params"]),
            std={p: np.asarray(v, float) for p, v in data["std"].items()},
            residual_rms=np.asarray(data["residual_rms_m"], float),
            validation_rms=np.asarray([np.nan if v is None else v for v in data["validation_rms_m"]]),
            mode=data["mode"], iterations=int(data["iterations"]), converged=bool(data["converged"]),
            history=np.asarray(data["history_rms_m"], float), samples=tuple(data["samples"]),
            autocorrelation_time=float(data["autocorrelation_time"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: a field is missing or malformed ({err})") from None


# --- parameterisation ----------------------------------------------------------------------


def _pack(plant0: Plant, params):
    """theta -> plant: normalised parameters (log ratio, or offset over a scale)."""
    base = {p: jnp.asarray(getattr(plant0, p)) for p in params}
    scale = {p: jnp.maximum(jnp.abs(base[p]), 1.0) for p in params}

    def to_plant(theta):  # theta (P, 3)
        fields = {}
        for i, p in enumerate(params):
            fields[p] = base[p] + scale[p] * theta[i] if p in LINEAR else base[p] * jnp.exp(theta[i])
        return plant0.replace(**fields)

    return to_plant


def _autocorrelation_time(r: np.ndarray, max_lag: int = 200) -> float:
    """Integrated autocorrelation time of residuals (N, 3), averaged over legs (>= 1)."""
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


def _open_loop_model(plant0, params, dt, n_sub, force, f_dis, length):
    """Residual function of (theta (P, 3), states (M, 2, 3)) for segments of ``length``."""
    to_plant = _pack(plant0, params)
    h = dt / n_sub

    def segment(theta, state, F, fd):
        pl = to_plant(theta)

        def step(carry, inp):
            q, qd = carry
            f, d = inp
            legs = []
            for i in range(3):
                def accel(x, v, i=i):
                    fr = plantmod.friction(pl.viscous[i], pl.coulomb[i], pl.v_s, v)
                    return plantmod.acceleration(pl.mass[i], fr, f[i], pl.gravity_load[i] + d[i])
                legs.append(plantmod.rk4(q[i], qd[i], accel, h, n_sub))
            q_new = jnp.stack([leg[0] for leg in legs])
            qd_new = jnp.stack([leg[1] for leg in legs])
            return (q_new, qd_new), q

        _, qs = jax.lax.scan(step, (state[0], state[1]), (F, fd))
        return qs  # (length, 3): the position at each sample of the segment

    return segment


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
        out.append(coef)  # (2, 3): position, velocity
    return np.asarray(out)


def _lm(residual_and_jac, x0, n_plant, *, iterations, tol, progress, label):
    """Levenberg-Marquardt on a residual vector; returns (x, history, converged, J, r)."""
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


def identify(plant0: Plant, data: dict, params: Sequence[str] = PARAMS, *,
             mode: str = "open_loop", gains: Gains | None = None,
             controller: Controller | None = None, holdout: float = 0.25,
             segment: float = 0.1, n_sub: int = 1, iterations: int = 30, tol: float = 1e-10,
             progress: bool = True) -> Identification:
    """Fit ``params`` (per-leg fields of `PARAMS`) of ``plant0`` to a recorded run.

    ``data``: a record (`fsmc.identification.records.read_record`): ``dt``, ``q_meas`` and, for the
    open-loop replay, ``force`` (``f_dis`` if known); for the closed-loop replay, ``q_ref``
    (``qd_ref``, ``qdd_ref`` optional) with the recorded ``gains`` and ``controller``.
    ``holdout``: the fraction at the end kept for validation. ``segment`` [s]: length of the
    open-loop shooting segments. Returns an `Identification` (module docstring).
    """
    params = tuple(params)
    if not params or any(p not in PARAMS for p in params) or len(set(params)) != len(params):
        raise ValueError(f"params must name distinct fields of {PARAMS}, got {params!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if not isinstance(data, dict) or "q_meas" not in data or "dt" not in data:
        raise ValueError("data must be a record with dt and q_meas (fsmc.identification.records.read_record)")
    if not (isinstance(holdout, (int, float)) and 0.0 <= holdout < 0.9):
        raise ValueError(f"holdout must be in [0, 0.9), got {holdout!r}")
    for p in params:
        v = np.asarray(getattr(plant0, p))
        if p not in LINEAR and np.any(v <= 0):
            raise ValueError(f"plant0.{p} = {v.tolist()} must be positive to be fitted "
                             "(log parameterisation); start from a rough positive guess")
    dt, q_meas = float(data["dt"]), np.asarray(data["q_meas"], float)
    n = q_meas.shape[0]
    n_fit = int(round(n * (1.0 - holdout)))
    if n_fit < 10:
        raise ValueError(f"the record has {n} samples; {n_fit} to fit is too few")
    theta0 = np.zeros((len(params), 3))
    if mode == "open_loop":
        if "force" not in data:
            raise ValueError("open-loop replay needs the recorded leg forces (columns F1..F3)")
        run = _open_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, segment, theta0,
                         iterations, tol, progress)
    else:
        if gains is None or controller is None or "q_ref" not in data:
            raise ValueError("closed-loop replay needs the recorded references (q_ref1..3), "
                             "gains and controller")
        run = _closed_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, gains, controller,
                           theta0, iterations, tol, progress)
    theta, hist, converged, J, r, r_val, simulated = run
    to_plant = _pack(plant0, params)
    plant = jax.tree_util.tree_map(np.asarray, to_plant(jnp.asarray(theta[: len(params) * 3]
                                                                     .reshape(len(params), 3))))
    # covariance of all parameters, then the plant block (segment states marginalised)
    m = len(r)
    n_par = J.shape[1]
    tau = _autocorrelation_time(r.reshape(-1, 3))
    # sandwich (heteroscedasticity-robust) covariance: quantisation error is not uniform in
    # time (near velocity reversals a leg dwells on one quantum), so weight each sample by its
    # own squared residual instead of the mean variance
    bread = np.linalg.pinv(J.T @ J)
    meat = (J * (r * r)[:, None]).T @ J
    cov = bread @ meat @ bread * tau * m / max(m - n_par, 1)
    k = len(params) * 3
    sd_theta = np.sqrt(np.maximum(np.diag(cov)[:k], 0.0)).reshape(len(params), 3)
    cov_theta = cov[:k, :k]
    std = {}
    for i, p in enumerate(params):
        v = np.asarray(getattr(plant, p))
        base = np.asarray(getattr(plant0, p))
        std[p] = sd_theta[i] * (np.maximum(np.abs(base), 1.0) if p in LINEAR else v)
    rr = r.reshape(-1, 3)
    res_rms = np.sqrt(np.mean(rr**2, axis=0))
    val_rms = (np.sqrt(np.mean(r_val.reshape(-1, 3) ** 2, axis=0)) if r_val is not None and r_val.size
               else np.full(3, np.nan))
    return Identification(plant=plant, params=params, std=std, residual_rms=res_rms,
                          validation_rms=val_rms, mode=mode, iterations=len(hist) - 1,
                          converged=converged, history=hist, samples=(n_fit, n - n_fit),
                          autocorrelation_time=tau, simulated=simulated, covariance=cov_theta,
                          plant0=plant0)


def _open_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, segment, theta0, iterations,
               tol, progress):
    force = np.asarray(data["force"], float)
    f_dis = np.asarray(data.get("f_dis", np.zeros_like(force)), float)
    length = max(10, int(round(segment / dt)))
    model = _open_loop_model(plant0, params, dt, n_sub, force, f_dis, length)
    P = len(params)

    def batches(lo, hi):
        starts = _segments(hi - lo, length) + lo
        idx = np.minimum(starts[:, None] + np.arange(length)[None, :], hi - 1)
        valid = (starts[:, None] + np.arange(length)[None, :]) < hi
        return starts, idx, valid

    scale = np.array([1e-6, 1e-4])[:, None]  # state normalisation: m, m/s

    simulated = np.full_like(q_meas, np.nan)

    def place(lo, hi, r):
        _, idx, valid = batches(lo, hi)
        rows = r.reshape(idx.shape + (3,))
        simulated[idx[valid]] = rows[valid] + q_meas[idx[valid]]

    def make(lo, hi, fit_plant: bool):
        starts, idx, valid = batches(lo, hi)
        F, fd, qm = (jnp.asarray(a[idx]) for a in (force, f_dis, q_meas))
        w = jnp.asarray(valid, float)[..., None]

        def res(theta, states):
            sims = jax.vmap(lambda s, f, d: model(theta, s * scale, f, d))(states, F, fd)
            return ((sims - qm) * w).reshape(-1)

        @jax.jit
        def res_jac(theta, states):
            # per segment: d r_m / d (theta, state_m), forward mode (P*3 + 6 tangents)
            def one(s, f, d, q, ww):
                fn = lambda th, st: ((model(th, st * scale, f, d) - q) * ww).reshape(-1)
                r = fn(theta, s)
                jt = jax.jacfwd(fn, argnums=(0, 1))(theta, s)
                return r, jt[0].reshape(r.shape[0], -1), jt[1].reshape(r.shape[0], -1)
            return jax.vmap(one)(states, F, fd, qm, w)

        states0 = _initial_states(q_meas, starts, length, dt) / scale
        return starts, res, res_jac, states0

    def assemble(res_jac, theta, states, fit_plant):
        r, jt, js = (np.asarray(a) for a in res_jac(jnp.asarray(theta), jnp.asarray(states)))
        M, L = r.shape
        blocks = []
        if fit_plant:
            blocks.append(jt.reshape(M * L, -1))
        bd = np.zeros((M * L, M * 6))
        for mi in range(M):
            bd[mi * L:(mi + 1) * L, mi * 6:(mi + 1) * 6] = js[mi]
        blocks.append(bd)
        return r.reshape(-1), np.concatenate(blocks, axis=1)

    starts, _, res_jac, states0 = make(0, n_fit, True)
    M = len(starts)
    x0 = np.concatenate([theta0.reshape(-1), states0.reshape(-1)])

    def rj(x):
        th, st = x[: P * 3].reshape(P, 3), x[P * 3:].reshape(M, 2, 3)
        return assemble(res_jac, th, st, True)

    x, hist, conv, J, r = _lm(rj, x0, P * 3, iterations=iterations, tol=tol, progress=progress,
                              label="identify (open loop)")
    theta = x[: P * 3].reshape(P, 3)
    place(0, n_fit, r)
    r_val = None
    if n_fit < q_meas.shape[0] - length // 2:  # validation: fit only the segments' states
        _, _, res_jac_v, sv0 = make(n_fit, q_meas.shape[0], False)
        Mv = sv0.shape[0]

        def rj_v(s):
            return assemble(res_jac_v, theta, s.reshape(Mv, 2, 3), False)

        sv, _, _, _, r_val = _lm(rj_v, sv0.reshape(-1), 0, iterations=10, tol=tol,
                                 progress=False, label="validate")
        place(n_fit, q_meas.shape[0], r_val)
    return x, hist, conv, J, r, r_val, simulated


def _closed_loop(plant0, params, dt, n_sub, data, q_meas, n_fit, gains, controller, theta0,
                 iterations, tol, progress):
    from fsmc.rollout.simulation import run_trajectory

    q_ref = np.asarray(data["q_ref"], float)
    if "qd_ref" in data and "qdd_ref" in data:
        from fsmc.model.references import Reference

        ref = Reference(q_ref, np.asarray(data["qd_ref"]), np.asarray(data["qdd_ref"]))
    else:
        ref = q_ref
    f_dis = np.asarray(data.get("f_dis", np.zeros_like(q_ref)), float)
    sc = Scenario.from_reference(ref, dt, f_dis=f_dis, n_sub=n_sub, q0=q_meas[0])
    to_plant = _pack(plant0, params)
    key = jax.random.key(0)
    P = len(params)
    qm = jnp.asarray(q_meas)

    def sim(theta):
        traj = run_trajectory(to_plant(theta), gains, sc, key, None, controller)
        return traj.q - qm

    @jax.jit
    def res_jac(theta):
        r = sim(theta)
        return r, jax.jacfwd(sim)(theta)

    def rj_part(x, lo, hi):
        r, j = (np.asarray(a) for a in res_jac(jnp.asarray(x.reshape(P, 3))))
        return r[lo:hi].reshape(-1), j[lo:hi].reshape((hi - lo) * 3, -1)

    x, hist, conv, J, r = _lm(lambda x: rj_part(x, 0, n_fit), theta0.reshape(-1), P * 3,
                              iterations=iterations, tol=tol, progress=progress,
                              label="identify (closed loop)")
    r_val = rj_part(x, n_fit, q_meas.shape[0])[0] if n_fit < q_meas.shape[0] else None
    simulated = np.asarray(sim(jnp.asarray(x.reshape(P, 3)))) + q_meas
    return x, hist, conv, J, r, r_val, simulated
