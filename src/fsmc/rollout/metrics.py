"""Scalar performance measures of a `Trajectory`, each a pure, differentiable function.

Errors are of the true state in function space (``phi - phi_ref``, in the coordinates' own
units: metres for the paper's map); forces are the applied axis forces (newtons). The tuner uses these directly as objectives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from fsmc.rollout.simulation import Trajectory

PAPER_COORDINATES = ("z", "rot_AM3", "rot_BM2")  # the names of eq. 26's coordinates in reports


def safe_sqrt(x: jax.Array) -> jax.Array:
    """``sqrt(x)`` of a mean square, with the derivative 0 where ``x`` is exactly 0 (an error
    or force that is zero throughout: the RMS is then flat or has a kink, and 0 is its
    derivative or a subgradient); plain sqrt's infinite slope there times a zero tangent
    gave NaN gradients. NaN stays NaN."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), x * 0.0)


def coordinate_names(n: int) -> tuple[str, ...]:
    """Default names of n function coordinates: ``phi1 .. phin``."""
    return tuple(f"phi{i + 1}" for i in range(n))


def tracking_error(traj: Trajectory) -> jax.Array:
    """phi - phi_ref (N, n)."""
    return traj.phi - traj.phi_ref


def _select(x, roles, role: str):
    """The columns of x (..., N, n) with ``role`` (all when ``roles`` is None or has none)."""
    if roles is None:
        return x
    from fsmc.rollout.evaluation import role_indices

    motion, force = role_indices(roles, x.shape[-1])
    return x[..., list(motion if role == "motion" else force)]


def rms_error(traj: Trajectory, roles=None) -> jax.Array:
    """RMS over time and the n function coordinates (with ``roles``, a controller's
    `fsmc.Controller.roles`: over its motion coordinates)."""
    return safe_sqrt(jnp.mean(_select(tracking_error(traj), roles, "motion") ** 2))


def rms_error_per_coordinate(traj: Trajectory) -> jax.Array:
    """RMS over time of each function coordinate (n,)."""
    return safe_sqrt(jnp.mean(tracking_error(traj) ** 2, axis=-2))


def max_error(traj: Trajectory, roles=None) -> jax.Array:
    """Largest absolute function-space error over time and coordinates [m] (with ``roles``:
    the motion coordinates)."""
    return jnp.max(jnp.abs(_select(tracking_error(traj), roles, "motion")))


def max_error_per_coordinate(traj: Trajectory) -> jax.Array:
    """Largest absolute error of each function coordinate (n,)."""
    return jnp.max(jnp.abs(tracking_error(traj)), axis=-2)


def rms_force(traj: Trajectory) -> jax.Array:
    """RMS applied force over time and axes [N] (control effort)."""
    return safe_sqrt(jnp.mean(traj.force**2))


def chattering(traj: Trajectory) -> jax.Array:
    """Mean absolute force increment per sample, over samples 1..N-1 and axes [N] (0 for a
    run of one sample, as `fsmc.evaluate` gives it)."""
    d = jnp.abs(jnp.diff(traj.force, axis=-2))
    n = traj.force.shape[-2]
    return jnp.sum(d, axis=(-2, -1)) / (traj.force.shape[-1] * max(n - 1, 1))


ALL = {
    "rms_error": rms_error,
    "max_error": max_error,
    "rms_force": rms_force,
    "chattering": chattering,
}


def summary(traj: Trajectory, coordinates: tuple[str, ...] | None = None) -> dict[str, float]:
    """All scalar metrics, per coordinate too (named by ``coordinates``; default: the paper's
    `PAPER_COORDINATES` for three coordinates, `coordinate_names` otherwise; a machine's own
    are `fsmc.Machine.coordinate_names`), as Python floats."""
    n = traj.phi.shape[-1]
    if coordinates is None:  # the paper's names for its three coordinates, else phi1..n
        coordinates = PAPER_COORDINATES if n == len(PAPER_COORDINATES) else coordinate_names(n)
    names = tuple(coordinates)
    if len(names) != n:
        raise ValueError(f"summary: {len(names)} coordinate names for n = {n} coordinates")
    out = {name: float(fn(traj)) for name, fn in ALL.items()}
    for name, fn in (("rms_error", rms_error_per_coordinate), ("max_error", max_error_per_coordinate)):
        for c, v in zip(names, fn(traj)):
            out[f"{name}_{c}"] = float(v)
    out["diverged"] = bool(traj.diverged)
    return out


def force_error(traj: Trajectory, f_ref: jax.Array, function_map=None, roles=None) -> jax.Array:
    """RMS of the function-space contact force ``J f_env`` minus ``f_ref`` ((N, n)) [N]
    (``function_map`` default: eq. 26, the paper's machine; with ``roles``: over the force
    coordinates, for a bilateral pair the RMS of ``F_h - F_e``)."""
    from fsmc.model.function_map import PAPER_MAP

    fm = PAPER_MAP if function_map is None else function_map
    fm.check_size(traj.q.shape[-1], "the trajectory")
    f_phi = jax.vmap(fm.to_function)(traj.q, traj.f_env)
    return safe_sqrt(jnp.mean(_select(f_phi - f_ref, roles, "force") ** 2))
