"""Estimates of the equivalent control (paper eq. 4), as small strategies chosen by name.

- "previous" (eq. 8): the previous *applied* control corrected by the observed sliding-variable
  increment, ``u = u_prev - ((sigma - sigma_prev)/dt + Psi)/Q``. Feeding back the applied
  (saturated) force is the anti-windup.
- "dob_function": a disturbance observer on each virtual plant ``phidd = u - d``,
  ``d_hat = z - L phid``, ``z <- a z + (1 - a)(u + L phid)``, ``a = exp(-g dt)``.
- "dob_robot": the same observer on each leg in force units,
  ``d_hatF = z - L m_n qd``, ``z`` filtering ``F + L m_n qd``; mapped to function space.
- "none": plain acceleration control ``u = phidd_des``.

The velocity gain ``L`` of the observers is ``g`` in the "sampled" discretisation (the
continuous observer's gain with its filter discretised exactly, which lets the estimate pick up
part of the control and lowers the loop gain by ``(1 - a)/(g dt)``), or ``(1 - a)/dt`` in the
"exact" one: the first-order filter of the backward-difference disturbance
``u_(k-1) - (v_k - v_(k-1))/dt``, whose only pole is ``a`` (at ``-g``), leaving the other poles
where the loop without an estimator has them (docs/model.md, "Controller").

With equal bandwidths the two observers are algebraically identical: the linear map commutes
with the scalar filter. They differ when ``g`` differs across coordinates or legs.

Each strategy has ``constants(g, dt, discretisation)`` (once per run), ``init``, ``estimate``,
``control`` and ``update``, all acting on lanes (one array per coordinate or leg). The
controller's measurements reach them as a `Measured` record.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp

from fsmc.model.lanes import Lanes, each

DISCRETISATIONS = ("sampled", "exact")


class Measured(NamedTuple):
    """What the controller knows at a sample (lanes), and its function map (static)."""

    q: Lanes  # m, measured leg positions
    qd: Lanes  # m/s, measured leg velocities
    phid: Lanes  # function-space velocity J(q) qd
    curv: Lanes | None  # Jdot qd (None for a constant map)
    mn: Lanes  # kg, nominal leg masses
    fm: Any  # the FunctionMap


class Law(NamedTuple):
    """The sliding-mode terms of a sample (lanes per coordinate) the estimators combine."""

    sigma: Lanes
    psi: Lanes
    phidd_des: Lanes  # eq. 6
    Q: Lanes
    dt: Any
    first: Any  # bool: sample 0


class Estimate(NamedTuple):
    """A disturbance estimate in function space [m/s^2], per leg [N] and in the observer's
    own units (``own``: the units of its state and its filter)."""

    phi: Lanes
    legs: Lanes
    own: Lanes


class Filter(NamedTuple):
    """The observer's first-order filter: pole ``a``, ``b = 1 - a``, velocity gain ``L``."""

    a: Lanes
    b: Lanes
    L: Lanes


def low_pass(c: Filter, z, x):
    """z <- a z + (1 - a) x: the observer's filter g/(s+g), discretised exactly (ZOH)."""
    return each(lambda zi, a, b, xi: a * zi + b * xi, z, c.a, c.b, x)


def _add_curv(u: Lanes, curv: Lanes | None) -> Lanes:
    return u if curv is None else each(lambda x, c: x + c, u, curv)


def observer_filter(g: Lanes, dt, discretisation: str) -> Filter:
    """The observer's constants from its bandwidth ``g`` [rad/s] (one run, before the loop)."""
    if discretisation not in DISCRETISATIONS:
        raise ValueError(f"dob_discretisation must be one of {DISCRETISATIONS}, got {discretisation!r}")
    a = each(lambda gi: jnp.exp(-gi * dt), g)
    b = each(lambda ai: 1.0 - ai, a)
    L = g if discretisation == "sampled" else each(lambda bi: bi / dt, b)
    return Filter(a, b, L)


@dataclasses.dataclass(frozen=True)
class FunctionDOB:
    """DOB on each virtual plant: state ``z`` in m/s^2 per function coordinate."""

    name: str = "dob_function"
    is_observer: bool = True

    def constants(self, g, dt, discretisation):
        return observer_filter(g, dt, discretisation)

    def init(self, c: Filter, m: Measured):
        return each(lambda L, v: L * v, c.L, m.phid)  # d_hat_0 = 0

    def estimate(self, c: Filter, z, m: Measured) -> Estimate:
        d_phi = each(lambda zi, L, v: zi - L * v, z, c.L, m.phid)
        return Estimate(d_phi, self.to_legs(m, d_phi), d_phi)

    def control(self, c, z, m: Measured, law: Law, d: Estimate):
        return each(lambda u, di: u + di, law.phidd_des, d.phi)

    def update(self, c: Filter, z, m: Measured, law: Law, force):
        u = _add_curv(m.fm.to_function(m.q, each(lambda f, mn: f / mn, force, m.mn)), m.curv)
        return low_pass(c, z, each(lambda ui, L, v: ui + L * v, u, c.L, m.phid))

    def to_own_units(self, m: Measured, legs_force):
        """Leg forces [N] as this observer's function-space accelerations."""
        return m.fm.to_function(m.q, each(lambda f, mn: f / mn, legs_force, m.mn))

    def to_legs(self, m: Measured, x):
        return each(lambda mn, v: mn * v, m.mn, m.fm.to_robot(m.q, x))


@dataclasses.dataclass(frozen=True)
class RobotDOB:
    """DOB on each leg in force units: state ``z`` in N per leg (``g`` per leg)."""

    name: str = "dob_robot"
    is_observer: bool = True

    def constants(self, g, dt, discretisation):
        return observer_filter(g, dt, discretisation)

    def _momentum(self, c: Filter, m: Measured):
        return each(lambda L, mn, v: L * (mn * v), c.L, m.mn, m.qd)

    def init(self, c: Filter, m: Measured):
        return self._momentum(c, m)

    def estimate(self, c: Filter, z, m: Measured) -> Estimate:
        d_legs = each(lambda zi, p: zi - p, z, self._momentum(c, m))
        return Estimate(m.fm.to_function(m.q, each(lambda d, mn: d / mn, d_legs, m.mn)), d_legs, d_legs)

    def control(self, c, z, m: Measured, law: Law, d: Estimate):
        return each(lambda u, di: u + di, law.phidd_des, d.phi)

    def update(self, c: Filter, z, m: Measured, law: Law, force):
        return low_pass(c, z, each(lambda f, p: f + p, force, self._momentum(c, m)))

    def to_own_units(self, m: Measured, legs_force):
        return legs_force

    def to_legs(self, m: Measured, x):
        return x


@dataclasses.dataclass(frozen=True)
class Previous:
    """Eq. 8: state (force applied over the previous sample [N], sigma of that sample)."""

    name: str = "previous"
    is_observer: bool = False

    def constants(self, g, dt, discretisation):
        return ()

    def init(self, c, m: Measured):
        zeros = tuple(jnp.zeros_like(v) for v in m.qd)
        return zeros, zeros

    def estimate(self, c, state, m: Measured) -> None:
        return None

    def control(self, c, state, m: Measured, law: Law, d):
        force_prev, sigma_prev = state
        u_prev = _add_curv(m.fm.to_function(m.q, each(lambda f, mn: f / mn, force_prev, m.mn)), m.curv)
        return each(lambda up, s, sp, p, Q: up - ((s - jnp.where(law.first, s, sp)) / law.dt + p) / Q,
                    u_prev, law.sigma, sigma_prev, law.psi, law.Q)

    def update(self, c, state, m: Measured, law: Law, force):
        return force, law.sigma


@dataclasses.dataclass(frozen=True)
class NoEstimate:
    """Acceleration control without compensation."""

    name: str = "none"
    is_observer: bool = False

    def constants(self, g, dt, discretisation):
        return ()

    def init(self, c, m: Measured):
        return ()

    def estimate(self, c, state, m: Measured) -> None:
        return None

    def control(self, c, state, m: Measured, law: Law, d):
        return law.phidd_des

    def update(self, c, state, m: Measured, law: Law, force):
        return ()


ESTIMATORS = {e.name: e for e in (Previous(), FunctionDOB(), RobotDOB(), NoEstimate())}
