"""`simulate`: the closed loop over a scenario, every sample kept as a `Trajectory`.

The loop is the one of `fsmc.rollout.step` (the same `Loop.step` that `evaluate`, `sweep`
and `tune` drive), scanned by `fsmc.rollout.driver.rollout`; here each sample's rows are
stacked into (N, n) arrays (n axes).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from fsmc._pytree import Record, record, spec
from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.gains import Gains
from fsmc.model.plant import Plant
from fsmc.model.scenario import Scenario
from fsmc.model.lanes import join
from fsmc.rollout.driver import rollout
from fsmc.rollout.step import DIVERGENCE_LIMIT, Loop  # noqa: F401  (re-exported)
from fsmc.rollout.validate import check_inputs

TRAJECTORY_WARN_BYTES = 2**30  # a trajectory above this many bytes warns (use `evaluate`)


@record
class Trajectory(Record):
    """A simulated run of a machine with n axes: each field (N, n) except ``t`` (N,) and the
    flags ().

    ``phi = J @ q`` (``Phi(q)``) is of the true state; ``d_hat`` is the DOB's disturbance
    estimate in newtons per axis (zeros without a DOB); ``f_env`` the true contact force per
    axis.
    ``diverged``: the state left the finite region or |q| > 1 m (it is frozen from then on);
    ``invalid``: a value broke its rule (detectable only at run time under tracing; the run
    is frozen at its initial state).
    """

    t: jax.Array = spec(None, unit="s", doc="(N,) sample times")
    q: jax.Array = spec(None, unit="m", doc="(N, n) true axis positions")
    qd: jax.Array = spec(None, unit="m/s", doc="(N, n) true axis velocities")
    q_meas: jax.Array = spec(None, unit="m", doc="(N, n) measured positions")
    qd_meas: jax.Array = spec(None, unit="m/s", doc="(N, n) filtered velocities")
    q_ref: jax.Array = spec(None, unit="m", doc="(N, n) axis references")
    force: jax.Array = spec(None, unit="N", doc="(N, n) applied (saturated) axis forces")
    sigma: jax.Array = spec(None, doc="(N, n) sliding variables (function space)")
    d_hat: jax.Array = spec(None, unit="N", doc="(N, n) DOB estimate per axis")
    phi: jax.Array = spec(None, unit="m", doc="(N, n) function coordinates of the true state")
    phi_ref: jax.Array = spec(None, unit="m", doc="(N, n) their references")
    f_env: jax.Array = spec(None, unit="N", doc="(N, n) contact force per axis")
    q_motor: jax.Array = spec(None, unit="m", doc="(N, n) motor-side positions (= q when rigid)")
    diverged: jax.Array = spec((), doc="bool")
    invalid: jax.Array = spec((), doc="bool")


def trajectory_bytes(n_steps: int, dtype=None, *, n_axes: int) -> int:
    """Bytes of a `Trajectory` of ``n_steps`` samples (13 (N, n) signals and the times)."""
    itemsize = np.dtype(jnp.result_type(float) if dtype is None else dtype).itemsize
    return int(n_steps) * (13 * int(n_axes) + 1) * itemsize


def run_trajectory(plant, gains, scenario, key, environment, controller) -> Trajectory:
    """Unchecked, untransformed core of `simulate` (single run; vmap it to batch)."""
    loop = Loop.of(controller, scenario, environment)
    p = loop.prepare(plant, gains, scenario, key, environment)
    state0 = loop.init(p, scenario)
    xs = loop.inputs(scenario)
    fm = controller.function_map

    def observe(acc, s, x):
        return acc, dict(q=s.q, qd=s.qd, q_meas=s.q_meas, qd_meas=s.qd_meas, q_ref=x.q_ref,
                         force=s.force, sigma=s.sigma, d_hat=s.d_hat, phi=fm.phi(s.q),
                         phi_ref=x.phi_ref, f_env=s.f_env, q_motor=s.q_motor)

    _, diverged, _, rows = rollout(loop, p, state0, xs, observe, ())
    t = xs.k.astype(p.dt.dtype) * p.dt
    return Trajectory(t=t, **{k: join(v) for k, v in rows.items()}, diverged=diverged,
                      invalid=p.invalid)


_simulate = jax.jit(run_trajectory, static_argnames=("controller",))


def simulate(plant: Plant, gains: Gains, scenario: Scenario, *,
             controller: Controller = Controller(), key: jax.Array | None = None,
             environment: Environment | None = None, operator=None) -> Trajectory:
    """Simulate the closed loop over ``scenario``; pure and jit/vmap-compatible.

    ``key`` draws the scenario's random disturbance and sensor noise (default
    ``jax.random.key(0)``). Inputs are checked before anything compiles (`ValueError`
    naming the field and the value). A trajectory keeps 13 signals of every sample; for
    long horizons where only metrics are needed, `fsmc.evaluate` keeps running sums instead
    (a warning says so above `TRAJECTORY_WARN_BYTES`).

    Example:
        >>> traj = fsmc.simulate(fsmc.paper_plant(), fsmc.paper_gains(),
        ...                      fsmc.paper_scenario(horizon=1.0), key=jax.random.key(0))
        >>> fsmc.metrics.rms_error(traj)          # metres, function space

    ``operator``: a `fsmc.Operator`, the hand that holds the master of a bilateral pair along
    the scenario's hand path (it joins ``environment``, `fsmc.Environment.combine`).
    """
    environment = Environment.combine(environment, operator, getattr(plant, "n", None) or 0)
    check_inputs(plant, gains, scenario, controller, environment, key)
    size = trajectory_bytes(scenario.n_steps, n_axes=plant.n)
    if size > TRAJECTORY_WARN_BYTES:
        warnings.warn(
            f"simulate: a trajectory of {scenario.n_steps} samples takes about "
            f"{size / 2**30:.1f} GiB; use fsmc.evaluate(..., metrics=...) for metrics only "
            "(running sums, no stored signals)", ResourceWarning, stacklevel=2)
    if key is None:
        key = jax.random.key(0)
    return _simulate(plant, gains, scenario, key, environment, controller)
