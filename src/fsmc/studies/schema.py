"""The system a study describes: plant, controller, scenario, environment and start gains,
built from their TOML tables (one schema for `fsmc tune`, `fsmc sweep`, `fsmc reproduce`,
`fsmc analyze` and `fsmc identify`).

Every table and key is optional; absent ones keep the machine's values (default: the
paper's). Per-axis (or per-coordinate) values are a number or a list of n, n the machine's
number of axes. Paths are relative to the study file.

    [machine]                  # a machine of the catalogue (fsmc.machines.names())
    name = "gantry"            # default "paper"
    axes = ["x1", "x2"]        # optional names of the axes (units: [machine] axis_units)
    coordinates = ["position", "skew"]

    [plant]                    # any fsmc.Plant field, plus
    mass = [1579.1, 1737.0, 1421.2]   # kg (per leg)
    coulomb = 6.28             # N ...
    spread = 0.1               # tuning ensembles scale mass, friction, gravity by U(1-s, 1+s)
    file = "identified.toml"   # a [plant] table written by `fsmc identify` (keys here override it)
                               # a mass list of another length than the machine's n describes
                               # a machine of its own: n = len(mass), force_limit is needed,
                               # the other fields default as in fsmc.Plant.create

    [function_map]             # the role map (a machine of its own needs one unless n = 3)
    matrix = [[0.5, 0.5], [1, -1]]   # (n, n), full rank

    [controller]               # any fsmc.Controller option
    estimator = "dob_function"
    roles = ["motion", "force"]   # per coordinate (default: the machine's; all "motion")
    function_map = [[1, 1, 1], [1, -1, 0], [1, 0, -1]]   # the same as [function_map] matrix

    [scenario]
    dt = 1e-4                  # s
    horizon = 1.0              # s (a whole number of samples)
    n_sub = 1
    q0 = [0.0, 0.0, 0.0]       # m (default: the first reference sample); qd0 likewise
    force_reference = [0.0, 0.0, 0.0]   # N per function coordinate (eq. 13's f_ref)

    [scenario.reference]       # kind: sine (default, the paper's), step, ramp, multisine,
    kind = "sine"              #       min_jerk, or file; the keys of fsmc.references.<kind>
    amplitude = 2e-6
    frequency = 1.0            # rad/s
    space = "legs"             # or "function": values per function coordinate ("axes" = "legs")

    [[scenario.disturbance]]   # any number of them, summed; default one white noise
    kind = "white"             # white (held Gaussian), step, or file
    std = 2.0                  # N per axis (space = "legs") or m/s^2 per coordinate ("function")
    hold_time = 1e-3           # s

    [environment]              # a surface under the axes (absent: free motion)
    position = 2e-6            # m
    stiffness = 1e6            # N/m
    damping = 1e3              # N s/m
    mode = "exact"             # or "smooth" (with width, m)

    [operator]                 # the operator's hand on the master (a bilateral pair; absent:
    stiffness = 400.0          # the machine's): N/m, a spring-damper pulled along the hand path
    damping = 8.0              # N s/m
    axis = 0                   # the master

    [scenario.hand]            # the hand path: kind push (depth, duration, t0), exploration
    kind = "push"              # (amplitude, frequency) or file (path: a CSV with a hand_path
    depth = 0.02               # column, optionally hand_velocity); the pair starts at its start

    [scenario.stiffness_step]  # the environment's stiffness times factor from time on (on
    time = 0.5                 # axes: indices, default all): a wall that turns stiffer
    factor = 25.0              # within the run

    [gains]                    # start gains: any fsmc.Gains field, or a file
    C = 30.0
    file = "results/tune/paper/result.json"

Every unknown key or bad value raises `ValueError` naming ``table.key``.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from fsmc.model import references
from fsmc.model.controller import Controller
from fsmc.model.environment import MODES, Environment
from fsmc.model.function_map import FunctionMap
from fsmc.model.gains import DEFAULTS as GAIN_DEFAULTS
from fsmc.model.gains import Gains
from fsmc.model.plant import AxisDynamics, Plant
from fsmc import machines as catalogue
from fsmc.machines.machine import Machine, Name
from fsmc.model.scenario import Scenario, function_disturbance, whole_samples

REFERENCE_KINDS = {  # kind -> (builder, its keys with defaults)
    "sine": (references.sine, dict(amplitude=2e-6, frequency=1.0, phase=0.0)),
    "step": (references.step, dict(amplitude=1e-6, time=0.0, start=0.0)),
    "ramp": (references.ramp, dict(speed=1e-5, start=0.0, stop=None, offset=0.0)),
    "multisine": (references.multisine, dict(amplitudes=1e-6, frequencies=[1.0, 5.0, 20.0],
                                             phases=None)),
    "min_jerk": (references.min_jerk, dict(start=0.0, end=2e-6, duration=0.2, t0=0.0)),
    "file": (None, dict(path=None)),
}
DISTURBANCE_KINDS = {
    "white": dict(std=2.0, hold_time=1e-3),
    "step": dict(magnitude=1.0, time=0.0),
    "file": dict(path=None),
    "none": dict(),
}
SPACES = ("legs", "axes", "function")
CONTROLLER_KEYS = ("estimator", "reaching", "saturation", "ideal_sensor", "smoothing",
                   "function_map", "force_sensor", "contact_threshold", "dob_discretisation",
                   "delay", "sensor_location", "roles")
SCENARIO_KEYS = ("dt", "horizon", "n_sub", "q0", "qd0", "force_reference", "reference",
                 "disturbance", "hand", "stiffness_step")
STIFFNESS_STEP_KEYS = ("time", "factor", "axes")
OPERATOR_KEYS = ("stiffness", "damping", "axis")
HAND_KINDS = {  # kind -> its keys with defaults (fsmc.machines.bilateral's builders)
    "push": dict(depth=0.02, duration=0.4, t0=0.05),
    "exploration": dict(amplitude=0.01, frequency=2.0),
    "file": dict(path=None),
}
ENVIRONMENT_KEYS = ("position", "stiffness", "damping", "mode", "width")
MACHINE_KEYS = ("name", "axes", "coordinates", "axis_units", "coordinate_units")
FUNCTION_MAP_KEYS = ("matrix",)
SYSTEM_KEYS = {"machine": MACHINE_KEYS, "plant": None, "function_map": FUNCTION_MAP_KEYS,
               "controller": CONTROLLER_KEYS, "scenario": SCENARIO_KEYS,
               "environment": ENVIRONMENT_KEYS, "operator": OPERATOR_KEYS, "gains": None}


def _where(name: str, table: str, key: str) -> str:
    return f"{name}: {table}.{key}"


def _unknown(name: str, table: str, data: dict, known) -> None:
    if not isinstance(data, dict):
        raise ValueError(f"{name}: [{table}] must be a table, got {data!r}")
    for k in data:
        if k not in known:
            raise ValueError(f"{name}: unknown key {table}.{k}; known keys in [{table}]: "
                             f"{', '.join(known)}")


def choice(where: str, v, options) -> str:
    """``v`` if it is one of ``options`` (strings), else a `ValueError` naming ``where``."""
    if not isinstance(v, str) or v not in options:
        raise ValueError(f"{where} must be one of {tuple(options)}, got {v!r}")
    return v


def number(where: str, v, *, lo=None, lo_open=False, hi=None, hi_open=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{where} must be a finite number, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ValueError(f"{where} must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and (v >= hi if hi_open else v > hi):
        raise ValueError(f"{where} must be {'<' if hi_open else '<='} {hi}, got {v!r}")
    return float(v)


def per_axis(where: str, v, n: int, **bounds) -> list[float]:
    """A number or a list of n numbers, as n floats (n the machine's axes)."""
    vals = v if isinstance(v, list) else [v]
    if len(vals) not in (1, n):
        raise ValueError(f"{where} must be a number or a list of {n} numbers (the machine has "
                         f"n = {n} axes), got {v!r}")
    out = [number(where, x, **bounds) for x in vals]
    return out * n if len(out) == 1 else out


def _path(where: str, v, base: Path) -> Path:
    if not isinstance(v, str) or not v:
        raise ValueError(f"{where} must be a file name (a string), got {v!r}")
    p = (base / v) if not Path(v).is_absolute() else Path(v)
    if not p.is_file():
        raise ValueError(f"{where}: file {str(p)!r} does not exist")
    return p


# --- plant ---------------------------------------------------------------------------------

PLANT_BOUNDS = {"pos": dict(lo=0.0, lo_open=True), "nonneg": dict(lo=0.0), "any": {}}


def machine_table(name: str, data: dict) -> Machine:
    """The catalogue machine a [machine] table names (default: the paper's)."""
    _unknown(name, "machine", data, MACHINE_KEYS)
    key = data.get("name", "paper")
    try:
        return catalogue.get(key)
    except ValueError as err:
        raise ValueError(f"{_where(name, 'machine', 'name')}: {err}") from None


def _names(name: str, data: dict, key: str, n: int, old) -> tuple | None:
    """[machine] axes / coordinates: a list of n names (units from ``<key>_units``)."""
    unit_key = "axis_units" if key == "axes" else "coordinate_units"
    if key not in data and unit_key not in data:
        return None
    names = data.get(key, [x.name for x in old] if old else [f"{key[:-1]} {i + 1}" for i in range(n)])
    units = data.get(unit_key, [x.unit for x in old] if old else "m")
    units = units if isinstance(units, list) else [units] * n
    for what, vals in ((key, names), (unit_key, units)):
        if (not isinstance(vals, list) or len(vals) != n
                or not all(isinstance(x, str) and x for x in vals)):
            raise ValueError(f"{_where(name, 'machine', what)} must be a list of {n} names (the "
                             f"machine has n = {n} axes), got {vals!r}")
    return tuple(Name(a, u) for a, u in zip(names, units))


def plant_table(name: str, data: dict, base: Path, machine: Machine) -> tuple[Plant, float, bool]:
    """The plant, the ensemble spread of a [plant] table and whether it describes a machine of
    its own (a mass list of another length than ``machine``'s n)."""
    specs = {**Plant.specs(), **AxisDynamics.specs()}  # the real-axis terms too
    _unknown(name, "plant", data, tuple(specs) + ("spread", "file"))
    data = dict(data)
    if "file" in data:
        p = _path(_where(name, "plant", "file"), data.pop("file"), base)
        try:
            frag = tomllib.loads(p.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{name}: plant.file {p}: not a valid TOML file ({err})") from None
        sub = frag.get("plant", frag)
        _unknown(f"{name} (plant.file {p})", "plant", sub, tuple(specs) + ("spread",))
        data = {**sub, **data}
    spread = number(_where(name, "plant", "spread"), data.pop("spread", 0.1), lo=0.0, hi=1.0,
                    hi_open=True)
    n = machine.n
    mass = data.get("mass")
    own = isinstance(mass, list) and len(mass) != n
    if own:
        n = len(mass)
        if n < 1:
            raise ValueError(f"{_where(name, 'plant', 'mass')} must list at least one axis mass")
        per_axis(_where(name, "plant", "mass"), mass, n, **PLANT_BOUNDS["pos"])
        if "force_limit" not in data:
            raise ValueError(f"{_where(name, 'plant', 'mass')} lists {n} masses but the machine "
                             f"{machine.name!r} has {machine.n} axes: a [plant] of a machine of its "
                             "own needs plant.force_limit too")
    fields = {}
    for key, v in data.items():
        sp, where = specs[key], _where(name, "plant", key)
        bounds = PLANT_BOUNDS[sp.rule]
        fields[key] = per_axis(where, v, n, **bounds) if sp.per_axis else number(where, v, **bounds)
    if own:
        return Plant.create(**fields), spread, True
    return machine.plant.replace(**fields), spread, False


def _matrix(where: str, m, n: int | None) -> FunctionMap:
    if (not isinstance(m, list) or not m or not all(isinstance(r, list) and len(r) == len(m)
                                                    for r in m)):
        size = f"an {n}x{n}" if n else "a square"
        raise ValueError(f"{where} must be {size} matrix (a list of lists of numbers), got {m!r}")
    for r in m:
        for x in r:
            number(where, x)
    try:
        fm = FunctionMap.linear(m)
        if n is not None:
            fm.check_size(n, "the plant")
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    return fm


def function_map_table(name: str, data: dict | None, n: int) -> FunctionMap | None:
    """The role map of a [function_map] table (None without one)."""
    if data is None:
        return None
    _unknown(name, "function_map", data, FUNCTION_MAP_KEYS)
    if "matrix" not in data:
        raise ValueError(f"{name}: [function_map] needs a matrix = [[...], ...] ({n}x{n})")
    return _matrix(_where(name, "function_map", "matrix"), data["matrix"], n)


# --- controller ----------------------------------------------------------------------------


def controller_table(name: str, data: dict, function_map: FunctionMap, n: int,
                     roles=None) -> Controller:
    """The controller of a [controller] table, on ``function_map`` unless the table gives its
    own ``function_map`` matrix, with the machine's ``roles`` unless the table gives its own."""
    _unknown(name, "controller", data, CONTROLLER_KEYS)
    kw = dict(data)
    if "roles" not in kw and roles is not None:
        kw["roles"] = tuple(roles)
    if "roles" in kw:
        r = kw["roles"]
        if not isinstance(r, (list, tuple)) or len(r) != n:
            raise ValueError(f"{_where(name, 'controller', 'roles')} must be a list of {n} roles "
                             f"('motion' or 'force'), one per coordinate, got {r!r}")
    if "function_map" in kw:
        kw["function_map"] = _matrix(_where(name, "controller", "function_map"),
                                     kw["function_map"], n)
    else:
        kw["function_map"] = function_map
    for key, v in kw.items():  # one key at a time, so that the error names it
        try:
            Controller(**{key: v})
        except (ValueError, TypeError) as err:
            raise ValueError(f"{_where(name, 'controller', key)}: {err}") from None
    try:
        return Controller(**kw)
    except (ValueError, TypeError) as err:
        raise ValueError(f"{name}: [controller] {err}") from None


# --- scenario ------------------------------------------------------------------------------


def _reference(name: str, data: dict, horizon: float, dt: float, fm, base: Path, n_axes: int):
    where = f"{name}: scenario.reference"
    data = dict(data)
    kind = choice(f"{where}.kind", data.pop("kind", "sine"), REFERENCE_KINDS)
    space = choice(f"{where}.space", data.pop("space", "legs"), SPACES)
    build, keys = REFERENCE_KINDS[kind]
    _unknown(name, "scenario.reference", data, ("kind", "space") + tuple(keys))
    if kind == "file":
        from fsmc.identification.records import read_record

        rec = read_record(_path(f"{where}.path", data.get("path"), base), dt=dt)
        if "q_ref" not in rec:
            raise ValueError(f"{where}.path: the record has no q_ref columns (q_ref1..q_refn)")
        if rec["n"] != round(horizon / dt):
            raise ValueError(f"{where}.path: the record has {rec['n']} samples, the horizon "
                             f"{horizon!r} s needs {round(horizon / dt)}")
        q = rec["q_ref"]
        if q.shape[1] != n_axes:
            raise ValueError(f"{where}.path: the record has {q.shape[1]} q_ref columns but the "
                             f"machine has n = {n_axes} axes")
        qd = rec.get("qd_ref")
        qdd = rec.get("qdd_ref")
        ref = None if qd is None or qdd is None else references.Reference(q, qd, qdd)
        ref = ref if ref is not None else q
    else:
        kw = {k: data.get(k, d) for k, d in keys.items()}
        for k, v in kw.items():
            if v is None:
                continue
            if isinstance(v, list):
                for x in (v if not v or not isinstance(v[0], list) else sum(v, [])):
                    number(f"{where}.{k}", x)
            else:
                number(f"{where}.{k}", v)
        try:
            ref = build(horizon, dt, **kw, n=n_axes)
        except ValueError as err:
            raise ValueError(f"{where} ({kind}): {err}") from None
    if space == "function":
        if not fm.is_linear:
            raise ValueError(f"{where}.space = 'function' needs a linear function map")
        to_legs = lambda a: np.asarray(fm.to_robot(jnp.zeros_like(jnp.asarray(a)), jnp.asarray(a)))
        ref = (references.Reference(*(to_legs(a) for a in ref)) if isinstance(ref, tuple)
               else to_legs(ref))
    return ref


def _disturbances(name: str, data, n: int, dt: float, plant: Plant, fm, base: Path):
    """(deterministic f_dis (N, n), white-noise std, hold samples, mix (n, n))."""
    items = data if isinstance(data, list) else [data]
    axes = plant.n
    f_dis = np.zeros((n, axes))
    white = None
    for i, d in enumerate(items):
        where = f"{name}: scenario.disturbance" + (f"[{i}]" if isinstance(data, list) else "")
        if not isinstance(d, dict):
            raise ValueError(f"{where} must be a table, got {d!r}")
        d = dict(d)
        kind = choice(f"{where}.kind", d.pop("kind", "white"), DISTURBANCE_KINDS)
        space = choice(f"{where}.space", d.pop("space", "legs"), SPACES)
        _unknown(name, "scenario.disturbance", d, ("kind", "space") + tuple(DISTURBANCE_KINDS[kind]))
        kw = dict(DISTURBANCE_KINDS[kind], **d)
        to_force = (lambda a: np.asarray(function_disturbance(plant, jnp.asarray(a), fm))) \
            if space == "function" else (lambda a: np.asarray(a, float))
        if kind == "white":
            if white is not None:
                raise ValueError(f"{where}: only one white-noise disturbance per scenario")
            std = per_axis(f"{where}.std", kw["std"], axes, lo=0.0)
            hold_t = number(f"{where}.hold_time", kw["hold_time"], lo=0.0, lo_open=True)
            hold = hold_t / dt
            if abs(hold - round(hold)) > 1e-6 * max(1.0, hold) or round(hold) < 1:
                raise ValueError(f"{where}.hold_time = {hold_t!r} must be a whole number (>= 1) of "
                                 f"samples of scenario.dt = {dt!r}")
            if space == "function" and not fm.is_linear:
                raise ValueError(f"{where}.space = 'function' needs a linear function map")
            mix = to_force(np.diag(std)).T if space == "function" else np.diag(std)
            white = (1.0, int(round(hold)), mix)
        elif kind == "step":
            mag = per_axis(f"{where}.magnitude", kw["magnitude"], axes)
            t0 = number(f"{where}.time", kw["time"], lo=0.0)
            f_dis[int(math.ceil(t0 / dt - 1e-9)):] += to_force(np.asarray(mag))
        elif kind == "file":
            from fsmc.identification.records import read_record

            rec = read_record(_path(f"{where}.path", kw["path"], base), dt=dt)
            if "f_dis" not in rec or rec["n"] != n or rec["f_dis"].shape[1] != axes:
                raise ValueError(f"{where}.path: needs f_dis1..f_dis{axes} columns of {n} samples")
            f_dis += to_force(rec["f_dis"])
    if white is None:
        white = (0.0, 1, np.eye(axes))
    return f_dis, white


def scenario_table(name: str, data: dict, plant: Plant, controller: Controller,
                   base: Path) -> Scenario:
    _unknown(name, "scenario", data, SCENARIO_KEYS)
    w = lambda k: _where(name, "scenario", k)
    dt = number(w("dt"), data.get("dt", 1e-4), lo=0.0, lo_open=True)
    horizon = number(w("horizon"), data.get("horizon", 1.0), lo=0.0, lo_open=True)
    try:
        n = whole_samples(f"{w('horizon')}", horizon, dt, minimum=3)
    except ValueError as err:
        raise ValueError(f"{err} (scenario.dt)") from None
    n_sub = data.get("n_sub", 1)
    if isinstance(n_sub, bool) or not isinstance(n_sub, int) or not 1 <= n_sub <= 1000:
        raise ValueError(f"{w('n_sub')} must be an integer in 1..1000, got {n_sub!r}")
    fm = controller.function_map
    # with a hand path the pair's references are zero (the slave follows the master, the
    # force reference is zero) unless the table gives one
    default_ref = {"kind": "sine", "amplitude": 0.0} if "hand" in data else {}
    ref = _reference(name, data.get("reference", default_ref), horizon, dt, fm, base, plant.n)
    f_dis, (std, hold, mix) = _disturbances(name, data.get("disturbance", {}), n, dt, plant, fm, base)
    axes = plant.n
    f_ref = np.zeros((n, axes)) + per_axis(w("force_reference"), data.get("force_reference", 0.0),
                                           axes)
    q0 = per_axis(w("q0"), data["q0"], axes) if "q0" in data else None
    qd0 = per_axis(w("qd0"), data["qd0"], axes) if "qd0" in data else None
    hand = None
    if "hand" in data:
        hand = _hand(name, data["hand"], horizon, dt, base)
        if q0 is None:  # the pair starts where the hand does
            q0 = np.full(axes, hand[0][0])
        if qd0 is None:
            qd0 = np.zeros(axes)
    sc = Scenario.from_reference(ref, dt, f_dis=f_dis, f_ref=f_ref, n_sub=n_sub, q0=q0, qd0=qd0)
    if hand is not None:
        sc = sc.with_hand(*hand)
    if "stiffness_step" in data:
        sc = _stiffness_step(name, data["stiffness_step"], sc)
    return sc.replace(dis_std=std, dis_mix=mix, dis_hold=hold)


def _stiffness_step(name: str, data, sc: Scenario) -> Scenario:
    """[scenario.stiffness_step]: `Scenario.with_stiffness_step` (time [s], factor, axes)."""
    where = f"{name}: scenario.stiffness_step"
    _unknown(name, "scenario.stiffness_step", data, STIFFNESS_STEP_KEYS)
    for k in ("time", "factor"):
        if k not in data:
            raise ValueError(f"{where}.{k} is required")
    time = number(f"{where}.time", data["time"], lo=0.0)
    if time >= sc.horizon:
        raise ValueError(f"{where}.time = {time!r} is not within the horizon {sc.horizon!r} s")
    factor = number(f"{where}.factor", data["factor"], lo=0.0)
    axes = data.get("axes")
    if axes is not None and (not isinstance(axes, list) or not all(
            isinstance(a, int) and not isinstance(a, bool) for a in axes)):
        raise ValueError(f"{where}.axes must be a list of axis indices, got {axes!r}")
    try:
        return sc.with_stiffness_step(time, factor, axes=axes)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None


def _hand(name: str, data, horizon: float, dt: float, base: Path):
    """[scenario.hand]: the operator's hand path and velocity ((N,) each): a push, a
    sinusoidal exploration or a CSV file with a ``hand_path`` column (and optionally
    ``hand_velocity``; else central differences)."""
    where = f"{name}: scenario.hand"
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a table, got {data!r}")
    data = dict(data)
    kind = choice(f"{where}.kind", data.pop("kind", "push"), HAND_KINDS)
    _unknown(name, "scenario.hand", data, tuple(HAND_KINDS[kind]))
    from fsmc.machines import bilateral

    if kind == "file":
        path = _path(f"{where}.path", data.get("path"), base)
        try:
            table = np.genfromtxt(path, delimiter=",", names=True)
        except (OSError, ValueError) as err:
            raise ValueError(f"{where}.path: cannot read {path}: {err}") from None
        names = table.dtype.names or ()
        if "hand_path" not in names:
            raise ValueError(f"{where}.path: {path} has no hand_path column (columns: "
                             f"{', '.join(names)})")
        x = np.atleast_1d(table["hand_path"]).astype(float)
        if x.shape[0] != round(horizon / dt):
            raise ValueError(f"{where}.path: {path} has {x.shape[0]} samples, the horizon "
                             f"{horizon!r} s needs {round(horizon / dt)}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"{where}.path: hand_path must be finite (sample "
                             f"{int(np.argmin(np.isfinite(x)))})")
        v = np.atleast_1d(table["hand_velocity"]).astype(float) if "hand_velocity" in names else None
        return x, v
    kw = {k: number(f"{where}.{k}", data.get(k, d)) for k, d in HAND_KINDS[kind].items()}
    try:
        sc = (bilateral.push(horizon, dt, **kw) if kind == "push"
              else bilateral.exploration(horizon, dt, **kw))
    except ValueError as err:
        raise ValueError(f"{where} ({kind}): {err}") from None
    return np.asarray(sc.hand_path), np.asarray(sc.hand_velocity)


def operator_table(name: str, data, default) -> object:
    """[operator]: the hand on the master (`fsmc.Operator`); absent: the machine's."""
    if data is None:
        return default
    from fsmc.model.environment import Operator

    _unknown(name, "operator", data, OPERATOR_KEYS)
    w = lambda k: _where(name, "operator", k)
    base = default if default is not None else Operator.create(0.0)
    axis = data.get("axis", base.axis)
    if isinstance(axis, bool) or not isinstance(axis, int) or axis < 0:
        raise ValueError(f"{w('axis')} must be an axis index >= 0, got {axis!r}")
    return Operator.create(
        stiffness=number(w("stiffness"), data.get("stiffness", float(base.stiffness)), lo=0.0),
        damping=number(w("damping"), data.get("damping", float(base.damping)), lo=0.0),
        axis=axis)


# --- environment and gains -----------------------------------------------------------------


def environment_table(name: str, data: dict | None, n: int) -> Environment | None:
    if data is None:
        return None
    _unknown(name, "environment", data, ENVIRONMENT_KEYS)
    w = lambda k: _where(name, "environment", k)
    mode = choice(w("mode"), data.get("mode", "exact"), MODES)
    return Environment.create(
        position=per_axis(w("position"), data.get("position", 0.0), n),
        stiffness=per_axis(w("stiffness"), data.get("stiffness", 1e6), n, lo=0.0),
        damping=per_axis(w("damping"), data.get("damping", 0.0), n, lo=0.0),
        mode=mode, width=number(w("width"), data.get("width", 1e-9), lo=0.0, lo_open=True))


GAIN_BOUNDS = {"pos": dict(lo=0.0, lo_open=True), "nonneg": dict(lo=0.0),
               "unit": dict(lo=0.0, hi=1.0, hi_open=True), "any": {}}


def gains_table(name: str, data: dict, base: Path, gains: Gains) -> Gains:
    """Start gains: ``gains`` (the machine's defaults) with the table's keys or file."""
    _unknown(name, "gains", data, tuple(GAIN_DEFAULTS) + ("file",))
    data = dict(data)
    n = gains.n
    if "file" in data:
        from fsmc.tuning.result import load_gains

        p = _path(_where(name, "gains", "file"), data.pop("file"), base)
        try:
            gains = load_gains(p, n)
        except ValueError as err:
            raise ValueError(f"{_where(name, 'gains', 'file')}: {err}") from None
    specs = Gains.specs()
    fields = {k: per_axis(_where(name, "gains", k), v, n, **GAIN_BOUNDS[specs[k].rule])
              for k, v in data.items()}
    return gains.replace(**fields)


MACHINE_SCENARIO_KEYS = ("horizon", "dt", "n_sub")  # what keeps a catalogue machine's scenario


def machine_scenario(name: str, data: dict, machine) -> Scenario:
    """A catalogue machine's default scenario (`fsmc.Machine.scenario_of`) at the ``horizon``,
    ``dt`` and ``n_sub`` of ``data`` (each defaulting to the machine's own)."""
    w = lambda k: _where(name, "scenario", k)
    sc = machine.scenario
    # the machine's dt as its decimal (a scenario built at JAX's default precision holds
    # 1e-4 s as 9.9999997e-05)
    own_dt = float(np.format_float_positional(np.asarray(sc.dt).item(), unique=True, trim="-")
                   if np.asarray(sc.dt).dtype != np.float32 else
                   np.format_float_positional(np.float32(sc.dt), unique=True, trim="-"))
    dt = number(w("dt"), data.get("dt", own_dt), lo=0.0, lo_open=True)
    horizon = number(w("horizon"), data.get("horizon", round(sc.n_steps * own_dt, 12)),
                     lo=0.0, lo_open=True)
    try:
        whole_samples(f"{w('horizon')}", horizon, dt, minimum=3)
    except ValueError as err:
        raise ValueError(f"{err} (scenario.dt)") from None
    n_sub = data.get("n_sub", int(sc.n_sub))
    if isinstance(n_sub, bool) or not isinstance(n_sub, int) or not 1 <= n_sub <= 1000:
        raise ValueError(f"{w('n_sub')} must be an integer in 1..1000, got {n_sub!r}")
    try:
        return machine.scenario_of(horizon=horizon, dt=dt, n_sub=n_sub)
    except ValueError as err:
        raise ValueError(f"{name}: scenario of machine {machine.name!r}: {err}") from None


def system(name: str, data: dict, base: Path):
    """``(plant, spread, controller, scenario, environment, gains, machine)`` of a study's
    tables; ``machine`` is the `fsmc.Machine` they describe (names, units, defaults)."""
    mt = data.get("machine", {})
    machine = machine_table(name, mt)
    plant, spread, own = plant_table(name, data.get("plant", {}), base, machine)
    n = plant.n
    fm = function_map_table(name, data.get("function_map"), n)
    ct = data.get("controller", {})
    if fm is None and not (isinstance(ct, dict) and "function_map" in ct):
        if own and n != 3:
            raise ValueError(f"{name}: a machine of its own with n = {n} axes needs a role map: "
                             f"[function_map] matrix = an {n}x{n} matrix")
        fm = machine.function_map if not own else catalogue.get("paper").function_map
    controller = controller_table(name, data.get("controller", {}), fm, n,
                                  None if own else machine.roles)
    st = data.get("scenario", {})
    if (not own and machine.name != "paper" and machine.scenario_of is not None
            and isinstance(st, dict) and set(st) <= set(MACHINE_SCENARIO_KEYS)):
        # a catalogue machine's own scenario, at the horizon, dt and n_sub the table changes
        scenario = machine_scenario(name, st, machine)
    elif "scenario" in data or own or machine.name == "paper":
        # the paper's study scenario is the [scenario] table's defaults (1 s of eq. 26's sine)
        scenario = scenario_table(name, st, plant, controller, base)
    else:
        scenario = machine.scenario
    environment = environment_table(name, data.get("environment"), n)
    if environment is None and not own:
        environment = machine.environment
    operator = operator_table(name, data.get("operator"), None if own else machine.operator)
    if operator is not None and not 0 <= operator.axis < n:
        raise ValueError(f"{_where(name, 'operator', 'axis')} is {operator.axis} but the machine "
                         f"has n = {n} axes")
    environment = Environment.combine(environment, operator, n)
    gains = gains_table(name, data.get("gains", {}), base,
                        Gains.create(n) if own else machine.gains)
    from fsmc.rollout.validate import check_roles

    try:  # a force role needs a force loop in the start gains
        check_roles(controller, gains, n)
    except ValueError as err:
        raise ValueError(f"{_where(name, 'controller', 'roles')}: {err}") from None
    if not controller.function_map.is_linear:
        controller.function_map.check_rank_at(scenario.q0)
    axes = _names(name, mt, "axes", n, None if own else machine.axes)
    coords = _names(name, mt, "coordinates", n, None if own else machine.coordinates)
    if own:
        machine = Machine(name="custom", plant=plant, function_map=controller.function_map,
                          gains=gains, scenario=scenario, axes=axes, coordinates=coords,
                          source=f"described by {name}")
    else:
        machine = machine.replace(plant=plant, function_map=controller.function_map, gains=gains,
                                  scenario=scenario, axes=axes or machine.axes,
                                  coordinates=coords or machine.coordinates)
    return plant, spread, controller, scenario, environment, gains, machine
