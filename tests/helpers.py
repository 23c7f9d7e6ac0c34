"""Shared builders for the tests: an exact plant and simple scenarios."""

import jax.numpy as jnp
import numpy as np

import fsmc


def exact_plant(**overrides):
    """The paper plant with the model the controller assumes: equal nominal and true mass,
    no friction, no gravity load, no quantisation, a limit far above any force used."""
    p = fsmc.paper_plant()
    fields = dict(mass=p.mass_nominal, viscous=0.0, coulomb=0.0, gravity_load=0.0,
                  quantum=0.0, force_limit=1e9)
    fields.update(overrides)
    return p.replace(**fields)


def hold_scenario(n, dt=1e-4, q0=(0.0, 0.0, 0.0), f_dis=None, **kw):
    """Reference at rest at zero; optional disturbance array (n, 3)."""
    z = np.zeros((n, 3))
    return fsmc.Scenario.from_arrays(dt, z, z, z, z if f_dis is None else f_dis,
                                     q0=jnp.asarray(q0), qd0=jnp.zeros(3), **kw)
