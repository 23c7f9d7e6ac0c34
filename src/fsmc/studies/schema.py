"""The system a study describes: plant, controller, scenario, environment and start gains,
built from their TOML tables (one schema for `fsmc tune`, `fsmc sweep`, `fsmc reproduce`,
`fsmc analyze` and `fsmc identify`).

Every table and key is optional; absent ones keep the paper's values. Per-leg (or
per-coordinate) values are a number or a list of three. Paths are relative to the study file.

    [plant]                    # any fsmc.Plant field, plus
    mass = [1579.1, 1737.0, 1421.2]   # kg (per leg)
    coulomb = 6.28             # N ...
    spread = 0.1               # tuning ensembles scale mass, friction, gravity by U(1-s, 1+s)
    file = "identified.toml"   # a [plant] table written by `fsmc identify` (keys here override it)

    [controller]               # any fsmc.Controller option
    estimator = "dob_function"
    function_map = [[1, 1, 1], [1, -1, 0], [1, 0, -1]]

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
    space = "legs"             # or "function": values per function coordinate

    [[scenario.disturbance]]   # any number of them, summed; default one white noise
    kind = "white"             # white (held Gaussian), step, or file
    std = 2.0                  # N per leg (space = "legs") or m/s^2 per coordinate ("function")
    hold_time = 1e-3           # s

    [environment]              # a surface under the legs (absent: free motion)
    position = 2e-6            # m
    stiffness = 1e6            # N/m
    damping = 1e3              # N s/m
    mode = "exact"             # or "smooth" (with width, m)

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
from fsmc.model.gains import Gains, paper_gains
from fsmc.model.plant import Plant, paper_plant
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
SPACES = ("legs", "function")
CONTROLLER_KEYS = ("estimator", "reaching", "saturation", "ideal_sensor", "smoothing",
                   "function_map", "force_sensor", "contact_threshold", "dob_discretisation")
SCENARIO_KEYS = ("dt", "horizon", "n_sub", "q0", "qd0", "force_reference", "reference",
                 "disturbance")
ENVIRONMENT_KEYS = ("position", "stiffness", "damping", "mode", "width")
SYSTEM_KEYS = {"plant": None, "controller": CONTROLLER_KEYS, "scenario": SCENARIO_KEYS,
               "environment": ENVIRONMENT_KEYS, "gains": None}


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


def per_leg(where: str, v, **bounds) -> list[float]:
    """A number or a list of three numbers, as three floats."""
    vals = v if isinstance(v, list) else [v]
    if len(vals) not in (1, 3):
        raise ValueError(f"{where} must be a number or a list of 3 numbers, got {v!r}")
    out = [number(where, x, **bounds) for x in vals]
    return out * 3 if len(out) == 1 else out


def _path(where: str, v, base: Path) -> Path:
    if not isinstance(v, str) or not v:
        raise ValueError(f"{where} must be a file name (a string), got {v!r}")
    p = (base / v) if not Path(v).is_absolute() else Path(v)
    if not p.is_file():
        raise ValueError(f"{where}: file {str(p)!r} does not exist")
    return p


# --- plant ---------------------------------------------------------------------------------

PLANT_BOUNDS = {"pos": dict(lo=0.0, lo_open=True), "nonneg": dict(lo=0.0), "any": {}}


def plant_table(name: str, data: dict, base: Path) -> tuple[Plant, float]:
    """The plant and the ensemble spread of a [plant] table."""
    specs = Plant.specs()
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
    fields = {}
    for key, v in data.items():
        sp, where = specs[key], _where(name, "plant", key)
        bounds = PLANT_BOUNDS[sp.rule]
        fields[key] = per_leg(where, v, **bounds) if sp.shape == (3,) else number(where, v, **bounds)
    return paper_plant().replace(**fields), spread


# --- controller ----------------------------------------------------------------------------


def controller_table(name: str, data: dict) -> Controller:
    _unknown(name, "controller", data, CONTROLLER_KEYS)
    kw = dict(data)
    if "function_map" in kw:
        m = kw["function_map"]
        if (not isinstance(m, list) or len(m) != 3
                or not all(isinstance(r, list) and len(r) == 3 for r in m)):
            raise ValueError(f"{_where(name, 'controller', 'function_map')} must be a 3x3 matrix "
                             f"(a list of three lists of three numbers), got {m!r}")
        for r in m:
            for x in r:
                number(_where(name, "controller", "function_map"), x)
        try:
            kw["function_map"] = FunctionMap.linear(m)
        except ValueError as err:
            raise ValueError(f"{_where(name, 'controller', 'function_map')}: {err}") from None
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


def _reference(name: str, data: dict, horizon: float, dt: float, fm, base: Path):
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
            raise ValueError(f"{where}.path: the record has no q_ref columns (q_ref1..q_ref3)")
        if rec["n"] != round(horizon / dt):
            raise ValueError(f"{where}.path: the record has {rec['n']} samples, the horizon "
                             f"{horizon!r} s needs {round(horizon / dt)}")
        q = rec["q_ref"]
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
            ref = build(horizon, dt, **kw)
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
    """(deterministic f_dis (N, 3), white-noise std, hold samples, mix (3, 3))."""
    items = data if isinstance(data, list) else [data]
    f_dis = np.zeros((n, 3))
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
            std = per_leg(f"{where}.std", kw["std"], lo=0.0)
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
            mag = per_leg(f"{where}.magnitude", kw["magnitude"])
            t0 = number(f"{where}.time", kw["time"], lo=0.0)
            f_dis[int(math.ceil(t0 / dt - 1e-9)):] += to_force(np.asarray(mag))
        elif kind == "file":
            from fsmc.identification.records import read_record

            rec = read_record(_path(f"{where}.path", kw["path"], base), dt=dt)
            if "f_dis" not in rec or rec["n"] != n:
                raise ValueError(f"{where}.path: needs f_dis1..f_dis3 columns of {n} samples")
            f_dis += to_force(rec["f_dis"])
    if white is None:
        white = (0.0, 1, np.eye(3))
    return f_dis, white


def scenario_table(name: str, data: dict, plant: Plant, controller: Controller,
                   base: Path) -> Scenario:
    _unknown(name, "scenario", data, SCENARIO_KEYS)
    w = lambda k: _where(name, "scenario", k)
    dt = number(w("dt"), data.get("dt", 1e-4), lo=0.0, lo_open=True)
    horizon = number(w("horizon"), data.get("horizon", 1.0), lo=0.0, lo_open=True)
    try:
        n = whole_samples(f"{w('horizon')} =", horizon, dt, minimum=3)
    except ValueError as err:
        raise ValueError(f"{err} (scenario.dt)") from None
    n_sub = data.get("n_sub", 1)
    if isinstance(n_sub, bool) or not isinstance(n_sub, int) or not 1 <= n_sub <= 1000:
        raise ValueError(f"{w('n_sub')} must be an integer in 1..1000, got {n_sub!r}")
    fm = controller.function_map
    ref = _reference(name, data.get("reference", {}), horizon, dt, fm, base)
    f_dis, (std, hold, mix) = _disturbances(name, data.get("disturbance", {}), n, dt, plant, fm, base)
    f_ref = np.zeros((n, 3)) + per_leg(w("force_reference"), data.get("force_reference", 0.0))
    q0 = per_leg(w("q0"), data["q0"]) if "q0" in data else None
    qd0 = per_leg(w("qd0"), data["qd0"]) if "qd0" in data else None
    sc = Scenario.from_reference(ref, dt, f_dis=f_dis, f_ref=f_ref, n_sub=n_sub, q0=q0, qd0=qd0)
    return sc.replace(dis_std=std, dis_mix=mix, dis_hold=hold)


# --- environment and gains -----------------------------------------------------------------


def environment_table(name: str, data: dict | None) -> Environment | None:
    if data is None:
        return None
    _unknown(name, "environment", data, ENVIRONMENT_KEYS)
    w = lambda k: _where(name, "environment", k)
    mode = choice(w("mode"), data.get("mode", "exact"), MODES)
    return Environment.create(
        position=per_leg(w("position"), data.get("position", 0.0)),
        stiffness=per_leg(w("stiffness"), data.get("stiffness", 1e6), lo=0.0),
        damping=per_leg(w("damping"), data.get("damping", 0.0), lo=0.0),
        mode=mode, width=number(w("width"), data.get("width", 1e-9), lo=0.0, lo_open=True))


GAIN_BOUNDS = {"pos": dict(lo=0.0, lo_open=True), "nonneg": dict(lo=0.0),
               "unit": dict(lo=0.0, hi=1.0, hi_open=True), "any": {}}


def gains_table(name: str, data: dict, base: Path) -> Gains:
    _unknown(name, "gains", data, tuple(GAIN_DEFAULTS) + ("file",))
    data = dict(data)
    gains = paper_gains()
    if "file" in data:
        from fsmc.tuning.result import load_gains

        p = _path(_where(name, "gains", "file"), data.pop("file"), base)
        try:
            gains = load_gains(p)
        except ValueError as err:
            raise ValueError(f"{_where(name, 'gains', 'file')}: {err}") from None
    specs = Gains.specs()
    fields = {k: per_leg(_where(name, "gains", k), v, **GAIN_BOUNDS[specs[k].rule])
              for k, v in data.items()}
    return gains.replace(**fields)


def system(name: str, data: dict, base: Path):
    """``(plant, spread, controller, scenario, environment, gains)`` of a study's tables."""
    plant, spread = plant_table(name, data.get("plant", {}), base)
    controller = controller_table(name, data.get("controller", {}))
    scenario = scenario_table(name, data.get("scenario", {}), plant, controller, base)
    environment = environment_table(name, data.get("environment"))
    gains = gains_table(name, data.get("gains", {}), base)
    if not controller.function_map.is_linear:
        controller.function_map.check_rank_at(scenario.q0)
    return plant, spread, controller, scenario, environment, gains
