"""The closed loop's one sample, written once: ``prepare``, ``inputs``, ``init``, ``step``.

`Loop(controller, n_sub, dis_hold)` binds the static choices (estimator, reaching law,
saturation, sensors, function map) to their strategies once; its pure functions then are

- ``prepare(plant, gains, scenario, key, environment) -> Prepared``: everything constant over
  a run, derived once before the time loop (``exp(-g dt)``, the observer gains, the reaching
  law's constants, the held disturbance draws of every key);
- ``inputs(scenario) -> Inputs``: the per-sample signals, mapped to function space once;
- ``init(prepared, scenario) -> State`` and ``step(prepared, state, inputs_k) -> (State,
  Sample)``: at sample k

  1. read the measured interaction force and update the force loop's theta (eq. 13),
  2. form the sliding variable (eq. 3 / 13), the reaching law (eq. 7) and eq. 6,
  3. estimate the equivalent control (eq. 8, or a DOB in function or leg coordinates),
  4. map back to axis forces and saturate them (eq. 8's sat),
  5. update the estimator, integrate the axes over the sample (the axis strategy of
     `fsmc.model.axes`: RK4, ZOH) and measure k + 1.

Every loop quantity is a lane tuple (`fsmc.model.lanes`): one array per axis or coordinate
(n of them, n read from the plant), of whatever batch shape the inputs broadcast to. Each
record may carry leading batch axes before its per-axis axis (gains (B, 1, n), plants
(1, E, n), keys (1, E), ...): a single run has
scalars, a sweep (B, K) arrays. The divergence freeze and the metric sums live in the driver
(`fsmc.rollout.driver`), not here.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from fsmc._pytree import RULES
from fsmc.model import axes as axesmod
from fsmc.model import environment as envmod
from fsmc.model import plant as plantmod
from fsmc.model import sensor
from fsmc.model.controller import Controller
from fsmc.model.environment import Environment
from fsmc.model.estimators import ESTIMATORS, Law, Measured, low_pass
from fsmc.model.gains import Gains
from fsmc.model.plant import AxisDynamics, Plant
from fsmc.model.scenario import Scenario
from fsmc.model.smc import REACHING, SATURATION, desired_acceleration, sliding_variable
from fsmc.model.lanes import Lanes, any_of, each, split, total, zeros

DIVERGENCE_LIMIT = 1.0  # m; an axis beyond this has left any physical stroke


class Prepared(NamedTuple):
    """The constants of a run (lanes, each entry of its record's batch shape)."""

    dt: jax.Array  # () s
    plant: dict  # field -> lane tuple (per-axis fields) or array (scalar fields)
    gains: dict  # field -> lane tuple per coordinate
    reach: tuple  # the reaching law's constants (lanes)
    est: Any  # the estimator's constants (`fsmc.model.estimators.Filter` or ())
    a_v: Lanes  # velocity filter poles exp(-g_v dt), per axis
    env: dict | None  # position, stiffness, damping lanes
    held: jax.Array  # (n_blocks, n, *key_batch) N: dis_std * the held normal draws
    sensor_key: jax.Array  # key batch of the position-noise stream
    invalid: jax.Array  # (*batch) bool: a value breaks its rule (flagged under tracing)
    shape: tuple  # the full batch shape (static)


class State(NamedTuple):
    """Loop state carried from sample to sample (lanes of the full batch shape)."""

    q: Lanes  # m, true axis positions
    qd: Lanes  # m/s, true axis velocities
    q_meas: Lanes  # m, measured positions at this sample
    qd_meas: Lanes  # m/s, filtered velocities at this sample
    est: Any  # the estimator's state (a pytree of lanes)
    theta: Lanes | None  # force-loop integral of eq. 13 (None without interaction)
    z_load: Lanes | None  # the observer's filtered load model (None without the observer)
    extra: tuple = ()  # the axis states beyond (q, qd) (`RealAxis.extra`), lane tuples each
    fifo: tuple = ()  # the d commands of a computation delay, oldest first (lane tuples)


class Inputs(NamedTuple):
    """Signals of one sample (scanned over; lanes of (N,) arrays before the scan)."""

    k: jax.Array  # int32 sample index
    q_ref: Lanes  # m
    phi_ref: Lanes  # function-space references (position, velocity, acceleration)
    phid_ref: Lanes
    phidd_ref: Lanes
    f_dis: Lanes  # N, deterministic disturbance per axis
    f_ref: Lanes  # N, function-space force reference
    hand: Any = None  # (x_h, x_h') of the operator's hand, m and m/s (None: no operator)
    f_ext: Any = None  # N per axis, measured external forces (lanes; None: none)
    stiffness_scale: Any = None  # per axis, the environment's stiffness factor (lanes; None: 1)


class Sample(NamedTuple):
    """What one step reports (lanes): the state at sample k and what it caused."""

    q: Lanes
    qd: Lanes
    q_meas: Lanes
    qd_meas: Lanes
    force: Lanes  # N, the (saturated) axis force command in force (after the delay)
    sigma: Lanes
    d_hat: Lanes  # N per axis, the estimator's disturbance estimate (zeros without one)
    f_env: Lanes  # N, true contact force per axis
    q_motor: Lanes  # m, motor-side positions (= q for a rigid axis)


def _legs(x, dtype) -> Lanes:
    return split(jnp.asarray(x, dtype))


def _batch(x, per_axis: bool) -> tuple:
    shape = jnp.shape(x)
    return shape[:-1] if per_axis else shape


def _key_batch(key):
    if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key
    return jax.random.wrap_key_data(key)


def _per_key(fn, keys):
    """``fn(key)`` for every key of a key array of any batch shape: (*kb, ...)."""
    flat = keys.reshape(-1)
    out = jax.vmap(fn)(flat)
    return out.reshape(keys.shape + out.shape[1:])


def _violations(record) -> list:
    """Per-field booleans (of the field's batch shape) where a value breaks its rule."""
    bad = []
    for name, sp in type(record).specs().items():
        x = getattr(record, name)
        if x is None:  # an absent optional term
            continue
        ok = jnp.isfinite(x) & RULES[sp.rule][0](x)
        if sp.shape is None:  # (N, n) signals: unbatched
            ok = jnp.all(ok)
        elif sp.shape:  # reduce the per-sample axes, keep the batch axes
            ok = jnp.all(ok, axis=tuple(range(-len(sp.shape), 0)))
        bad.append(~ok)
    return bad


@dataclasses.dataclass(frozen=True)
class Loop:
    """The closed loop of one static configuration (hashable)."""

    controller: Controller
    n_sub: int = 1
    dis_hold: int = 1
    env_mode: str | None = None  # the environment's static contact mode (None: no contact)
    env_width: float = 0.0
    operator_axis: int | None = None  # the axis the operator's hand holds (None: no operator)

    @classmethod
    def of(cls, controller: Controller, scenario: Scenario, environment=None) -> "Loop":
        """The loop of ``controller`` for ``scenario``'s substeps and hold, and the
        environment's contact mode."""
        if environment is None:
            return cls(controller, scenario.n_sub, scenario.dis_hold)
        op = environment.operator
        return cls(controller, scenario.n_sub, scenario.dis_hold, environment.mode,
                   float(environment.width), None if op is None else int(op.axis))

    @staticmethod
    def axis_of(p: Prepared):
        """The axis strategy of the run (one for every axis of the machine; static, from
        which of the plant's real-axis terms are present)."""
        return axesmod.for_plant(p.plant)

    def _sensed(self, p: Prepared, q: Lanes, qd: Lanes, extra: tuple) -> tuple[Lanes, Lanes]:
        """The positions and velocities the sensor sees: the motor side of a compliant axis
        with ``sensor_location="motor"``, else the task output."""
        axis = self.axis_of(p)
        if getattr(axis, "compliant", False) and self.controller.sensor_location == "motor":
            return extra[0], extra[1]
        return q, qd

    @property
    def estimator(self):
        return ESTIMATORS[self.controller.estimator]

    @property
    def observer(self) -> bool:
        return self.controller.force_sensor == "observer"

    @property
    def interaction(self) -> bool:
        """Whether the interaction terms of eq. 13 can be non-zero (else they are left out)."""
        return self.env_mode is not None or self.observer or self.controller.has_force_role

    def roles(self, n: int) -> tuple[str, ...]:
        return self.controller.roles_for(n)

    # --- before the loop --------------------------------------------------------------------

    def prepare(self, plant: Plant, gains: Gains, scenario: Scenario, key,
                environment: Environment | None) -> Prepared:
        dtype = jnp.result_type(float)
        cast = lambda rec: jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), rec)
        plant, gains, scenario = cast(plant), cast(gains), cast(scenario)
        n = int(jnp.shape(plant.mass)[-1])
        environment = None if environment is None else cast(environment.for_axes(n))
        keys = _key_batch(key)
        dt = scenario.dt

        pl = {f: (_legs(getattr(plant, f), dtype) if s.per_axis else getattr(plant, f))
              for f, s in Plant.specs().items()}
        dyn = plant.dynamics
        dyn_fields = [] if dyn is None else [f for f in AxisDynamics.specs()
                                             if getattr(dyn, f) is not None]
        pl.update({f: _legs(getattr(dyn, f), dtype) for f in dyn_fields})
        gn = {f: _legs(getattr(gains, f), dtype) for f in Gains.specs()}
        shapes = [_batch(getattr(plant, f), s.per_axis) for f, s in Plant.specs().items()]
        shapes += [_batch(getattr(dyn, f), True) for f in dyn_fields]
        shapes += [_batch(getattr(gains, f), True) for f in Gains.specs()]
        shapes.append(keys.shape)
        env = None
        if environment is not None:
            env = {f: _legs(getattr(environment, f), dtype) for f in Environment.specs()}
            shapes += [_batch(getattr(environment, f), True) for f in Environment.specs()]
            op = environment.operator
            if op is not None:
                env["hand_stiffness"] = jnp.asarray(op.stiffness, dtype)
                env["hand_damping"] = jnp.asarray(op.damping, dtype)
                shapes += [jnp.shape(op.stiffness), jnp.shape(op.damping)]
        shape = tuple(np.broadcast_shapes(*shapes))

        ctrl = self.controller
        reach = REACHING[ctrl.reaching].constants(gn, ctrl.smoothing)
        est = self.estimator.constants(gn["g"], dt, ctrl.dob_discretisation)
        a_v = each(lambda g: sensor.velocity_pole(g, dt), gn["g_v"])

        # The held white noise and the position-noise stream of every key (`simulate`'s
        # draws: split the key, normals of shape (n_blocks, n) from the first half).
        n_blocks = -(-scenario.n_steps // self.dis_hold)
        split_keys = _per_key(jax.random.split, keys)  # (*kb, 2)
        dis_keys, sensor_keys = split_keys[..., 0], split_keys[..., 1]
        noise = _per_key(lambda k: jax.random.normal(k, (n_blocks, n), dtype), dis_keys)
        noise = jnp.moveaxis(noise, (-2, -1), (0, 1))  # (n_blocks, n, *kb)
        mix = scenario.dis_mix
        held = scenario.dis_std * jnp.stack(
            [functools.reduce(lambda a, b: a + b, [mix[i, j] * noise[:, j] for j in range(n)])
             for i in range(n)], axis=1)

        bad = _violations(plant) + _violations(gains) + _violations(scenario)
        if scenario.stiffness_scale is not None:  # a factor >= 0 at every sample
            sk = scenario.stiffness_scale
            bad.append(jnp.any(~(jnp.isfinite(sk) & (sk >= 0))))
        if dyn is not None:
            bad += _violations(dyn)
            if dyn.load_mass is not None:  # a load side needs a coupling to the motor
                bad.append(jnp.any((dyn.load_mass > 0) & ~(dyn.coupling_stiffness > 0), axis=-1))
        if environment is not None:
            bad += _violations(environment)
            if environment.operator is not None:
                bad += _violations(environment.operator)
        invalid = jnp.zeros(shape, bool)
        for b in bad:
            invalid = invalid | jnp.broadcast_to(b, shape)
        return Prepared(dt, pl, gn, reach, est, a_v, env, held, sensor_keys, invalid, shape)

    def inputs(self, scenario: Scenario) -> Inputs:
        dtype = jnp.result_type(float)
        fm = self.controller.function_map
        q, qd, qdd = (_legs(getattr(scenario, n), dtype) for n in ("q_ref", "qd_ref", "qdd_ref"))
        hand = None
        if self.operator_axis is not None:
            if scenario.hand_path is None:  # the hand holds the master where it starts
                x0 = jnp.asarray(scenario.q0, dtype)[..., self.operator_axis]
                hand = (jnp.full((scenario.n_steps,), x0, dtype),
                        jnp.zeros((scenario.n_steps,), dtype))
            else:
                hand = (jnp.asarray(scenario.hand_path, dtype),
                        jnp.asarray(scenario.hand_velocity, dtype))
        return Inputs(
            k=jnp.arange(scenario.n_steps, dtype=jnp.int32), q_ref=q, phi_ref=fm.phi(q),
            phid_ref=fm.velocity(q, qd), phidd_ref=fm.acceleration(q, qd, qdd),
            f_dis=_legs(scenario.f_dis, dtype), f_ref=_legs(scenario.f_ref, dtype), hand=hand,
            f_ext=None if scenario.f_ext is None else _legs(scenario.f_ext, dtype),
            stiffness_scale=(None if scenario.stiffness_scale is None or self.env_mode is None else
                             _legs(scenario.stiffness_scale, dtype)))

    def _measure(self, p: Prepared, k, q: Lanes, extra: Lanes | None = None) -> Lanes:
        """q_meas (lane tuple) of positions q at sample k: noise (when pos_noise > 0, and the
        ``extra`` noise if given), quantiser."""
        pos_noise, quantum = p.plant["pos_noise"], p.plant["quantum"]
        dtype, n = q[0].dtype, len(q)

        def draw():
            w = _per_key(lambda kk: jax.random.normal(jax.random.fold_in(kk, k), (n,), dtype),
                         p.sensor_key)  # (*kb, n)
            return tuple(pos_noise * w[..., i] for i in range(n))

        noise = jax.lax.cond(jnp.any(pos_noise > 0), draw,
                             lambda: zeros(n, p.sensor_key.shape, dtype))
        if extra is not None:
            noise = each(lambda a, b: a + b, noise, extra)
        return each(lambda x, n: sensor.quantise(x + n, quantum), q, noise)

    def init(self, p: Prepared, scenario: Scenario) -> State:
        """State at sample 0: measured q_0, qd_meas_0 = qd_0, F_prev = 0, d_hat_0 = 0."""
        dtype = jnp.result_type(float)
        full = lambda t: tuple(jnp.broadcast_to(x, p.shape) for x in t)
        q0, qd0 = full(_legs(scenario.q0, dtype)), full(_legs(scenario.qd0, dtype))
        n = len(q0)
        axis = self.axis_of(p)
        states = [axis.split(axis.init(a, b)) for a, b in zip(q0, qd0)]
        extra = tuple(tuple(full(tuple(st[1][j] for st in states)))
                      for j in range(len(states[0][1])))
        if self.controller.ideal_sensor:
            q_meas = q0
        else:
            q_meas = full(self._measure(p, jnp.int32(0), q0))
        m = self._measured(p, q_meas, qd0)
        est = self.estimator.init(p.est, m)
        none = zeros(n, p.shape, dtype)
        theta = none if self.interaction else None
        z_load = none if self.observer else None
        fifo = tuple(zeros(n, p.shape, dtype) for _ in range(self.controller.delay))
        return State(q0, qd0, q_meas, qd0, est, theta, z_load, extra, fifo)

    def _measured(self, p: Prepared, q_m: Lanes, qd_m: Lanes) -> Measured:
        fm = self.controller.function_map
        curv = None if fm.is_linear else fm.curvature(q_m, qd_m)
        return Measured(q_m, qd_m, fm.velocity(q_m, qd_m), curv, p.plant["mass_nominal"], fm)

    # --- one sample -------------------------------------------------------------------------

    def step(self, p: Prepared, s: State, x: Inputs, sensor_noise: Lanes | None = None,
             force_input: Lanes | None = None,
             force_external: Lanes | None = None) -> tuple[State, Sample]:
        """One sample. ``sensor_noise`` (optional, m per leg) adds to the measurement that ends
        the sample, before the quantiser (an input of the linearisation). ``force_input``
        (optional, N per axis) adds to the force in force at the plant input, unknown to the
        controller (the linearisation's input at the loop's input break point).
        ``force_external`` (optional, N per axis, the contact force's sign) is an external
        force held over the sample that the force sensor measures (the linearisation's
        terminals of a bilateral pair: the operator's and the environment's force)."""
        ctrl, est = self.controller, self.estimator
        fm = ctrl.function_map
        P, G, dt = p.plant, p.gains, p.dt
        m = self._measured(p, s.q_meas, s.qd_meas)
        d = est.estimate(p.est, s.est, m)

        # Interaction: true contact force (eq. 2) and the controller's measurement of it.
        none = tuple(jnp.zeros_like(v) for v in s.q)
        f_true = none
        stiffness = None if p.env is None else self._stiffness(p.env, x.stiffness_scale)
        if p.env is not None:
            E = p.env
            f_true = each(self._contact, E["position"], stiffness, E["damping"], s.q, s.qd)
            if self.operator_axis is not None:
                i = self.operator_axis
                f_hand = envmod.hand_force(E["hand_stiffness"], E["hand_damping"], x.hand[0],
                                           x.hand[1], s.q[i], s.qd[i])
                f_true = f_true[:i] + (f_true[i] + f_hand,) + f_true[i + 1:]
        if force_external is None:
            force_external = x.f_ext
        if force_external is not None:
            f_true = each(lambda a, b: a + b, f_true, force_external)
        roles = self.roles(len(s.q))
        theta = f_phi = None
        if s.theta is not None:
            if self.observer:
                # the DOB estimate minus the modelled loads passed through the DOB's own
                # filter (so that the filter's lag on friction is not read as force)
                f_meas = est.to_legs(m, each(lambda a, b: a - b, d.own, s.z_load))
            else:
                f_meas = f_true
            # eq. 13: the interaction force is zero without contact, and theta integrates the
            # force error only in contact
            # (a force coordinate's loop runs at every sample)
            in_contact = total(f_meas) > ctrl.contact_threshold
            gate = tuple(None if r == "force" else in_contact for r in roles)
            f_phi = each(lambda f, g: f if g is None else jnp.where(g, f, 0.0),
                         fm.to_function(m.q, f_meas), gate)
            theta = each(lambda th, kf, fr, fp, g: (th + dt * kf * (fr - fp) if g is None else
                                                    jnp.where(g, th + dt * kf * (fr - fp), 0.0)),
                         s.theta, G["K_f"], x.f_ref, f_phi, gate)

        # Sliding variable, reaching law, desired function acceleration (eqs. 3, 6, 7, 13).
        # A force coordinate has no position term: its C is zero in eq. 3 and in eq. 6.
        ed = each(lambda a, b: a - b, m.phid, x.phid_ref)
        e = each(lambda a, b: a - b, fm.phi(m.q), x.phi_ref)
        C = tuple(jnp.zeros_like(c) if r == "force" else c for c, r in zip(G["C"], roles))
        if theta is None:
            sigma = each(sliding_variable, C, G["Q"], e, ed)
        else:
            sigma = each(sliding_variable, C, G["Q"], e, ed, theta, G["Gamma"], f_phi)
        law_fn = REACHING[ctrl.reaching].psi
        psi = each(law_fn, *p.reach, sigma)
        phidd_des = each(desired_acceleration, C, G["Q"], x.phidd_ref, ed, psi)
        law = Law(sigma, psi, phidd_des, G["Q"], dt, x.k == 0)

        # Equivalent control (eq. 4) -> function-space control u, back to the legs, limit.
        u = est.control(p.est, s.est, m, law, d)
        if m.curv is not None:
            u = each(lambda a, c: a - c, u, m.curv)
        sat = SATURATION[ctrl.saturation]
        command = each(lambda mn, v, lim: sat(mn * v, lim), P["mass_nominal"],
                       fm.to_robot(m.q, u), P["force_limit"])
        # A computation delay of d samples: the command computed now is in force from sample
        # k + d; the one in force now was computed at k - d (zeros before). The estimators
        # use the command in force (the controller knows its own history).
        if s.fifo:
            force, fifo = s.fifo[0], s.fifo[1:] + (command,)
        else:
            force, fifo = command, ()
        new_est = est.update(p.est, s.est, m, law, force)
        z_load = s.z_load
        if self.observer:
            load = each(lambda gr, vi, co, v: plantmod.modelled_load(gr, vi, co, P["v_s"], v),
                        P["gravity_load"], P["viscous"], P["coulomb"], m.qd)
            z_load = low_pass(p.est, s.z_load, est.to_own_units(m, load))

        # The axes over one sample, then the measurement of sample k + 1.
        held = p.held[x.k // self.dis_hold]
        f_dis = tuple(x.f_dis[i] + held[i] for i in range(len(x.f_dis)))
        applied = force if force_input is None else each(lambda a, b: a + b, force, force_input)
        if force_external is not None:  # held over the sample, like the disturbance
            f_dis = each(lambda a, b: a + b, f_dis, force_external)
        q, qd, extra = self._integrate(p, s, applied, f_dis, x.hand, stiffness)
        q_s, qd_s = self._sensed(p, q, qd, extra)
        if ctrl.ideal_sensor:
            q_meas, qd_meas = q_s, qd_s
        else:
            q_meas = self._measure(p, x.k + 1, q_s, sensor_noise)
            qd_meas = each(lambda a, vp, qm, qp: sensor.filter_velocity(a, vp, qm, qp, dt),
                           p.a_v, m.qd, q_meas, m.q)

        new = State(q, qd, q_meas, qd_meas, new_est, theta, z_load, extra, fifo)
        sample = Sample(q=s.q, qd=s.qd, q_meas=m.q, qd_meas=m.qd, force=force, sigma=sigma,
                        d_hat=none if d is None else d.legs, f_env=f_true,
                        q_motor=s.extra[0] if self._compliant(p) else s.q)
        return new, sample

    def _compliant(self, p: Prepared) -> bool:
        return getattr(self.axis_of(p), "compliant", False)

    def _contact(self, position, stiffness, damping, q, qd):
        return envmod.contact(self.env_mode, self.env_width, position, stiffness, damping, q, qd)

    @staticmethod
    def _stiffness(E: dict, scale) -> Lanes:
        """The environment's stiffness per axis this sample (times the scenario's factor)."""
        if scale is None:
            return E["stiffness"]
        return each(lambda k, c: k * c, E["stiffness"], scale)

    def _integrate(self, p: Prepared, s: State, force: Lanes, f_dis: Lanes, hand=None,
                   stiffness: Lanes | None = None):
        """One sample of every axis (RK4); ``stiffness``: the environment's this sample."""
        h, axis = p.dt / self.n_sub, self.axis_of(p)

        def one(i):
            contact = None
            if p.env is not None:
                E = p.env
                contact = functools.partial(self._contact, E["position"][i], stiffness[i],
                                            E["damping"][i])
                if i == self.operator_axis:  # the hand's spring-damper, its path held
                    surface = contact

                    def contact(q, qd, surface=surface):
                        return surface(q, qd) + envmod.hand_force(
                            E["hand_stiffness"], E["hand_damping"], hand[0], hand[1], q, qd)
            params = axesmod.axis_params(axis, p.plant, i)
            if axis is axesmod.RIGID:
                state = axis.init(s.q[i], s.qd[i])
                return axis.output(axis.integrate(params, state, force[i], f_dis[i], contact,
                                                  h, self.n_sub)), ()
            state = axis.join((s.q[i], s.qd[i]), tuple(e[i] for e in s.extra))
            return axis.split(axis.integrate(params, state, force[i], f_dis[i], contact, h,
                                             self.n_sub))

        outs = [one(i) for i in range(len(force))]
        q = tuple(o[0][0] for o in outs)
        qd = tuple(o[0][1] for o in outs)
        extra = tuple(tuple(o[1][j] for o in outs) for j in range(len(outs[0][1])))
        return q, qd, extra

    def diverging(self, new: State) -> jax.Array:
        """Per configuration: a state left the finite region or |q| > `DIVERGENCE_LIMIT`."""
        bad = [~(jnp.isfinite(q) & jnp.isfinite(v)) | (jnp.abs(q) > DIVERGENCE_LIMIT)
               for q, v in zip(new.q, new.qd)]
        bad += [~jnp.isfinite(x) for e in new.extra for x in e]
        return any_of(bad)
