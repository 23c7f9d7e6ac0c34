"""Transparency of a bilateral pair: the hybrid matrix of the linearised loop (Hannaford 1989).

A master-slave pair is a two-port between the operator and the environment. Its hybrid
matrix relates, at each frequency,

    [F_h, -v_s] = H(jw) [v_m, F_e]

with ``F_h`` the operator's force on the master, ``v_m`` and ``v_s`` the master's and the
slave's velocities and ``F_e`` the environment's force on the slave. A perfectly transparent
pair has ``H = [[0, 1], [-1, 0]]``: the operator feels no impedance of its own in free motion
(H11, an impedance [N s/m]), the environment's force is reflected to the hand (H12 = 1), the
slave moves as the master (H21 = -1), and the slave yields nothing to the environment while
the master is held (H22, an admittance [m/(N s)]).

`hybrid_matrix` reads it from a `fsmc.linearize` model of the pair without its terminations
(no operator, no environment): its inputs ``f_ext[i]`` are external forces the force sensors
measure, in the contact force's sign, so ``F_h = -f_ext[master]`` and ``F_e = f_ext[slave]``;
its outputs ``velocity[i]``. With the admittance ``Y`` from ``(F_h, F_e)`` to ``(v_m, v_s)``,
``H11 = 1/Y11``, ``H12 = -Y12/Y11``, ``H21 = -Y21/Y11``, ``H22 = -det(Y)/Y11``.

`transparency` measures the deviation from ideal entry by entry (H11 and H22 scaled by an
impedance ``scale`` [N s/m] so that all four are dimensionless) and the transparency band:
the frequencies from the lowest of the grid up to the first where an entry leaves ``tol``.

H is a steady-state response, so it means something only for a pair whose loop is stable.
Without its terminations the pair has a free common mode: nothing holds the two axes' common
position, which puts two poles at z = 1 (computed as 1 + 3e-8 in float32 and 1 + 1e-15 in
float64 for the shipped pair). `pair_stable` therefore calls the pair stable when no pole lies
beyond ``1 + tol`` (`STABILITY_TOL`: 1e-4 for float32 matrices, 1e-6 for float64, about
1 s^-1 and 0.01 s^-1 of growth at a 1e-4 s sample time); an unstable pair has transparency
band 0 and deviation ``inf`` (`transparency`, `fsmc.analysis.hybrid_deviation`).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsmc.analysis.frequency import frequency_response
from fsmc.analysis.linear import LinearModel

IDEAL = np.array([[0.0, 1.0], [-1.0, 0.0]])
STABILITY_TOL = {"float32": 1e-4, "float64": 1e-6}  # |z| - 1 above which a pole is unstable


def _tol(dtype) -> float:
    return STABILITY_TOL["float64" if np.dtype(dtype) == np.float64 else "float32"]


def _largest_pole(lin: LinearModel) -> float:
    """max |z| of one model's poles, on the host in float64."""
    return float(np.max(np.abs(np.linalg.eigvals(np.asarray(lin.A, np.float64))), initial=0.0))


def pair_stable(lin: LinearModel, xp=jnp):
    """Whether a linearised pair is stable apart from its free common mode: every pole of
    ``lin.A`` within ``1 + STABILITY_TOL`` of the origin (module docstring). ``xp=np``
    evaluates it on the host in float64 (a Python bool); the default, in JAX, also works on
    a batch of models and under ``jit`` (no gradient flows through it)."""
    tol = _tol(lin.A.dtype)
    if xp is np:
        return _largest_pole(lin) <= 1.0 + tol
    z = jnp.linalg.eigvals(jax.lax.stop_gradient(lin.A))
    return jnp.max(jnp.abs(z), axis=-1, initial=0.0) <= 1.0 + tol


def _axis(lin: LinearModel, which, what: str) -> str:
    names = lin.axes
    if isinstance(which, str):
        if which not in names:
            raise ValueError(f"hybrid_matrix {what}={which!r} is not an axis of the model; axes "
                             f"are {list(names)}")
        return which
    if isinstance(which, bool) or not isinstance(which, (int, np.integer)) or not 0 <= which < len(names):
        raise ValueError(f"hybrid_matrix {what} must be an axis index in [0, {len(names) - 1}] or "
                         f"a name of {list(names)}, got {which!r}")
    return names[int(which)]


def hybrid_matrix(lin: LinearModel, freqs, *, master=0, slave=1) -> jnp.ndarray:
    """The hybrid matrix H (complex (..., F, 2, 2)) of a bilateral pair at ``freqs`` [Hz], from
    a `fsmc.linearize` model of the pair without operator or environment (module docstring).
    ``master``, ``slave``: the axes (index or name; default 0 and 1).

    Example:
        >>> m = fsmc.machines.get("bilateral")
        >>> lin = fsmc.linearize(m.plant, m.gains, m.controller(ideal_sensor=True))
        >>> H = fsmc.analysis.hybrid_matrix(lin, [1.0, 10.0, 100.0])
    """
    m, s = _terminals(lin, master, slave, "hybrid_matrix")
    G = frequency_response(lin, freqs, inputs=(f"f_ext[{m}]", f"f_ext[{s}]"),
                           outputs=(f"velocity[{m}]", f"velocity[{s}]"))
    return _from_admittance(G, jnp)


def _terminals(lin: LinearModel, master, slave, who: str) -> tuple[str, str]:
    """The master's and the slave's axis names of a linearised pair (checked)."""
    if not isinstance(lin, LinearModel):
        raise ValueError(f"{who} needs a fsmc.analysis.LinearModel, got {type(lin).__name__}")
    if not lin.names("f_ext") or not lin.names("velocity", kind="output"):
        raise ValueError(f"{who} needs a model from fsmc.linearize (its f_ext inputs and "
                         "velocity outputs)")
    m, s = _axis(lin, master, "master"), _axis(lin, slave, "slave")
    if m == s:
        raise ValueError(f"{who}: master and slave are the same axis {m!r}")
    return m, s


def _from_admittance(G, xp):
    """H from the responses ``G`` (..., F, 2, 2) of (velocity[m], velocity[s]) to (f_ext[m],
    f_ext[s]), with the admittance from (F_h, F_e) = (-f_ext[m], f_ext[s]) to (v_m, v_s)."""
    Y11, Y12, Y21, Y22 = -G[..., 0, 0], G[..., 0, 1], -G[..., 1, 0], G[..., 1, 1]
    H11 = 1.0 / Y11
    H12 = -Y12 / Y11
    H21 = -Y21 / Y11
    H22 = -(Y11 * Y22 - Y12 * Y21) / Y11
    return xp.stack([xp.stack([H11, H12], -1), xp.stack([H21, H22], -1)], -2)


def _hybrid_matrix_float64(lin: LinearModel, freqs, master, slave) -> np.ndarray:
    """`hybrid_matrix` of one model evaluated on the host in float64 (NumPy) from its
    matrices, whatever the precision they were computed in. H22 is a difference of products
    that cancels where the pair is transparent (H22 -> 0 at low frequency), and in float32 the
    rounding of that difference alone reads as a deviation: the band of the bilateral pair at
    gains tuned for the stiff wall (g 2214, g_v 14422, Gamma 0.189, K_f 40) came out 0.012 Hz
    in float32 arithmetic and 3.07 Hz in float64 from the same float32 matrices, as from a
    float64 linearisation."""
    m, s = _terminals(lin, master, slave, "transparency")
    A, B, C, D = (np.asarray(x, np.float64) for x in (lin.A, lin.B, lin.C, lin.D))
    cols = [lin.input_index(f"f_ext[{a}]") for a in (m, s)]
    rows = [lin.output_index(f"velocity[{a}]") for a in (m, s)]
    z = np.exp(2j * np.pi * np.asarray(freqs, np.float64) * float(np.asarray(lin.dt)))
    eye = np.eye(A.shape[-1])
    Bc = B[:, cols]
    X = np.linalg.solve(z[:, None, None] * eye - A, np.broadcast_to(Bc, (len(z),) + Bc.shape))
    G = C[rows] @ X + D[np.ix_(rows, cols)]
    return _from_admittance(G, np)


class Transparency(NamedTuple):
    """What `transparency` returns (arrays over the frequency grid ``freqs`` [Hz])."""

    freqs: np.ndarray  # (F,) Hz
    H: np.ndarray  # (F, 2, 2) complex
    deviation: np.ndarray  # (F, 2, 2) |H - ideal|, H11 / scale and H22 * scale
    band: float  # Hz, the top of the transparency band (0: not transparent at the lowest,
    #              or an unstable pair)
    max_deviation: float  # the largest scaled deviation of any entry within ``band_limit``
    #                       (inf for an unstable pair)


def transparency(lin: LinearModel, freqs, *, tol: float = 0.1, scale: float = 10.0,
                 band_limit: float | None = None, master=0, slave=1) -> Transparency:
    """The hybrid matrix over ``freqs`` [Hz] (ascending; evaluated in float64 on the host from
    the model, whatever its precision), its deviation from ideal and the transparency band:
    the top frequency up to which every entry stays within ``tol`` of ideal (``|H11| /
    scale``, ``|H12 - 1|``, ``|H21 + 1|``, ``|H22| scale``, ``scale`` in N s/m). ``max_deviation``: the largest of them up to ``band_limit`` [Hz] (default the whole
    grid). An unstable pair (`pair_stable`) has band 0 and ``max_deviation`` inf, with a
    warning: its H is the formal frequency response of a loop that has no steady state."""
    f = np.asarray(freqs, dtype=float)
    if f.ndim != 1 or f.size < 1 or not np.all(np.isfinite(f)) or np.any(f <= 0) or np.any(np.diff(f) <= 0):
        raise ValueError("transparency freqs must be positive, finite and ascending [Hz]")
    for name, v in (("tol", tol), ("scale", scale)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (np.isfinite(v) and v > 0):
            raise ValueError(f"transparency {name} must be a positive number, got {v!r}")
    if band_limit is not None and (isinstance(band_limit, bool) or not isinstance(
            band_limit, (int, float, np.number)) or not (np.isfinite(band_limit) and band_limit > 0)):
        raise ValueError(f"transparency band_limit must be a positive frequency [Hz] or None, "
                         f"got {band_limit!r}")
    if isinstance(lin, LinearModel) and np.ndim(lin.A) != 2:
        raise ValueError("transparency takes one model, not a batch; map over the batch")
    # in float64 on the host whatever the model's precision (`_hybrid_matrix_float64`)
    H = _hybrid_matrix_float64(lin, f, master, slave)
    dev = np.abs(H - IDEAL)
    dev[:, 0, 0] /= scale
    dev[:, 1, 1] *= scale
    worst = dev.reshape(len(f), 4).max(axis=1)
    bad = np.nonzero(~(worst <= tol))[0]
    band = float(f[-1]) if bad.size == 0 else (0.0 if bad[0] == 0 else float(f[bad[0] - 1]))
    within = f <= (f[-1] if band_limit is None else float(band_limit))
    max_dev = float(worst[within].max()) if within.any() else float("nan")
    z = _largest_pole(lin)
    if not z <= 1.0 + _tol(lin.A.dtype):  # `pair_stable`'s test, z kept for the warning
        warnings.warn(f"transparency: the pair is unstable (a pole at |z| = {z:.6g} > 1 + "
                      f"{_tol(lin.A.dtype):g}): it has no steady state, so its band is 0 and its "
                      "deviation inf", RuntimeWarning, stacklevel=2)
        band, max_dev = 0.0, float("inf")
    return Transparency(f, H, dev, band, max_dev)


def pair_metrics(traj, *, master: int = 0, slave: int = 1, contact_force: float = 0.05) -> dict:
    """What a teleoperation engineer reads off a run of a bilateral pair (a `fsmc.Trajectory`
    of `fsmc.simulate` with an operator): the position error ``x_m - x_s`` (RMS and peak [m]),
    the force error ``F_h - F_e`` (RMS overall and in contact, where the slave's environment
    pushes with more than ``contact_force`` [N]), and the final forces. ``F_h = -f_env[master]``
    (the hand's force on the master), ``F_e = f_env[slave]``."""
    q = np.asarray(traj.q)
    f = np.asarray(traj.f_env)
    e = q[:, master] - q[:, slave]
    F_h, F_e = -f[:, master], f[:, slave]
    d = F_h - F_e
    touch = F_e > contact_force
    return {"position_error_rms": float(np.sqrt(np.mean(e**2))),
            "position_error_max": float(np.abs(e).max()),
            "force_error_rms": float(np.sqrt(np.mean(d**2))),
            "force_error_contact_rms": float(np.sqrt(np.mean(d[touch] ** 2))) if touch.any() else float("nan"),
            "contact_fraction": float(touch.mean()),
            "F_h_final": float(F_h[-1]), "F_e_final": float(F_e[-1]),
            "diverged": bool(traj.diverged)}


def virtual_mass(traj, *, master: int = 0, start: int = 0,
                 frequency: float | None = None) -> tuple[float, float]:
    """The mass [kg] and damping [N s/m] the operator feels in free motion, from samples
    ``start..`` of a run (``F_h = -f_env[master]``, the master's true velocity ``v``).

    With ``frequency`` [Hz] (that of a sinusoidal exploration): from the impedance
    ``Z = F_h / v`` at that frequency, the phasors fitted by least squares, ``m = Im Z / w``,
    ``b = Re Z`` (robust to the chattering of a quantised sensor). Without: a least-squares fit
    of ``F_h = m a + b v`` in the time domain (``a`` the central difference of ``v``)."""
    t = np.asarray(traj.t)
    v = np.asarray(traj.qd)[:, master]
    F_h = -np.asarray(traj.f_env)[:, master]
    if frequency is not None:
        w = 2 * np.pi * float(frequency)
        tt = t[start:]
        X = np.stack([np.ones_like(tt), np.cos(w * tt), np.sin(w * tt)], 1)
        cv = np.linalg.lstsq(X, v[start:], rcond=None)[0]
        cf = np.linalg.lstsq(X, F_h[start:], rcond=None)[0]
        Z = complex(cf[1], -cf[2]) / complex(cv[1], -cv[2])
        return float(Z.imag / w), float(Z.real)
    dt = float(t[1] - t[0])
    a = np.gradient(v, dt)
    X = np.stack([a, v], 1)[start + 1:-1]
    m, b = np.linalg.lstsq(X, F_h[start + 1:-1], rcond=None)[0]
    return float(m), float(b)
