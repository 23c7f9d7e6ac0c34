"""Declarative tuning studies: a TOML file (read with `tomllib`) that fixes everything a
tuning run needs, so that a study is a file users can diff, share and rerun.

A study describes the system ([plant], [controller], [scenario], [environment], [gains]: see
`fsmc.studies.schema`, which builds them) and the tuning run ([tune], below).
Every key is optional and defaults to the value below (the paper setting); an unknown table
or key, or a value of the wrong type or range, raises `ValueError` naming it
(``study.tune.steps: ...``) before anything is simulated.

    [tune]                     # fsmc.tune (defaults: fsmc.tuning.search.DEFAULTS)
    params = ["C", "D", "g", "g_v"]
    per_coordinate = []        # of params, those tuned per coordinate (three values each)
    objective = "rms_error"    # a metric, or a list of metrics with `weights`
    weights = [1.0]            # (optional) one weight per objective metric
    risk = "mean"              # "mean", "max", "cvar:ALPHA"
    ensemble = 8
    holdout = 16
    simulations = 4000         # the budget: every rollout the tuner spends
    steps = 100                # (optional) at most this many gradient steps
    estimator = "blended"      # "blended", "pathwise", "spsa" or "none" (CMA-ES only)
    baselines = ["random"]     # run at the same budget: "random", "cmaes", "tpe"
    pareto = false             # also tune the error / RMS force front (fsmc.tune_pareto)
    constraints = {}           # e.g. { peak_sensitivity = 2.0 } (fsmc.tuning.constraints)
    seed = 0
    checkpoint_every = 20      # evaluations between checkpoints

`tune.seed` must lie in 0 .. 2**32 - 1, the range of a PRNG key's seed (larger seeds would
wrap around to the same key). Integers beyond 64 bits are refused everywhere.

Before anything runs, `estimate` sizes the study from its keys (simulations, ensemble,
holdout, baselines and the samples per rollout, horizon / dt): the memory of the rollouts
that run at once (the largest batch: a random-search chunk of 64 gain sets x ensemble, the
selection of up to 8 candidates x 16 members, the held-out keys; 4 KiB + 16 bytes per sample
each) and of the scenario and the figures' trajectories (1 KiB per sample), and the time of
every rollout (the tuner's and each baseline's budget, the Pareto front's, the held-out runs)
at `THROUGHPUT` = 5e6 simulated samples per second (a conservative single-core rate). A
study above `LIMITS` (16 GiB of memory, 24 hours) is refused with a message naming the key
that drives the estimate and the estimate itself.

Example:
    >>> from fsmc import study
    >>> st = study.load("tuning/paper.toml", steps=10)
    >>> res = fsmc.tune(**st.tune_kwargs())
"""

from __future__ import annotations

import dataclasses
import math
import stat
import tomllib
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fsmc.model.controller import Controller
from fsmc.studies.schema import system

DEFAULT_STUDY = Path(__file__).resolve().parents[1] / "studies" / "paper.toml"  # package data
SEED_MAX = 2**32 - 1  # jax.random.key(seed) wraps seeds beyond 32 bits (without x64)
INT_MAX = 2**63 - 1  # no key needs more; larger integers are refused, not overflowed
MAX_STUDY_BYTES = 1 << 20  # a study file is a few hundred bytes; refuse anything above 1 MiB
LIMITS = {"memory_bytes": 16 * 2**30, "seconds": 24 * 3600.0}
THROUGHPUT = 5e6  # simulated samples per second assumed by `estimate`
RANDOM_CHUNK = 64  # gain sets per random-search batch

_num = (int, float)
# table -> key -> (default, allowed python types, check or None)
def _tune_schema():
    from fsmc.tuning.search import DEFAULTS as D

    return {
        "params": (list(D["params"]), (list,), None),
        "per_coordinate": ([], (list,), None),
        "objective": (D["objective"], (str, list), None),
        "weights": (None, (list,), None),
        "risk": (D["risk"], (str,), None),
        "ensemble": (D["ensemble"], (int,), lambda v: v >= 1),
        "holdout": (D["holdout"], (int,), lambda v: v >= 1),
        "simulations": (D["simulations"], (int,), lambda v: v >= 1),
        "steps": (None, (int,), lambda v: v >= 0),
        "estimator": (D["estimator"], (str,), None),
        "baselines": (["random"], (list,), None),
        "pareto": (False, (bool,), None),
        "constraints": ({}, (dict,), None),
        "seed": (0, (int,), lambda v: 0 <= v <= SEED_MAX),
        "checkpoint_every": (D["checkpoint_every"], (int,), lambda v: v >= 1),
    }


# table -> key -> (default, allowed python types, check or None)
SCHEMA: dict[str, dict[str, tuple[Any, tuple, Any]]] = {"tune": _tune_schema()}

SYSTEM_TABLES = ("machine", "plant", "function_map", "controller", "scenario", "environment",
                 "operator", "gains")
# command-line overrides -> (table, key)
OVERRIDES = {"steps": ("tune", "steps"), "horizon": ("scenario", "horizon"),
             "seed": ("tune", "seed"), "simulations": ("tune", "simulations"),
             "baselines": ("tune", "baselines"), "pareto": ("tune", "pareto")}


def _typename(types: tuple) -> str:
    if types == _num:
        return "a number"
    names = {int: "an integer", str: "a string", bool: "a boolean (true/false)", list: "a list", dict: "a table"}
    return " or ".join(names.get(t, t.__name__) for t in types)


RANGES = {("tune", "seed"): f"0 <= seed <= 2**32 - 1 = {SEED_MAX}, the PRNG key's range"}


def _check_value(where: str, value, types: tuple, check, expected: str | None = None) -> None:
    ok_type = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok_type:
        raise ValueError(f"{where} must be {_typename(types)}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{where} must be finite, got {value!r}")
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > INT_MAX:
        raise ValueError(f"{where} is out of range: an integer of {len(str(abs(value)))} digits "
                         "(integers must fit in 64 bits)")
    if check is not None and not check(value):
        raise ValueError(f"{where} is out of range: {value!r}"
                         + (f"; expected {expected}" if expected else ""))


@dataclasses.dataclass(frozen=True, eq=False)
class Study:
    """A validated study: the system it describes and ``values[table][key]`` of its tuning
    tables with every default filled in; ``tables`` holds the system tables as given."""

    name: str
    values: dict
    tables: dict
    built: tuple  # (plant, spread, controller, scenario, environment, gains0, machine)

    def plant(self):
        return self.built[0]

    @property
    def spread(self) -> float:
        return self.built[1]

    def controller(self) -> Controller:
        return self.built[2]

    def scenario(self):
        return self.built[3]

    def environment(self):
        return self.built[4]

    def gains0(self):
        return self.built[5]

    def machine(self):
        """The `fsmc.Machine` the study describes (its names and units too)."""
        return self.built[6]

    def settings(self) -> dict:
        """Everything the study fixes, as plain data (for reports and resume checks)."""
        return {**self.tables, **self.values}

    def params(self) -> dict:
        """The tuned gains and their modes (`fsmc.tuning.space`)."""
        t = self.values["tune"]
        return {p: "per_coordinate" if p in t["per_coordinate"] else "shared" for p in t["params"]}

    def common_kwargs(self) -> dict:
        """Arguments shared by `fsmc.tune` and `fsmc.random_search`."""
        t = self.values["tune"]
        return dict(plant=self.plant(), gains0=self.gains0(), scenario=self.scenario(),
                    controller=self.controller(), environment=self.environment(),
                    params=self.params(), objective=t["objective"], weights=t["weights"],
                    risk=t["risk"], ensemble=t["ensemble"], plant_spread=float(self.spread),
                    key=jax.random.key(t["seed"]), holdout=t["holdout"],
                    constraints=dict(t["constraints"]) or None)

    def tune_kwargs(self, *, checkpoint_dir=None, progress: bool = True) -> dict:
        t = self.values["tune"]
        return dict(self.common_kwargs(), simulations=t["simulations"], steps=t["steps"],
                    estimator=t["estimator"], checkpoint_every=t["checkpoint_every"],
                    checkpoint_dir=checkpoint_dir, progress=progress)


def from_dict(data: dict, name: str = "study", base: Path | None = None, **overrides) -> Study:
    """Validate a study given as nested dicts (what `tomllib` returns), with overrides
    (``steps``, ``horizon``, ``seed``) applied; every default filled in. ``base``: the folder
    relative paths in the study refer to (default: the working directory)."""
    if not isinstance(data, dict):
        raise ValueError(f"{name}: a study is a table of tables, got {type(data).__name__}")
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for table in data:
        if table in SYSTEM_TABLES:
            continue
        if table not in SCHEMA:
            raise ValueError(f"{name}: unknown table [{table}]; known tables: "
                             f"{', '.join(SYSTEM_TABLES + tuple(SCHEMA))}")
        if not isinstance(data[table], dict):
            raise ValueError(f"{name}: [{table}] must be a table, got {data[table]!r}")
        for key in data[table]:
            if key not in SCHEMA[table]:
                raise ValueError(f"{name}: unknown key {table}.{key}; known keys in [{table}]: "
                                 f"{', '.join(SCHEMA[table])}")
    values = {table: {key: data.get(table, {}).get(key, spec[0]) for key, spec in keys.items()}
              for table, keys in SCHEMA.items()}
    for flag, v in overrides.items():
        if flag not in OVERRIDES:
            raise ValueError(f"unknown study override {flag!r}; choose from {tuple(OVERRIDES)}")
        if v is not None:
            table, key = OVERRIDES[flag]
            if table in SYSTEM_TABLES:
                if not isinstance(data.get(table, {}), dict):
                    raise ValueError(f"{name}: [{table}] must be a table")
                data[table] = {**data.get(table, {}), key: v}
            else:
                values[table][key] = v
    for table, keys in SCHEMA.items():
        for key, (default, types, check) in keys.items():
            v = values[table][key]
            if v is None and default is None:
                continue
            _check_value(f"{name}: {table}.{key}", v, types, check, RANGES.get((table, key)))
    # Checks that need the library's own vocabulary: let the constructors speak, with the key.
    t = values["tune"]
    for key in ("params",) + (("objective",) if isinstance(t["objective"], list) else ()):
        if not t[key] or not all(isinstance(p, str) for p in t[key]):
            raise ValueError(f"{name}: tune.{key} must be a non-empty list of names, got {t[key]!r}")
    for key in ("per_coordinate", "baselines"):
        if not all(isinstance(p, str) for p in t[key]):
            raise ValueError(f"{name}: tune.{key} must be a list of names, got {t[key]!r}")
    extra = [p for p in t["per_coordinate"] if p not in t["params"]]
    if extra:
        raise ValueError(f"{name}: tune.per_coordinate: {extra} are not in tune.params {t['params']}")
    if len(set(t["params"])) != len(t["params"]):
        raise ValueError(f"{name}: tune.params has duplicates: {t['params']}")
    tables = {t_: data[t_] for t_ in SYSTEM_TABLES if t_ in data}
    _check_size(name, values, _samples(name, tables.get("scenario", {}), tables.get("machine")))
    built = system(name, tables, Path.cwd() if base is None else Path(base))
    g0 = built[5]
    # log space: a per-coordinate gain needs every value > 0; a shared one scales its
    # positive values by one factor (zeros stay zero) and needs one > 0
    zero = [p for p in t["params"] if p in g0.specs() and p != "alpha"
            and (float(getattr(g0, p).max()) <= 0 if p not in t["per_coordinate"]
                 else float(getattr(g0, p).min()) <= 0)]
    if zero:
        where = ", ".join(f"gains.{p} = {getattr(g0, p).tolist()}" for p in zero)
        raise ValueError(f"{name}: tune.params: {zero} are 0 in the start gains ({where}) and "
                         "cannot be tuned in log space; give them a positive start value")
    if t["weights"] is not None and not all(isinstance(w, _num) and not isinstance(w, bool)
                                            for w in t["weights"]):
        raise ValueError(f"{name}: tune.weights must be a list of numbers, got {t['weights']!r}")
    from fsmc.tuning.objectives import make_objective, parse_risk
    from fsmc.tuning.baselines import check_methods
    from fsmc.tuning.search import ESTIMATORS
    from fsmc.model.gains import TUNABLE

    for key, fn in (("objective", lambda: make_objective(t["objective"], t["weights"])),
                    ("risk", lambda: parse_risk(t["risk"]))):
        try:
            fn()
        except ValueError as err:
            raise ValueError(f"{name}: tune.{key}: {err}") from None
    bad = [p for p in t["params"] if p not in TUNABLE]
    if bad:
        raise ValueError(f"{name}: tune.params: {bad} not tunable; choose from {TUNABLE}")
    from fsmc.tuning.search import min_simulations

    need = min_simulations(len(t["params"]), t["ensemble"])
    if t["simulations"] < need:
        raise ValueError(f"{name}: tune.simulations = {t['simulations']} is too small for one "
                         f"generation of the tuner's global stage with tune.ensemble = "
                         f"{t['ensemble']}; give at least {need}")
    from fsmc.tuning import constraints as cons

    try:
        cons.parse(t["constraints"])
    except ValueError as err:
        raise ValueError(f"{name}: tune.{err}") from None
    if t["estimator"] not in ESTIMATORS:
        raise ValueError(f"{name}: tune.estimator must be one of {ESTIMATORS}, got {t['estimator']!r}")
    try:
        methods = check_methods(t["baselines"])
    except ValueError as err:
        raise ValueError(f"{name}: tune.baselines: {err}") from None
    from fsmc.tuning.baselines import first_evaluation

    for m in methods:
        if t["simulations"] < first_evaluation(m, t["ensemble"]):
            raise ValueError(f"{name}: tune.simulations = {t['simulations']} is too small for the "
                             f"{m} baseline's first evaluation with tune.ensemble = "
                             f"{t['ensemble']}; give at least {first_evaluation(m, t['ensemble'])}")
    for w in t["weights"] or ():
        if isinstance(w, float) and not math.isfinite(w) or abs(w) > INT_MAX:
            raise ValueError(f"{name}: tune.weights must be finite numbers, got {t['weights']!r}")
    return Study(name, values, tables, built)


def _samples(name: str, scenario: dict, machine=None) -> float:
    """Samples per rollout, horizon / dt, from a [scenario] table (checked numbers only; the
    system tables' own checks follow); where a catalogue machine keeps its own scenario
    (`fsmc.studies.schema.MACHINE_SCENARIO_KEYS`), its horizon and dt are the defaults."""
    from fsmc.studies.schema import MACHINE_SCENARIO_KEYS, number

    if not isinstance(scenario, dict):
        raise ValueError(f"{name}: [scenario] must be a table, got {scenario!r}")
    horizon0, dt0 = 1.0, 1e-4
    label = machine.get("name") if isinstance(machine, dict) else None
    if isinstance(label, str) and label != "paper" and set(scenario) <= set(MACHINE_SCENARIO_KEYS):
        from fsmc import machines

        if label in machines.names() and machines.get(label).scenario_of is not None:
            sc = machines.get(label).scenario
            dt0 = float(np.asarray(sc.dt))
            horizon0 = sc.n_steps * dt0
    dt = number(f"{name}: scenario.dt", scenario.get("dt", dt0), lo=0.0, lo_open=True)
    horizon = number(f"{name}: scenario.horizon", scenario.get("horizon", horizon0), lo=0.0,
                     lo_open=True)
    return horizon / dt


# ---------------------------------------------------------------- size estimates

def human_bytes(b: float) -> str:
    return f"{b / 2**30:.3g} GiB" if b >= 2**30 else f"{b / 2**20:.3g} MiB"


def _human_seconds(t: float) -> str:
    for unit, size in (("days", 86400.0), ("hours", 3600.0), ("minutes", 60.0)):
        if t >= 2 * size:
            return f"{t / size:.3g} {unit}"
    return f"{t:.3g} s"


def estimate(values: dict, samples: float = 1e4) -> dict:
    """Memory and time a study needs, from its sizes (see the module docstring):
    ``{"memory_bytes", "seconds", "samples", "memory": [...], "time": [...]}``, where the
    lists hold ``(amount, what, keys)`` terms (``keys``: the study keys that drive it)."""
    t = values["tune"]
    n = max(1.0, float(samples))  # samples per rollout
    E, H, S = (float(t[k]) for k in ("ensemble", "holdout", "simulations"))
    B = float(len(t["baselines"]))
    N = "scenario.horizon"  # stands for the samples per rollout, horizon / dt
    at_once = [(RANDOM_CHUNK * E, f"random-search chunks of {RANDOM_CHUNK} x tune.ensemble",
                ("tune.ensemble", N)),
               (8.0 * 16.0, "the selection (8 candidates x 16 members)", (N,)),
               (2.0 * H, "the held-out keys (tune.holdout, two gain sets)", ("tune.holdout", N))]
    most = max(at_once, key=lambda r: r[0])
    memory = [
        (most[0] * (4096.0 + 16.0 * n), f"the rollouts run at once ({most[1]})", most[2]),
        (1024.0 * n, "the scenario and the figures' trajectories", (N,)),
        (8.0 * S, "the evaluation log (tune.simulations)", ("tune.simulations",)),
    ]
    runs = [(S, "the tuner's budget", ("tune.simulations", N)),
            (B * S, "the baselines' budgets", ("tune.baselines", "tune.simulations", N))]
    if t["pareto"]:
        runs.append((4 * S, "the Pareto front (4 x tune.simulations)", ("tune.simulations", N)))
    time_terms = [(r * n / THROUGHPUT, what, keys) for r, what, keys in runs]
    time_terms.append((2 * (B + 2) * H * n / THROUGHPUT, "the held-out runs", ("tune.holdout", N)))
    time_terms.append((1e-3 * S / 8 * (1 + B), "dispatching batches", ("tune.simulations",)))
    samples = (sum(r for r, _, _ in runs) + 2 * (B + 2) * H) * n
    return {"memory_bytes": sum(m for m, _, _ in memory), "seconds": sum(x for x, _, _ in time_terms),
            "samples": samples, "memory": memory, "time": time_terms}


def _lead_key(values: dict, keys: tuple, samples: float) -> tuple[str, object]:
    """Of ``keys``, the one furthest above its default, and its value."""
    def ratio(k):
        if k == "scenario.horizon":
            return samples / 1e4
        table, key = k.split(".")
        v, d = values[table][key], SCHEMA[table][key][0]
        return (len(v) / max(1, len(d))) if isinstance(v, list) else float(v) / max(1.0, float(d))
    k = max(keys, key=ratio)
    if k == "scenario.horizon":
        return ("scenario.horizon / scenario.dt", f"{samples:.4g} samples per rollout")
    table, key = k.split(".")
    return k, values[table][key]


def _check_size(name: str, values: dict, samples: float) -> None:
    est = estimate(values, samples)
    for total, terms, limit, fmt, what in (
            (est["memory_bytes"], est["memory"], LIMITS["memory_bytes"], human_bytes, "of memory"),
            (est["seconds"], est["time"], LIMITS["seconds"], _human_seconds,
             f"at {THROUGHPUT:.0e} simulated samples per second")):
        if total > limit:
            amount, part, keys = max(terms, key=lambda r: r[0])
            key, value = _lead_key(values, keys, samples)
            raise ValueError(f"{name}: {key} = {value} makes the study too large: {part} would "
                             f"take about {fmt(amount)} {what} ({fmt(total)} in all; the limit "
                             f"is {fmt(limit)}, fsmc.study.LIMITS); lower {key.split(' ')[0]}")


def shipped(path: str | Path) -> Path:
    """``path``, or the study of that name shipped in the package (``fsmc/studies/<name>.toml``,
    e.g. ``"bilateral"``) when no such file exists and the name has no folder."""
    p = Path(path)
    if not p.exists() and p.parent == Path(".") and p.suffix in ("", ".toml"):
        candidate = DEFAULT_STUDY.parent / f"{p.stem}.toml"
        if candidate.is_file():
            return candidate
    return p


def load(path: str | Path | None = None, **overrides) -> Study:
    """Read and validate a study TOML file (default: the paper study shipped in the package,
    ``fsmc/studies/paper.toml``)."""
    if path is None:
        path = DEFAULT_STUDY
    if not isinstance(path, (str, Path)):
        raise ValueError(f"study must be a path to a .toml file or the name of a shipped study, "
                         f"got {type(path).__name__} {path!r}")
    path = shipped(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        raise ValueError(f"study file {str(path)!r} does not exist") from None
    except OSError as err:
        raise ValueError(f"study file {str(path)!r} cannot be read: {err.strerror or err}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ValueError(f"study {str(path)!r} is a folder, not a study file (give a .toml file)")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"study {str(path)!r} is not a regular file")
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_STUDY_BYTES + 1)
    except OSError as err:
        raise ValueError(f"study file {str(path)!r} cannot be read: {err.strerror or err}") from None
    if len(raw) > MAX_STUDY_BYTES:
        raise ValueError(f"study {path}: larger than {MAX_STUDY_BYTES} bytes; not a study file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"study {path}: not UTF-8 text (byte {raw[err.start]:#04x} at offset "
                         f"{err.start})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"study {path}: not valid TOML ({err})") from None
    return from_dict(data, name=str(path), base=path.parent, **overrides)


# `fsmc.load_gains` of a study file: its start gains (the tuning layer reads no study itself)
from fsmc.tuning.result import register_study_reader  # noqa: E402

register_study_reader(SYSTEM_TABLES + tuple(SCHEMA), lambda path: load(path).gains0())
