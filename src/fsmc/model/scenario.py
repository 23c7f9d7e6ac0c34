"""Scenarios: sample time, initial state and the signals of each sample.

A scenario of a machine with n axes holds references ``q_ref, qd_ref, qdd_ref`` per axis
((N, n), m, m/s, m/s^2), a deterministic disturbance ``f_dis`` ((N, n), N per axis), a
function-space force reference ``f_ref`` ((N, n), N) and, optionally, band-limited white
noise added to ``f_dis``: Gaussian
samples of std ``dis_std`` [N] held for ``dis_hold`` samples, drawn from the key given to
`fsmc.simulate` (so one scenario serves a whole ensemble of disturbance draws). The draws are
independent per axis unless ``dis_mix`` (n, n) mixes them (``f = dis_std * dis_mix @ n``):
`white_in_function_space` builds the mix of white noise given per function coordinate.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from fsmc._pytree import AXES, N, Record, coerce, record, spec, static
from fsmc.model.function_map import PAPER_MAP, FunctionMap


@record
class Scenario(Record):
    """What happens over one run (arrays; ``n_sub`` and ``dis_hold`` are static ints).

    Example:
        >>> sc = fsmc.paper_scenario(horizon=1.0)
        >>> sc.n_steps
        10000
    """

    dt: jax.Array = spec((), "pos", unit="s", doc="sample time")
    q_ref: jax.Array = spec(None, unit="m", doc="(N, n) axis position references")
    qd_ref: jax.Array = spec(None, unit="m/s", doc="(N, n)")
    qdd_ref: jax.Array = spec(None, unit="m/s^2", doc="(N, n)")
    f_dis: jax.Array = spec(None, unit="N", doc="(N, n) deterministic disturbance per axis")
    f_ref: jax.Array = spec(None, unit="N", doc="(N, n) function-space force reference (eq. 13)")
    q0: jax.Array = spec(AXES, unit="m", doc="initial axis positions")
    qd0: jax.Array = spec(AXES, unit="m/s", doc="initial axis velocities")
    dis_std: jax.Array = spec((), "nonneg", unit="N", doc="std of the held white-noise disturbance")
    dis_mix: jax.Array = spec((N, N), unit="-", doc="axis mixing of the held white noise: "
                              "f_noise = dis_std * dis_mix @ w, w standard normal per axis")
    n_sub: int = static(1, doc="RK4 substeps per sample")
    dis_hold: int = static(10, doc="samples each noise value is held")
    hand_path: jax.Array | None = None  # (N,) m, the operator's intended path (None: none)
    hand_velocity: jax.Array | None = None  # (N,) m/s, its velocity
    f_ext: jax.Array | None = None  # (N, n) N, measured external forces, held (None: none)
    # (N, n) -, the environment's stiffness per sample as a factor of Environment.stiffness,
    # held over the sample (None: constant, factor 1)
    stiffness_scale: jax.Array | None = None

    @property
    def n(self) -> int:
        """The number of axes (the width of the signals)."""
        return int(jnp.shape(self.q_ref)[-1])

    @property
    def n_steps(self) -> int:
        return self.q_ref.shape[-2]

    @property
    def horizon(self) -> float:
        return float(self.n_steps * self.dt)

    @classmethod
    def from_arrays(cls, dt, q_ref, qd_ref, qdd_ref, f_dis, *, n_sub: int = 1, q0=None,
                    qd0=None, f_ref=None, hand_path=None, hand_velocity=None,
                    f_ext=None, stiffness_scale=None) -> "Scenario":
        """A scenario from recorded or synthetic signals (no random disturbance).

        Signals are (N, n) arrays for a machine of n axes. ``q0``/``qd0`` default to the
        first reference sample; ``f_ref`` to zeros. ``hand_path`` (N,) [m]: the path the
        operator's hand (`fsmc.Operator`) pulls the master along, held over each sample;
        ``hand_velocity`` (N,) [m/s] its velocity (default: central differences of the path).
        ``f_ext`` (N, n) [N]: external forces on the axes that the force sensor measures
        (a recorded operator's force, a known load), held over each sample, in the contact
        force's sign (positive opposes positive q); default none. ``stiffness_scale`` (N, n)
        or (N,) [-]: the environment's stiffness at each sample as a factor of
        `fsmc.Environment`'s (`with_stiffness_scale`); default 1 throughout.
        """
        sig = {name: coerce(v, None, f"Scenario.{name}") for name, v in
               (("q_ref", q_ref), ("qd_ref", qd_ref), ("qdd_ref", qdd_ref), ("f_dis", f_dis))}
        q_ref = sig["q_ref"]
        f_ref = jnp.zeros_like(q_ref) if f_ref is None else coerce(f_ref, None, "Scenario.f_ref")
        first = q_ref.ndim == 2 and q_ref.shape[0] > 0
        q0 = q_ref[0] if (q0 is None and first) else q0
        qd0 = sig["qd_ref"][0] if (qd0 is None and first and sig["qd_ref"].ndim == 2
                                   and sig["qd_ref"].shape[0]) else qd0
        n = q_ref.shape[-1] if q_ref.ndim >= 1 else 1
        sc = cls(
            dt=coerce(dt, (), "Scenario.dt"), f_ref=f_ref, **sig,
            q0=coerce(q0 if q0 is not None else 0.0, AXES, "Scenario.q0", n),
            qd0=coerce(qd0 if qd0 is not None else 0.0, AXES, "Scenario.qd0", n),
            dis_std=coerce(0.0, ()), dis_mix=coerce(np.eye(n), None), n_sub=n_sub, dis_hold=1,
        )
        if f_ext is not None:
            fe = coerce(f_ext, None, "Scenario.f_ext")
            if tuple(jnp.shape(fe)) != tuple(jnp.shape(q_ref)):
                raise ValueError(f"Scenario.f_ext must have q_ref's shape {tuple(jnp.shape(q_ref))}"
                                 f", got {tuple(jnp.shape(fe))}")
            sc = dataclasses.replace(sc, f_ext=fe)
        if stiffness_scale is not None:
            sc = sc.with_stiffness_scale(stiffness_scale)
        if hand_path is None:
            if hand_velocity is not None:
                raise ValueError("Scenario.from_arrays: hand_velocity needs hand_path")
            return sc
        return sc.with_hand(hand_path, hand_velocity)

    def with_stiffness_scale(self, scale) -> "Scenario":
        """This scenario with the environment's stiffness varying over the run: ``scale``
        (N, n) [-] (or (N,) for every axis) multiplies `fsmc.Environment.stiffness` at each
        sample, held over the sample (inside its RK4 substeps), in the plant and in the force
        sensor alike. The environment keeps its position, damping and mode; a sweep or an
        ensemble over its stiffness scales the whole profile. ``None`` removes the profile.

        Example (a wall that turns 25 times stiffer at 0.5 s):
            >>> sc = fsmc.machines.bilateral.push(horizon=1.0).with_stiffness_step(0.5, 25.0)
        """
        if scale is None:
            return dataclasses.replace(self, stiffness_scale=None)
        a = coerce(scale, None, "Scenario.stiffness_scale")
        n_steps, n = self.n_steps, self.n
        if jnp.ndim(a) == 1 and jnp.shape(a)[0] == n_steps:
            a = jnp.broadcast_to(a[:, None], (n_steps, n))
        if tuple(jnp.shape(a)) != (n_steps, n):
            raise ValueError(f"Scenario.stiffness_scale must have shape ({n_steps}, {n}) or "
                             f"({n_steps},) (one factor per sample), got {tuple(jnp.shape(a))}")
        if not isinstance(a, jax.core.Tracer):
            x = np.asarray(a)
            bad = ~(np.isfinite(x) & (x >= 0))
            if bad.any():
                k, i = (int(v) for v in np.argwhere(bad)[0])
                raise ValueError(f"Scenario.stiffness_scale must be finite and >= 0; sample {k} "
                                 f"of axis {i} is {float(x[k, i])!r}")
        return dataclasses.replace(self, stiffness_scale=a)

    def with_stiffness_step(self, time, factor, *, axes=None) -> "Scenario":
        """This scenario with a step in the environment's stiffness: factor 1 before ``time``
        [s] and ``factor`` [-] from the first sample at or after it, on ``axes`` (indices;
        default every axis). A factor of 25 on a 2 kN/m wall makes it 50 kN/m from then on."""
        t = positive_number("with_stiffness_step time", time, allow_zero=True)
        f = positive_number("with_stiffness_step factor", factor, allow_zero=True)
        n = self.n
        chosen = range(n) if axes is None else axes
        try:
            chosen = sorted({int(i) for i in chosen})
        except (TypeError, ValueError):
            raise ValueError(f"with_stiffness_step axes must be axis indices, got {axes!r}") from None
        if not chosen or chosen[0] < 0 or chosen[-1] >= n:
            raise ValueError(f"with_stiffness_step axes must be indices in [0, {n - 1}], got {axes!r}")
        k0 = math.ceil(t / float(self.dt) - 1e-9)
        scale = np.ones((self.n_steps, n)) if self.stiffness_scale is None else np.array(
            self.stiffness_scale, dtype=float)
        scale[k0:, chosen] = scale[k0:, chosen] * float(f)
        return self.with_stiffness_scale(scale)

    def with_hand(self, hand_path, hand_velocity=None) -> "Scenario":
        """This scenario with the operator's hand path (N,) [m] and velocity (N,) [m/s]
        (default: central differences of the path, `numpy.gradient`, second order)."""
        path = coerce(hand_path, None, "Scenario.hand_path")
        n_steps = self.n_steps
        if jnp.ndim(path) != 1 or jnp.shape(path)[0] != n_steps:
            raise ValueError(f"Scenario.hand_path must have shape ({n_steps},) (one value per "
                             f"sample), got {tuple(jnp.shape(path))}")
        if hand_velocity is None:
            if isinstance(path, jax.core.Tracer) or isinstance(self.dt, jax.core.Tracer):
                vel = _central_differences(path, self.dt, jnp)
            else:  # on the host in float64, as numpy.gradient
                vel = _central_differences(np.asarray(path, dtype=float), float(self.dt), np)
            hand_velocity = jnp.asarray(vel, dtype=jnp.result_type(float))
        vel = coerce(hand_velocity, None, "Scenario.hand_velocity")
        if jnp.shape(vel) != jnp.shape(path):
            raise ValueError(f"Scenario.hand_velocity must have the hand path's shape "
                             f"({n_steps},), got {tuple(jnp.shape(vel))}")
        for name, v in (("hand_path", path), ("hand_velocity", vel)):
            if not isinstance(v, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(v))):
                bad = int(np.argmin(np.isfinite(np.asarray(v))))
                raise ValueError(f"Scenario.{name} must be finite; sample {bad} is "
                                 f"{float(np.asarray(v)[bad])!r}")
        return dataclasses.replace(self, hand_path=path, hand_velocity=vel)

    @classmethod
    def from_reference(cls, q_ref, dt, *, f_dis=None, f_ref=None, n_sub: int = 1, q0=None,
                       qd0=None) -> "Scenario":
        """A scenario from an axis position reference: an (N, n) array [m] (N >= 3), whose
        velocity and acceleration come from second-order finite differences
        (`numpy.gradient`), or a `fsmc.references.Reference` with its exact derivatives.
        ``f_dis`` defaults to zeros.

        Example:
            >>> sc = fsmc.Scenario.from_reference(fsmc.references.min_jerk(
            ...     0.3, 1e-4, start=0.0, end=2e-6, duration=0.2), 1e-4)
        """
        dt_v = positive_number("Scenario.from_reference dt", dt)
        exact = isinstance(q_ref, tuple) and hasattr(q_ref, "qdd")
        q = np.asarray(coerce(q_ref.q if exact else q_ref, None, "Scenario.from_reference q_ref"),
                       dtype=float)
        if q.ndim != 2 or q.shape[1] < 1 or q.shape[0] < 3:
            raise ValueError(f"Scenario.from_reference q_ref must have shape (N, n) with N >= 3, "
                             f"got {q.shape}")
        if exact:
            qd, qdd = np.asarray(q_ref.qd, dtype=float), np.asarray(q_ref.qdd, dtype=float)
        else:
            qd = np.gradient(q, dt_v, axis=0, edge_order=2)
            qdd = np.gradient(qd, dt_v, axis=0, edge_order=2)
        return cls.from_arrays(dt_v, q, qd, qdd, np.zeros_like(q) if f_dis is None else f_dis,
                               n_sub=n_sub, q0=q0, qd0=qd0, f_ref=f_ref)


def positive_number(name: str, v, *, allow_zero: bool = False) -> float:
    """``v`` as a float if it is a finite real number > 0 (>= 0 with ``allow_zero``), else a
    `ValueError` naming ``name`` and the value."""
    ok = isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) and math.isfinite(float(v))
    if not ok or not (float(v) >= 0 if allow_zero else float(v) > 0):
        words = "a finite number >= 0" if allow_zero else "a positive number"
        raise ValueError(f"{name} must be {words}, got {v!r}")
    return float(v)


def finite_number(name: str, v) -> float:
    """``v`` as a float if it is a finite real number, else a `ValueError` naming ``name``."""
    if not isinstance(v, numbers.Real) or isinstance(v, (bool, np.bool_)) or not math.isfinite(float(v)):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


MAX_SAMPLES = 10**8  # samples a scenario may hold: five (N, 3) signals take 12 GB in float64


def whole_samples(name: str, duration: float, dt: float, *, minimum: int = 1) -> int:
    """The number of samples ``duration / dt``, which must be a whole number >= ``minimum``
    and at most `MAX_SAMPLES`."""
    n = duration / dt
    if not n <= MAX_SAMPLES:
        raise ValueError(f"{name}={duration!r} needs {n:.3g} samples of dt={dt!r}, more than the "
                         f"{MAX_SAMPLES:.0e} a scenario holds (its signals would take "
                         f"{n * 120 / 2**30:.3g} GiB); shorten it or use a larger dt")
    if abs(n - round(n)) > 1e-6 * max(1.0, n):
        raise ValueError(f"{name}={duration!r} is not a whole number of samples dt={dt!r} "
                         f"({n:.6g} samples); use a multiple of dt")
    if round(n) < minimum:
        raise ValueError(f"{name}={duration!r} is shorter than {minimum} sample(s) dt={dt!r}")
    return int(round(n))


def sine_scenario(n: int, horizon: float = 10.0, *, dt: float = 1e-4, amplitude=2e-6,
                  frequency: float = 1.0, dis_std: float = 2.0, dis_hold_time: float = 1e-3,
                  n_sub: int = 1, name: str = "sine_scenario") -> Scenario:
    """Every one of n axes follows ``amplitude*sin(frequency*t)`` [m] (``amplitude`` a number
    or (n,) per axis) against band-limited white noise on each axis (std ``dis_std`` N, held
    ``dis_hold_time`` s), drawn from `simulate`'s key. ``horizon`` and ``dis_hold_time`` must be
    whole numbers of samples ``dt``.

    Example:
        >>> sc = fsmc.model.scenario.sine_scenario(2, horizon=0.5, amplitude=[1e-6, 0.0])
    """
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name} n must be an int >= 1 (the number of axes), got {n!r}")
    horizon, dt, dis_hold_time = (positive_number(f"{name} {k}", v) for k, v in
                                  (("horizon", horizon), ("dt", dt), ("dis_hold_time", dis_hold_time)))
    frequency, dis_std = (positive_number(f"{name} {k}", v, allow_zero=True)
                          for k, v in (("frequency", frequency), ("dis_std", dis_std)))
    amp = np.asarray(coerce(amplitude, None, f"{name} amplitude"), dtype=float)
    if amp.ndim > 1 or (amp.ndim == 1 and amp.shape[0] != n) or not np.all(np.isfinite(amp)):
        raise ValueError(f"{name} amplitude must be a finite number or ({n},) per axis, got "
                         f"{amp.tolist()}")
    amp = np.broadcast_to(amp, (n,))
    hold = whole_samples(f"{name} dis_hold_time", dis_hold_time, dt)
    steps = whole_samples(f"{name} horizon", horizon, dt)
    t = np.arange(steps) * dt
    w = frequency
    s = np.sin(w * t)[:, None] * amp
    c = (w * np.cos(w * t))[:, None] * amp
    sc = Scenario.from_arrays(dt, s, c, -w * w * s, np.zeros((steps, n)), n_sub=n_sub)
    return sc.replace(dis_std=dis_std, dis_hold=hold)


def paper_scenario(horizon: float = 10.0, *, dt: float = 1e-4, amplitude: float = 2e-6,
                   frequency: float = 1.0, dis_std: float = 2.0, dis_hold_time: float = 1e-3,
                   n_sub: int = 1) -> Scenario:
    """The paper's study (sec. 4): every leg of the three follows ``amplitude*sin(frequency*t)``
    [m] (pure translation; the rotations must stay at zero) against band-limited white noise
    on each leg (std ``dis_std`` N, held ``dis_hold_time`` s), drawn from `simulate`'s key.
    ``horizon`` and ``dis_hold_time`` must be whole numbers of samples ``dt``.

    Example:
        >>> sc = fsmc.paper_scenario(horizon=0.5)
    """
    amplitude = positive_number("paper_scenario amplitude", amplitude, allow_zero=True)
    return sine_scenario(3, horizon, dt=dt, amplitude=amplitude, frequency=frequency,
                         dis_std=dis_std, dis_hold_time=dis_hold_time, n_sub=n_sub,
                         name="paper_scenario")


def white_in_function_space(scenario: Scenario, plant, std, function_map: FunctionMap = PAPER_MAP,
                            *, masses=None) -> Scenario:
    """``scenario`` with its held white noise drawn per function coordinate instead of per axis:
    independent normals of std ``std`` [m/s^2] (scalar or per coordinate) in function space,
    applied as axis forces ``mass_nominal * inv(J) @ d`` (`function_disturbance`)."""
    std = np.broadcast_to(np.asarray(std, dtype=float), (scenario.n,))
    if not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"white_in_function_space std must be finite and >= 0, got {std.tolist()}")
    mix = np.asarray(function_disturbance(plant, jnp.asarray(np.diag(std)), function_map,
                                          masses=masses)).T
    return scenario.replace(dis_std=1.0, dis_mix=mix)


def function_disturbance(plant, d_phi, function_map: FunctionMap = PAPER_MAP, *,
                         masses=None) -> jax.Array:
    """Axis forces [N] that act as the function-space disturbance ``d_phi`` [m/s^2]:
    ``f_dis = mass_nominal * inv(J) @ d_phi`` (works on (..., n) arrays; linear maps).

    The controller's nominal masses are used, so this is the disturbance the controller sees
    in function space. Where the true masses differ (the paper plant's load shares 1.0, 1.1,
    0.9), the plant's own virtual disturbance ``Tm (f_dis / mass)`` differs: a pure
    translation disturbance then leaks a few percent into the rotations. Pass
    ``masses=plant.mass`` to shape the disturbance with the true masses instead.

    Example (a torque about AM3 only):
        >>> f = fsmc.function_disturbance(plant, jnp.tile(jnp.array([0., 1e-3, 0.]), (n, 1)))
    """
    if not function_map.is_linear:
        raise ValueError("function_disturbance needs a linear function map")
    d_phi = jnp.asarray(d_phi, dtype=float)
    function_map.check_size(plant.n)
    inv = jnp.asarray(np.linalg.inv(np.asarray(function_map.matrix)), dtype=d_phi.dtype)
    m = jnp.reshape(plant.mass_nominal if masses is None else jnp.asarray(masses, dtype=float),
                    (1,) * (d_phi.ndim - 1) + (plant.n,))
    return (d_phi @ inv.T) * m


def _central_differences(x, dt, xp):
    """``numpy.gradient(x, dt, edge_order=2)`` with the array module ``xp`` (NumPy, or
    jax.numpy for a traced path), in NumPy's own order of operations: central differences
    inside, one-sided second order at the ends; first order for two samples, zero for one."""
    n = x.shape[0]
    if n == 1:
        return xp.zeros_like(x)
    if n == 2:
        d = (x[1] - x[0]) / dt
        return xp.stack([d, d])
    inner = (x[2:] - x[:-2]) / (2.0 * dt)
    first = (-1.5 / dt) * x[0] + (2.0 / dt) * x[1] + (-0.5 / dt) * x[2]
    last = (0.5 / dt) * x[-3] + (-2.0 / dt) * x[-2] + (1.5 / dt) * x[-1]
    return xp.concatenate([first[None], inner, last[None]])
