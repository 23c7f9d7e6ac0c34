"""The plant: n single-DOF axes (paper eq. 1, sec. 3); the paper's machine has three
prismatic legs, each a DC motor driving a lead screw.

Per axis i, with the applied force held over a sample (zero-order hold):

    mass_i * qdd_i = F_i - viscous_i * qd_i - coulomb_i * tanh(qd_i / v_s)
                     - gravity_load_i - f_dis_i - f_env_i(q, qd)

All forces in newtons, positions in metres. The integrator is classical RK4 with ``n_sub``
equal substeps per sample. The kernels below are elementwise: they act on one axis's arrays
of any batch shape, and the axis strategy (`fsmc.model.axes`) calls them once per axis.
n is the length of ``mass``; `Plant.create` builds a plant of any n, `paper_plant` the
paper's three legs.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp

from fsmc._pytree import AXES, Record, coerce, record, spec

DYNAMICS_FIELDS = ("load_mass", "coupling_stiffness", "coupling_damping", "actuator_bandwidth")
COMPLIANCE_FIELDS = DYNAMICS_FIELDS[:3]


@record
class AxisDynamics(Record):
    """The real-axis terms of a plant (`Plant.dynamics`), each (n,) or None (term absent).

    Absent terms are static structure: a plant without them runs the rigid axis's code, and
    explicit zeros give the same numbers through the general code. ``load_mass`` and the
    coupling come together (a two-inertia axis), ``actuator_bandwidth`` alone (a lag).
    """

    load_mass: jax.Array | None = spec(AXES, "nonneg", unit="kg", default=None,
                                       doc="load side of a two-inertia axis (0: rigid)")
    coupling_stiffness: jax.Array | None = spec(AXES, "nonneg", unit="N/m", default=None,
                                                doc="transmission stiffness motor-load")
    coupling_damping: jax.Array | None = spec(AXES, "nonneg", unit="N s/m", default=None,
                                              doc="transmission damping motor-load")
    actuator_bandwidth: jax.Array | None = spec(AXES, "nonneg", unit="rad/s", default=None,
                                                doc="first-order actuator lag (0: none)")


def _dynamics_field(plant, name: str):
    dyn = plant.dynamics
    v = None if dyn is None else getattr(dyn, name)
    return jnp.zeros_like(plant.mass) if v is None else v


def _with_dynamics(dyn, values: dict, n: int | None):
    """``dyn`` with ``values`` set (None removes a term); a compliance field given alone
    brings the other two as zeros. None when no term is left."""
    cur = {k: (None if dyn is None else getattr(dyn, k)) for k in DYNAMICS_FIELDS}
    specs = AxisDynamics.specs()
    for k, v in values.items():
        cur[k] = None if v is None else coerce(v, specs[k].shape, f"Plant.{k}", n)
        if cur[k] is not None and n is not None and specs[k].per_axis and jnp.ndim(cur[k]) \
                and jnp.shape(cur[k])[-1] != n:  # named here: the zeros filled in below
            raise ValueError(f"Plant.{k} has shape {tuple(jnp.shape(cur[k]))} but the plant has "
                             f"n = {n} axes; give a number or ({n},) values")
    if "load_mass" in values and values["load_mass"] is None:  # no load side: no coupling
        cur.update(dict.fromkeys(COMPLIANCE_FIELDS))
    present = [k for k in COMPLIANCE_FIELDS if cur[k] is not None]
    if present:
        ref = cur[present[0]]
        for k in COMPLIANCE_FIELDS:
            if cur[k] is None:
                cur[k] = jnp.zeros_like(ref)
    if all(v is None for v in cur.values()):
        return None
    return AxisDynamics(**cur)


# Datasheet and reading choices behind `paper_plant` (docs/model.md, "Plant").
ROTOR_INERTIA = 11e-7  # kg m^2, Faulhaber 2642 012 CR (paper)
TORQUE_CONSTANT = 16.9e-3  # N m / A (paper; datasheet unit mN m / A)
LEAD = 0.5e-3  # m per revolution, fine-pitch screw (choice)
KU = 1e-5  # kg m^2, the paper's Ku read as the nominal shaft inertia (choice)

@record
class Plant(Record):
    """Physical axis parameters (arrays; per axis (n,) unless noted).

    Example:
        >>> plant = fsmc.paper_plant().replace(quantum=0.0)   # perfect position sensor
        >>> stage = fsmc.Plant.create(mass=[2.0, 2.5], force_limit=100.0, viscous=5.0)
    """

    mass: jax.Array = spec(AXES, "pos", unit="kg", doc="true translational inertia of each leg")
    mass_nominal: jax.Array = spec(AXES, "pos", unit="kg", doc="what the controller believes")
    viscous: jax.Array = spec(AXES, "nonneg", unit="N s/m", doc="viscous friction")
    coulomb: jax.Array = spec(AXES, "nonneg", unit="N", doc="Coulomb friction level")
    v_s: jax.Array = spec((), "pos", unit="m/s", doc="tanh smoothing of Coulomb friction")
    gravity_load: jax.Array = spec(AXES, "any", unit="N", doc="constant load share")
    force_limit: jax.Array = spec(AXES, "pos", unit="N", doc="actuator saturation level")
    quantum: jax.Array = spec((), "nonneg", unit="m", doc="position sensor resolution (0 = none)")
    pos_noise: jax.Array = spec((), "nonneg", unit="m", doc="std of additive position noise")
    dynamics: "AxisDynamics | None" = None  # real-axis terms (compliance, lag); None: rigid

    @property
    def load_mass(self):
        """[kg] (n,) load side of a two-inertia axis (0: rigid; zeros when not given)."""
        return _dynamics_field(self, "load_mass")

    @property
    def coupling_stiffness(self):
        """[N/m] (n,) transmission stiffness between motor and load."""
        return _dynamics_field(self, "coupling_stiffness")

    @property
    def coupling_damping(self):
        """[N s/m] (n,) transmission damping between motor and load."""
        return _dynamics_field(self, "coupling_damping")

    @property
    def actuator_bandwidth(self):
        """[rad/s] (n,) first-order actuator lag (0: the force is applied as commanded)."""
        return _dynamics_field(self, "actuator_bandwidth")

    @property
    def compliant(self) -> bool:
        """Whether the axes carry a load side (two-inertia states; static)."""
        return self.dynamics is not None and self.dynamics.load_mass is not None

    @property
    def lagging(self) -> bool:
        """Whether the axes carry an actuator-lag state (static)."""
        return self.dynamics is not None and self.dynamics.actuator_bandwidth is not None

    def replace(self, **fields) -> "Plant":
        """A copy with ``fields`` changed (also the real-axis fields `DYNAMICS_FIELDS`; a
        value of None removes that term); scalars broadcast to the plant's n axes."""
        dyn = {k: fields.pop(k) for k in DYNAMICS_FIELDS if k in fields}
        out = Record.replace(self, **fields) if fields else self
        if dyn:
            out = dataclasses.replace(out, dynamics=_with_dynamics(out.dynamics, dyn, out.n))
        return out

    @classmethod
    def create(cls, *, mass, force_limit, **fields) -> "Plant":
        """A plant of n axes, n the length of ``mass`` [kg]; scalar fields broadcast to n.

        Omitted fields: ``mass_nominal = mass`` (the controller knows the masses), or
        ``mass + load_mass`` for a two-inertia axis (the moving mass below the resonance), no
        friction, gravity load or sensor noise, ``quantum = 0`` (an ideal position sensor),
        ``v_s = 1e-5`` m/s. A field that is not a real number, or an array whose length is
        not n, is a `ValueError` naming it.

        Example:
            >>> fsmc.Plant.create(mass=[1.0, 2.0], force_limit=50.0).n
            2
        """
        specs = cls.specs()
        unknown = sorted(set(fields) - set(specs) - set(DYNAMICS_FIELDS))
        if unknown:
            raise ValueError(f"Plant has no field {unknown[0]!r}; fields are "
                             f"{sorted(set(specs) | set(DYNAMICS_FIELDS))}")
        dyn = {k: fields.pop(k) for k in DYNAMICS_FIELDS if k in fields}
        m = coerce(mass, None, "Plant.mass")
        if m.ndim == 0:
            m = m.reshape(1)
        if m.ndim != 1 or m.shape[0] < 1:
            raise ValueError(f"Plant.create mass must be a number or a 1-D array of n >= 1 axis "
                             f"masses, got shape {tuple(m.shape)}")
        n = int(m.shape[0])
        values = dict(mass_nominal=m, viscous=0.0, coulomb=0.0, v_s=1e-5, gravity_load=0.0,
                      quantum=0.0, pos_noise=0.0)
        values.update(fields, mass=m, force_limit=force_limit)
        out = {k: coerce(v, specs[k].shape, f"Plant.{k}", n) for k, v in values.items()}
        for k, v in out.items():
            if specs[k].per_axis and tuple(v.shape) != (n,):
                raise ValueError(f"Plant.{k} has shape {tuple(v.shape)} but mass has n = {n} "
                                 f"axes; give a number or ({n},) values")
        dynamics = _with_dynamics(None, dyn, n)
        if "mass_nominal" not in fields and dynamics is not None and \
                dynamics.load_mass is not None:
            # (a negative or NaN load mass is refused by its own name, before any run)
            load = jnp.broadcast_to(dynamics.load_mass, (n,))
            out["mass_nominal"] = jnp.where(load >= 0, out["mass"] + load, out["mass"])
        return cls(**out, dynamics=dynamics)


def paper_plant(
    *,
    lead: float = LEAD,
    Ku: float = KU,
    torque_constant: float = TORQUE_CONSTANT,
    load_shares: tuple[float, float, float] = (1.0, 1.1, 0.9),
    current_limit: float = 1.5,
    platform_mass: float = 0.5,
) -> Plant:
    """The default plant of the paper's manipulator, with the reading choices of docs/model.md.

    A shaft quantity maps to the leg through ``r = 2*pi/lead`` [rad/m]: inertia ``J*r^2``,
    torque ``tau*r``. Defaults give ``mass ~ (1579, 1737, 1421) kg`` and ``force_limit ~ 318.6 N``.

    Example:
        >>> plant = fsmc.paper_plant()
        >>> float(plant.mass_nominal[0])  # Ku * r^2
        1579.1...
    """
    r = 2.0 * math.pi / lead
    m_nom = Ku * r**2
    fields = dict(
        mass=[m_nom * s for s in load_shares],
        mass_nominal=m_nom,
        viscous=1e-6 * r**2,
        coulomb=0.5e-3 * r,
        v_s=1e-5,
        gravity_load=platform_mass * 9.81 / len(load_shares),
        force_limit=torque_constant * r * current_limit,
        quantum=10e-9,
        pos_noise=0.0,
    )
    specs = Plant.specs()
    return Plant(**{k: coerce(v, specs[k].shape, f"paper_plant {k}", len(load_shares))
                    for k, v in fields.items()})


# --- Elementwise kernels (one leg, any batch shape) ----------------------------------------


def friction(viscous, coulomb, v_s, qd):
    """Viscous plus tanh-smoothed Coulomb friction [N] at velocity ``qd`` [m/s]."""
    return viscous * qd + coulomb * jnp.tanh(qd / v_s)


def modelled_load(gravity_load, viscous, coulomb, v_s, qd):
    """The loads the controller's model knows [N]: gravity share plus friction at ``qd``."""
    return gravity_load + viscous * qd + coulomb * jnp.tanh(qd / v_s)


def acceleration(mass, friction_force, force, load):
    """qdd [m/s^2] of eq. 1: applied force minus friction and the other loads, over the mass."""
    return (force - friction_force - load) / mass


def leg_acceleration(plant: Plant, q, qd, force, f_dis, f_env: Callable | None = None):
    """qdd (n,) [m/s^2] of the true dynamics of all axes (eq. 1); ``f_env(q, qd)`` the contact."""
    load = plant.gravity_load + f_dis
    if f_env is not None:
        load = load + f_env(q, qd)
    return acceleration(plant.mass, friction(plant.viscous, plant.coulomb, plant.v_s, qd), force, load)
