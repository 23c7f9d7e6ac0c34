"""Input checks at the public boundary, before anything is traced or compiled.

The rules come from the records' own field declarations (`fsmc._pytree.spec`): shape,
rule (positive, >= 0, in [0, 1), finite) and unit. Shapes, types and dtypes are always
checked; values whenever they are concrete, i.e. outside `jax.jit`/`jax.vmap` tracing.
Under tracing a value that breaks its rule cannot raise; the run then flags it
(`Trajectory.invalid`, ``evaluate(...)["invalid"]``) and scores ``inf`` instead of a
plausible number. Each error names the field and the value.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from fsmc._pytree import RULES, concrete, is_number_like
from fsmc.model.controller import Controller
from fsmc.model.environment import MODES, Environment
from fsmc.model.gains import Gains
from fsmc.model import axes as axesmod
from fsmc.model.plant import AxisDynamics, Plant
from fsmc.model.scenario import Scenario

MAX_KEY_BATCH = 10**7  # keys per call beyond which a batch is refused (memory)
RK4_REAL_LIMIT = 2.785  # classical RK4 is stable for h * lambda in (-2.785, 0] on the real axis
# h * w_r above which RK4's error on an undamped oscillation exceeds ~0.1 % per period
# (its amplitude error per step is (h w)^6 / 144, its phase error (h w)^5 / 120)
RK4_RESONANCE_LIMIT = 0.5


def _fmt(x: np.ndarray) -> str:
    return np.array2string(np.asarray(x), precision=6, threshold=12)


def _check_value(owner: str, name: str, value, rule: str) -> None:
    if isinstance(value, jax.core.Tracer):
        return
    x = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{owner}.{name} must be finite, got {_fmt(x)}")
    pred, words = RULES[rule]
    if not np.all(pred(x)):
        raise ValueError(f"{owner}.{name} must be {words}, got {_fmt(x)}")


def _check_shape(owner: str, name: str, value, shape: tuple, batch_ndim: int) -> None:
    got = tuple(np.shape(value))
    if len(got) != len(shape) + batch_ndim or got[batch_ndim:] != shape:
        want = ("(B, " if batch_ndim else "(") + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 and not batch_ndim else ")")
        hint = " (batch with jax.vmap or fsmc.sweep)" if len(got) > len(shape) and not batch_ndim else ""
        raise ValueError(f"{owner}.{name} must have shape {want}, got {got}{hint}")


def _check_type(owner: str, name: str, value) -> None:
    if value is None or not is_number_like(value):
        kind = f"array of dtype {value.dtype}" if hasattr(value, "dtype") else type(value).__name__
        raise ValueError(f"{owner}.{name} must be a real number or array of them, got {kind}")


def _sizes(rec, batch_ndim: int) -> dict:
    """Per-axis field -> its number of entries (the last size; None for a scalar)."""
    out = {}
    for name, sp in type(rec).specs().items():
        shape = tuple(np.shape(getattr(rec, name)))
        if sp.per_axis:
            out[name] = shape[-1] if len(shape) > batch_ndim else None
    return out


def _check_record(rec, batch_ndim: int = 0, n: int | None = None, *, scalar_ok=False) -> None:
    """Types, shapes and values of ``rec``'s fields; per-axis fields must have n entries
    (n of the record's first per-axis field when not given; scalars too with ``scalar_ok``)."""
    owner = type(rec).__name__
    if n is None:  # the size most fields have; a field of another size is named below
        sizes = [v for v in _sizes(rec, batch_ndim).values() if v is not None]
        n = max(sizes, key=sizes.count) if sizes else None
    for name, sp in type(rec).specs().items():
        value = getattr(rec, name)
        _check_type(owner, name, value)
        if sp.shape is not None:
            if scalar_ok and sp.per_axis and np.ndim(value) == batch_ndim:
                pass
            elif n is None:  # no per-axis array at all: every per-axis field is a scalar
                raise ValueError(f"{owner}.{name} must have one entry per axis, shape (n,), got "
                                 f"{tuple(np.shape(value))}")
            else:
                _check_shape(owner, name, value, concrete(sp.shape, n), batch_ndim)
        _check_value(owner, name, value, sp.rule)


def check_plant(plant: Plant, batch_ndim: int = 0) -> int:
    """Checks ``plant``; returns its number of axes n (the length of ``mass``)."""
    if not isinstance(plant, Plant):
        raise ValueError(f"plant must be a fsmc.Plant, got {type(plant).__name__}")
    shape = tuple(np.shape(plant.mass))
    if len(shape) != 1 + batch_ndim or shape[-1] < 1:
        _check_type("Plant", "mass", plant.mass)
        raise ValueError(f"Plant.mass must have shape (n,), one mass per axis, got {shape}")
    n = shape[-1]
    for name, size in _sizes(plant, batch_ndim).items():
        if size != n:
            raise ValueError(f"Plant.{name} has {size} entries but Plant.mass has n = {n} axes")
    _check_record(plant, batch_ndim, n)
    _check_dynamics(plant, batch_ndim, n)
    return n


def _check_dynamics(plant: Plant, batch_ndim: int, n: int) -> None:
    """The real-axis terms (`Plant.dynamics`): (n,) values by their rules; a load side
    (``load_mass > 0``) needs a positive ``coupling_stiffness``."""
    dyn = plant.dynamics
    if dyn is None:
        return
    if not isinstance(dyn, AxisDynamics):
        raise ValueError(f"Plant.dynamics must be a fsmc.model.plant.AxisDynamics or None, got "
                         f"{type(dyn).__name__} (set it with Plant.create(load_mass=...) or "
                         "plant.replace(actuator_bandwidth=...))")
    for name, sp in AxisDynamics.specs().items():
        value = getattr(dyn, name)
        if value is None:
            continue
        _check_type("Plant", name, value)
        _check_shape("Plant", name, value, concrete(sp.shape, n), batch_ndim)
        _check_value("Plant", name, value, sp.rule)
    lm, k = dyn.load_mass, dyn.coupling_stiffness
    if lm is None or isinstance(lm, jax.core.Tracer) or isinstance(k, jax.core.Tracer):
        return
    lm, k = np.asarray(lm, dtype=float), np.asarray(k, dtype=float)
    bad = (lm > 0) & ~(k > 0)
    if np.any(bad):
        i = int(np.argwhere(bad)[0][-1])
        raise ValueError(f"Plant.coupling_stiffness must be positive where Plant.load_mass > 0 "
                         f"(axis {i}: load_mass {lm[..., i].max():g} kg, coupling_stiffness "
                         f"{k[..., i].min():g} N/m); a rigid axis has load_mass 0")


def resonance_step(plant: Plant, scenario: Scenario):
    """Per axis, ``h * w_r`` with ``h = dt / n_sub`` and ``w_r`` the two-inertia resonance
    [rad/s] (`fsmc.model.axes.resonance`; 0 where rigid); None when absent or traced."""
    if not plant.compliant:
        return None
    vals = (plant.mass, plant.load_mass, plant.coupling_stiffness, scenario.dt)
    if any(isinstance(v, jax.core.Tracer) for v in vals):
        return None
    w = axesmod.resonance(plant.mass, plant.load_mass, plant.coupling_stiffness)
    return float(scenario.dt) / scenario.n_sub * np.reshape(w, (-1, np.shape(w)[-1])).max(axis=0)


def warn_coarse_resonance(plant: Plant, scenario: Scenario, stacklevel: int = 3) -> None:
    """A `RuntimeWarning` where a two-inertia resonance is too fast for the RK4 substep
    (``h w_r > RK4_RESONANCE_LIMIT``: the resonance's damping and frequency are then wrong by
    more than about 0.1 %)."""
    import warnings

    x = resonance_step(plant, scenario)
    if x is None or np.max(x) <= RK4_RESONANCE_LIMIT:
        return
    i = int(np.argmax(x))
    need = int(math.ceil(float(x[i]) * scenario.n_sub / RK4_RESONANCE_LIMIT))
    warnings.warn(
        f"axis {i + 1}: the two-inertia resonance ({float(x[i]) / float(scenario.dt) * scenario.n_sub / (2 * math.pi):.4g} Hz) is too fast for RK4 at "
        f"dt/n_sub = {float(scenario.dt) / scenario.n_sub:.3g} s (h w_r = {float(x[i]):.3g} > "
        f"{RK4_RESONANCE_LIMIT}); use Scenario n_sub >= {need}", RuntimeWarning,
        stacklevel=stacklevel)


def check_gains(gains: Gains, batch_ndim: int = 0, n: int | None = None) -> None:
    """Checks ``gains`` (n coordinates, the plant's axes, when given)."""
    if not isinstance(gains, Gains):
        raise ValueError(f"gains must be a fsmc.Gains, got {type(gains).__name__}")
    if n is not None:
        for name, size in _sizes(gains, batch_ndim).items():
            if size is not None and size != n:
                raise ValueError(f"Gains.{name} has {size} entries but the plant has n = {n} axes "
                                 f"(fsmc.Gains.create({n}, ...) gives gains for {n} coordinates)")
    _check_record(gains, batch_ndim, n)
    if batch_ndim:
        sizes = {n: tuple(np.shape(getattr(gains, n))[:batch_ndim]) for n in Gains.specs()}
        if len(set(sizes.values())) > 1:
            raise ValueError(f"Gains fields of a batch must have equal leading sizes, got {sizes}")


def check_environment(env: Environment | None, n: int | None = None) -> None:
    """Checks ``env`` ((n,) arrays, or scalars that stand for every axis)."""
    if env is None:
        return
    if not isinstance(env, Environment):
        raise ValueError(f"environment must be a fsmc.Environment or None, got {type(env).__name__}")
    if n is not None:
        for name, size in _sizes(env, 0).items():
            if size is not None and size != n:
                raise ValueError(f"Environment.{name} has {size} entries but the plant has "
                                 f"n = {n} axes")
    _check_record(env, 0, n, scalar_ok=True)
    if not isinstance(env.mode, str) or env.mode not in MODES:
        raise ValueError(f"Environment.mode must be one of {MODES}, got {env.mode!r}")
    w = env.width
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w) and w > 0):
        raise ValueError(f"Environment.width must be a positive number, got {w!r}")
    op = env.operator
    if op is not None:
        from fsmc.model.environment import Operator

        if not isinstance(op, Operator):
            raise ValueError(f"Environment.operator must be a fsmc.Operator or None, got "
                             f"{type(op).__name__}")
        if n is not None and not 0 <= op.axis < n:
            raise ValueError(f"Operator.axis is {op.axis} but the plant has n = {n} axes "
                             f"(0 .. {n - 1})")
        _check_record(op, 0, n, scalar_ok=True)


def check_roles(controller: Controller, gains, n: int) -> None:
    """The controller's roles against a machine of n coordinates and its gains: a force
    coordinate needs a force loop (``Gamma`` or ``K_f`` non-zero there), else it only holds its
    velocity at zero; the error names the coordinate."""
    roles = controller.roles_for(n)
    if "force" not in roles:
        return
    G = np.asarray(gains.Gamma) if not isinstance(gains.Gamma, jax.core.Tracer) else None
    K = np.asarray(gains.K_f) if not isinstance(gains.K_f, jax.core.Tracer) else None
    if G is None or K is None:
        return
    G, K = np.broadcast_to(G, G.shape[:-1] + (n,)), np.broadcast_to(K, K.shape[:-1] + (n,))
    for c, r in enumerate(roles):
        if r == "force" and np.any((G[..., c] == 0) & (K[..., c] == 0)):
            raise ValueError(f"Controller.roles[{c}] = 'force' (coordinate {c + 1}) needs a force "
                             f"loop: Gains.Gamma[{c}] and Gains.K_f[{c}] are both 0, so the "
                             f"coordinate would only hold its velocity at zero; give it a "
                             f"compliance Gamma > 0 and/or a force gain K_f > 0")


def check_scenario(sc: Scenario, n_axes: int | None = None) -> None:
    """Checks ``sc``: (N, n) signals, n the plant's axes when given (else q_ref's width)."""
    if not isinstance(sc, Scenario):
        raise ValueError(f"scenario must be a fsmc.Scenario, got {type(sc).__name__}")
    for name in ("n_sub", "dis_hold"):
        v = getattr(sc, name)
        if not isinstance(v, (int, np.integer)) or isinstance(v, (bool, np.bool_)) or v < 1:
            raise ValueError(f"Scenario.{name} must be an int >= 1, got {v!r}")
    n = None
    width = n_axes
    for name, sp in Scenario.specs().items():
        v = getattr(sc, name)
        _check_type("Scenario", name, v)
        if sp.shape is None:
            shape = tuple(np.shape(v))
            if width is None and len(shape) == 2:
                width = shape[1]
            if len(shape) != 2 or shape[0] < 1 or shape[1] != width:
                whose = "the plant has" if n_axes is not None else "q_ref has"
                want = f"(N, {width})" if width else "(N, n)"
                raise ValueError(f"Scenario.{name} must have shape {want} with N >= 1 ({whose} "
                                 f"n = {width} axes), got {shape}")
            if n is None:
                n = shape[0]
            elif shape[0] != n:
                raise ValueError(f"Scenario.{name} has {shape[0]} samples but q_ref has {n}; "
                                 "all signals need the same N")
        else:
            _check_shape("Scenario", name, v, concrete(sp.shape, width), 0)
        _check_value("Scenario", name, v, sp.rule)
    for name in ("hand_path", "hand_velocity", "f_ext", "stiffness_scale"):
        v = getattr(sc, name)
        if v is None:
            continue
        _check_type("Scenario", name, v)
        if name in ("f_ext", "stiffness_scale"):
            if tuple(np.shape(v)) != tuple(np.shape(sc.q_ref)):
                raise ValueError(f"Scenario.{name} must have q_ref's shape "
                                 f"{tuple(np.shape(sc.q_ref))}, got {tuple(np.shape(v))}")
        elif tuple(np.shape(v)) != (n,) and n is not None:
            raise ValueError(f"Scenario.{name} must have shape ({n},), one value per sample of "
                             f"q_ref, got {tuple(np.shape(v))}")
        _check_value("Scenario", name, v, "nonneg" if name == "stiffness_scale" else "any")


def check_key(key) -> None:
    if key is None:
        return
    shape = np.shape(key)
    dtype = getattr(key, "dtype", None)
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        ok = shape == ()
    elif isinstance(key, jax.core.Tracer):
        ok = shape == (2,) and dtype == np.uint32
    else:
        ok = shape == (2,) and np.asarray(key).dtype == np.uint32
    if not ok:
        raise ValueError(
            f"key must be one PRNG key (jax.random.key(0)), got {type(key).__name__} of shape "
            f"{shape} and dtype {dtype}"
            + ("; batch keys with jax.vmap or fsmc.sweep" if len(shape) >= 1 else "")
        )


def check_keys(keys) -> int:
    """A 1-D batch of PRNG keys (``jax.random.split(key, K)``, K >= 1); returns K."""
    shape = np.shape(keys)
    dtype = getattr(keys, "dtype", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
    raw_ok = (not typed and len(shape) == 2 and shape[1] == 2 and dtype is not None
              and np.dtype(dtype) == np.uint32)
    if not ((typed and len(shape) == 1) or raw_ok):
        raise ValueError(
            "keys must be a 1-D batch of PRNG keys (jax.random.split(key, K)), got "
            f"{type(keys).__name__} of shape {shape} and dtype {dtype}")
    if shape[0] < 1:
        raise ValueError("keys is empty: give at least one key (jax.random.split(key, K), K >= 1)")
    if shape[0] > MAX_KEY_BATCH:
        raise ValueError(f"keys has {shape[0]} keys, more than {MAX_KEY_BATCH} per call")
    return shape[0]


def friction_stiffness(plant: Plant, scenario: Scenario):
    """Per axis, ``h (viscous + coulomb / v_s) / mass`` with ``h = dt / n_sub``: the friction's
    slope at rest over the substep, which RK4 integrates stably only below `RK4_REAL_LIMIT`
    (None when a value is traced)."""
    vals = (plant.viscous, plant.coulomb, plant.v_s, plant.mass, scenario.dt)
    if any(isinstance(v, jax.core.Tracer) for v in vals):
        return None
    vis, cou, v_s, mass, dt = (np.asarray(v, dtype=float) for v in vals)
    return dt / scenario.n_sub * (vis + cou / v_s) / mass


def warn_stiff_friction(plant: Plant, scenario: Scenario, stacklevel: int = 3) -> None:
    """A `RuntimeWarning` where an axis's friction at rest is stiffer than RK4 at the scenario's
    substep integrates stably (the run then chatters at rest instead of sticking)."""
    import warnings

    x = friction_stiffness(plant, scenario)
    if x is None or not np.all(np.isfinite(x)) or np.max(x) <= RK4_REAL_LIMIT:
        return
    i = int(np.argmax(x))
    need = int(math.ceil(float(x[i]) * scenario.n_sub / RK4_REAL_LIMIT))
    warnings.warn(
        f"axis {i + 1}: friction at rest is too stiff for RK4 at dt/n_sub = "
        f"{float(scenario.dt) / scenario.n_sub:.3g} s (dt (viscous + coulomb/v_s)/mass = "
        f"{float(x[i]):.3g} > {RK4_REAL_LIMIT}); use Scenario n_sub >= {need} or a larger "
        "Plant.v_s", RuntimeWarning, stacklevel=stacklevel)


def check_inputs(plant, gains, scenario, controller, environment=None, key=None, *,
                 gains_batch_ndim: int = 0) -> None:
    """All checks of `fsmc.simulate`'s arguments (single sample; `fsmc.sweep` passes a gains
    batch with ``gains_batch_ndim=1``)."""
    if not isinstance(controller, Controller):
        raise ValueError(f"controller must be a fsmc.Controller, got {type(controller).__name__}")
    n = check_plant(plant)
    check_gains(gains, batch_ndim=gains_batch_ndim, n=n)
    check_scenario(scenario, n)
    check_environment(environment, n)
    controller.function_map.check_size(n)
    controller.function_map.check_precision()
    check_roles(controller, gains, n)
    check_key(key)
    warn_stiff_friction(plant, scenario, stacklevel=4)
    warn_coarse_resonance(plant, scenario, stacklevel=4)
    if not controller.function_map.is_linear and not isinstance(scenario.q0, jax.core.Tracer):
        controller.function_map.check_rank_at(scenario.q0)
