"""Shared builders for the tests: an exact plant, simple scenarios, a two-device run, a tuner's
checkpoint state."""

import json
import os
import subprocess
import sys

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


def host_devices_flags(count: int) -> str:
    """``XLA_FLAGS`` for ``count`` CPU host devices, keeping any flags already set."""
    return " ".join(filter(None, [os.environ.get("XLA_FLAGS"),
                                  f"--xla_force_host_platform_device_count={count}"]))


def run_on_two_host_devices(script: str, timeout: float = 300) -> dict:
    """Run ``script`` in a fresh interpreter with two CPU host devices; the JSON object on its
    last stdout line."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=host_devices_flags(2))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def checkpoint_state(entries=3, seed=0):
    """(log, simulations) shaped as fsmc.tune records them: member values, a gradient
    entry of two arrays, paired values."""
    rng = np.random.default_rng(seed)
    shapes = [((8, 2),), ((1, 2), (1, 2, 4)), ((4,),)]
    log = [tuple(rng.normal(size=sh) for sh in shapes[i % 3]) for i in range(entries)]
    return log, 10
