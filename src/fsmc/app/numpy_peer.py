"""The NumPy peer of the benchmark: the closed loop written again in plain NumPy.

An independent implementation, vectorised over a batch of gain sets, that `fsmc bench`
times against `fsmc.sweep` and the tests check against `fsmc` in float64. It imports nothing
of the package (only NumPy), so that a change to the package's loop cannot silently change
its reference. It covers a linear role map of any n (default: the paper's eq. 26), the
``dob_function`` estimator (either discretisation), linear reaching (eq. 7), smooth
saturation, the quantised sensor with the filtered backward difference, no environment
(docs/model.md, sections 1-4 and 8).
"""

from __future__ import annotations

import numpy as np

TM = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 0.0, -1.0]])  # eq. 26


def numpy_metrics(plant, gains, scenario, f_dis, *, dtype=np.float32,
                  dob_discretisation: str = "exact", matrix=None) -> dict[str, np.ndarray]:
    """The closed loop of docs/model.md, sections 1, 2 and 4, in plain NumPy, vectorised
    over a batch.

    A linear map ``matrix`` (n, n) (default eq. 26), ``dob_function`` estimator, linear
    reaching (eq. 7), smooth saturation, quantised sensor with the filtered backward
    difference, no environment. ``gains`` is a `fsmc.Gains` batch (each field (B, n));
    ``plant`` a single `fsmc.Plant` of n axes; ``scenario`` supplies dt, n_sub, q0, qd0 and
    the references; ``f_dis`` (N, n) [N] is the
    whole disturbance per sample (deterministic part plus held noise), shared by the batch.
    Returns ``rms_error``, ``max_error``, ``rms_force``, ``chattering`` (each (B,)) and
    ``diverged`` (B,) bool, defined as in `fsmc.evaluate` (a diverged run scores ``inf``).
    """
    cast = lambda a: np.asarray(a, dtype=dtype)
    tm_f64 = TM if matrix is None else np.asarray(matrix, dtype=float)
    tm, tm_inv = cast(tm_f64), cast(np.linalg.inv(tm_f64))
    axes = tm.shape[0]
    dt = cast(scenario.dt)
    n_sub = int(scenario.n_sub)
    h = dt / dtype(n_sub)
    q_ref, qd_ref, qdd_ref = (cast(getattr(scenario, f)) for f in ("q_ref", "qd_ref", "qdd_ref"))
    f_dis = cast(f_dis)
    n = q_ref.shape[0]
    C, Q, D, g, g_v = (cast(getattr(gains, f)) for f in ("C", "Q", "D", "g", "g_v"))
    b = C.shape[0]
    mass, mn, vis, cou, grav, lim = (cast(getattr(plant, f)) for f in (
        "mass", "mass_nominal", "viscous", "coulomb", "gravity_load", "force_limit"))
    v_s, quantum = cast(plant.v_s), float(plant.quantum)
    a, a_v = np.exp(-g * dt), np.exp(-g_v * dt)
    one = dtype(1.0)

    def quantise(x):
        return x if quantum == 0.0 else cast(quantum) * np.round(x / cast(quantum))

    def accel(v, force, fd):
        friction = vis * v + cou * np.tanh(v / v_s)
        return (force - friction - (grav + fd)) / mass

    q = np.broadcast_to(cast(scenario.q0), (b, axes)).copy()
    qd = np.broadcast_to(cast(scenario.qd0), (b, axes)).copy()
    q_m, qd_m = quantise(q), qd.copy()
    # the observer's velocity gain: g ("sampled") or (1 - a)/dt ("exact")
    L = g if dob_discretisation == "sampled" else (one - a) / dt
    z = L * (qd_m @ tm.T)  # d_hat_0 = 0
    diverged = np.zeros(b, bool)
    e2 = np.zeros((b, axes), dtype)
    e_max = np.zeros((b, axes), dtype)
    f2 = np.zeros((b, axes), dtype)
    df = np.zeros((b, axes), dtype)
    f_last = np.zeros((b, axes), dtype)
    phi_ref_all, phid_ref_all, phidd_ref_all = q_ref @ tm.T, qd_ref @ tm.T, qdd_ref @ tm.T
    for k in range(n):
        phi_ref, phid_ref = phi_ref_all[k], phid_ref_all[k]
        phid = qd_m @ tm.T
        ed = phid - phid_ref
        sigma = C * (q_m @ tm.T - phi_ref) + Q * ed  # eq. 3
        u = phidd_ref_all[k] - (C * ed + D * sigma) / Q + (z - L * phid)  # eqs. 6, 7 + DOB
        force = lim * np.tanh(mn * (u @ tm_inv.T) / lim)
        z_new = a * z + (one - a) * ((force / mn) @ tm.T + L * phid)
        x, v = q, qd
        for _ in range(n_sub):  # classical RK4, force and f_dis held over the sample
            k1v = accel(v, force, f_dis[k])
            k2v = accel(v + 0.5 * h * k1v, force, f_dis[k])
            k3v = accel(v + 0.5 * h * k2v, force, f_dis[k])
            k4v = accel(v + h * k3v, force, f_dis[k])
            k1x, k2x, k3x, k4x = v, v + 0.5 * h * k1v, v + 0.5 * h * k2v, v + h * k3v
            x = x + (h / 6.0) * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
            v = v + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
        q_m_new = quantise(x)
        qd_m_new = a_v * qd_m + (one - a_v) * (q_m_new - q_m) / dt

        e = q @ tm.T - phi_ref  # sample k: the true state before the update
        e2 += e * e
        np.maximum(e_max, np.abs(e), out=e_max)
        f2 += force * force
        if k:
            df += np.abs(force - f_last)
        f_last = force

        bad = ~(np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(v), axis=1))
        bad |= np.any(np.abs(x) > 1.0, axis=1)
        diverged |= bad
        keep = diverged[:, None]
        q, qd = np.where(keep, q, x), np.where(keep, qd, v)
        q_m, qd_m = np.where(keep, q_m, q_m_new), np.where(keep, qd_m, qd_m_new)
        z = np.where(keep, z, z_new)
    out = {
        "rms_error": np.sqrt(e2.sum(axis=1) / (axes * n)),
        "max_error": e_max.max(axis=1),
        "rms_force": np.sqrt(f2.sum(axis=1) / (axes * n)),
        "chattering": df.sum(axis=1) / (axes * max(n - 1, 1)),
    }
    out = {k: np.where(diverged, np.inf, v) for k, v in out.items()}
    out["diverged"] = diverged
    return out
