"""The sliding-mode control law in function space (paper eqs. 3, 6, 7, 13).

Everything here is elementwise: one function coordinate (or leg), any batch shape; per-
coordinate gains multiply entry by entry (diagonal C, Q, D). The reaching laws and the
actuator limits are small strategies chosen once by name (`REACHING`, `SATURATION`): each
has ``constants(gains, smoothing) -> lanes`` (computed once per run, before the time loop)
and an elementwise law.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp

from fsmc.model.lanes import each


def sliding_variable(C, Q, e, ed, theta=None, Gamma=None, f_phi=None):
    """sigma = C e + Q ed (eq. 3), minus theta plus Gamma f_phi with eq. 13's interaction."""
    sigma = C * e + Q * ed
    if theta is not None:
        sigma = sigma - theta + Gamma * f_phi
    return sigma


def desired_acceleration(C, Q, phidd_ref, ed, psi):
    """phidd_des = phidd_ref - (C ed + Psi) / Q (eq. 6): makes sigma_dot = -Psi."""
    return phidd_ref - (C * ed + psi) / Q


@dataclasses.dataclass(frozen=True)
class Linear:
    """Psi = D sigma (eq. 7)."""

    name: str = "linear"

    def constants(self, gains, smoothing: float):
        return (gains["D"],)

    def psi(self, D, sigma):
        return D * sigma


@dataclasses.dataclass(frozen=True)
class Power:
    """Psi = rho (sigma^2 + eps^2)^((alpha-1)/2) sigma: eq. 7's finite-time law
    ``-sigma^T Psi = -rho v^delta`` with ``alpha = 2 delta - 1``, smoothed at ``eps`` so that
    its gradient exists at sigma = 0."""

    name: str = "power"

    def constants(self, gains, smoothing: float):
        expo = each(lambda a: (a - 1.0) / 2.0, gains["alpha"])
        eps2 = tuple(jnp.asarray(smoothing, jnp.result_type(r)) ** 2 for r in gains["rho"])
        return gains["rho"], expo, eps2

    def psi(self, rho, expo, eps2, sigma):
        return rho * (sigma * sigma + eps2) ** expo * sigma


REACHING = {law.name: law for law in (Linear(), Power())}


def smooth_limit(force, limit):
    """limit * tanh(force / limit): the differentiable actuator limit."""
    return limit * jnp.tanh(force / limit)


def hard_limit(force, limit):
    """clip(force, -limit, limit)."""
    return jnp.clip(force, -limit, limit)


SATURATION: dict[str, Callable] = {"smooth": smooth_limit, "hard": hard_limit}
