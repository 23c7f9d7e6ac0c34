"""The axis interface: the dynamics of one single-DOF axis as a small strategy.

The closed loop's step, identification and the linearisation all integrate an axis through
this one interface (after diffrax's solver and optax's ``(init, update)`` pairs):

- ``params``: the per-axis `fsmc.Plant` fields the dynamics read (declared once here);
- ``init(q0, qd0) -> state``: the axis state, a tuple of arrays of any batch shape;
- ``derivative(p, state, force, f_dis, contact) -> d state / dt``;
- ``output(state) -> (q, qd)``: the task position and velocity (what the map, the metrics
  and the contact see);
- ``integrate(p, state, force, f_dis, contact, h, n_sub)``: one sample, ``n_sub`` classical
  RK4 substeps of ``h`` with the force and the disturbance held (zero-order hold).

``p`` maps each name of ``params`` (and ``v_s``) to that axis's value; ``contact(q, qd)`` is
the environment's force on the axis, or None. A rigid axis has state ``(q, qd)``; an axis
with more states (a compliant transmission, an actuator lag) declares more and keeps the
same calls.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax

from fsmc.model import plant as plantmod


def rk4(state: tuple, derivative: Callable, h, n_sub: int) -> tuple:
    """Advance ``state`` (a tuple of arrays) by ``n_sub`` classical RK4 substeps of ``h``."""

    def substep(y):
        k1 = derivative(y)
        k2 = derivative(tuple(a + 0.5 * h * k for a, k in zip(y, k1)))
        k3 = derivative(tuple(a + 0.5 * h * k for a, k in zip(y, k2)))
        k4 = derivative(tuple(a + h * k for a, k in zip(y, k3)))
        return tuple(a + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                     for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))

    if n_sub <= 4:
        for _ in range(n_sub):
            state = substep(state)
        return state
    return jax.lax.fori_loop(0, n_sub, lambda _, y: substep(y), state)


@dataclasses.dataclass(frozen=True)
class RigidAxis:
    """A rigid axis (paper eq. 1): ``mass qdd = F - viscous qd - coulomb tanh(qd/v_s)
    - gravity_load - f_dis - f_env(q, qd)``; state ``(q, qd)``."""

    name: str = "rigid"
    params: tuple[str, ...] = ("mass", "viscous", "coulomb", "gravity_load")
    states: tuple[str, ...] = ("q", "qd")

    def init(self, q0, qd0) -> tuple:
        return (q0, qd0)

    def output(self, state: tuple) -> tuple:
        return state[0], state[1]

    def derivative(self, p: dict, state: tuple, force, f_dis, contact: Callable | None = None):
        q, qd = state
        load = p["gravity_load"] + f_dis
        if contact is not None:
            load = load + contact(q, qd)
        fr = plantmod.friction(p["viscous"], p["coulomb"], p["v_s"], qd)
        return (qd, plantmod.acceleration(p["mass"], fr, force, load))

    def integrate(self, p: dict, state: tuple, force, f_dis, contact: Callable | None, h,
                  n_sub: int) -> tuple:
        return rk4(state, lambda y: self.derivative(p, y, force, f_dis, contact), h, n_sub)


RIGID = RigidAxis()


def axis_params(axis, fields: dict, i: int | None = None) -> dict:
    """The parameters ``axis.derivative`` reads, from a dict of plant fields (per-axis fields
    as lane tuples or (..., n) arrays when ``i`` is given: entry ``i``)."""
    pick = (lambda v: v) if i is None else (lambda v: v[i] if isinstance(v, tuple) else v[..., i])
    out = {k: pick(fields[k]) for k in axis.params}
    out["v_s"] = fields["v_s"]
    return out
