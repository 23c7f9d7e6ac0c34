"""Property-based fuzzing of studies (hypothesis, derandomised: the same cases on every run).

A valid tiny study is mutated (a key set to any value: huge, negative, NaN, infinite, of the
wrong type, a list, a table; unknown keys and tables; a table replaced by a value) and given
to `fsmc.study.from_dict`, to `fsmc tune` as a TOML file (the run itself stubbed out: the
checks come before it), and random bytes are given as a study file. Every case must end in a
`ValueError` naming a mutated key (or one it is checked against), a clean exit 2 with that
name, or a study that holds exactly the values given and builds a valid tuning run.
"""

import json
import math
import os

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import fsmc
from fsmc.app import cli, jobs
from fsmc.tuning import search as search_mod
from fsmc.studies import schema as system
from fsmc.studies import study

BASE = {"scenario": {"horizon": 0.02},
        "tune": {"ensemble": 2, "holdout": 2, "simulations": 200}}
# keys checked against each other: an error may name the partner
RELATED = {"scenario.dt": {"scenario.disturbance", "scenario.horizon", "scenario.reference"},
           "scenario.horizon": {"scenario.dt", "scenario.reference"},
           "scenario.reference.kind": {"scenario.reference"},
           "tune.per_coordinate": {"tune.params"},
           "tune.simulations": {"tune.ensemble"}, "tune.ensemble": {"tune.simulations"},
           "tune.params": {"[gains]", "tune.simulations", "tune.per_coordinate"},
           "tune.weights": {"tune.objective"}, "tune.objective": {"tune.weights"},
           }
SYSTEM = {"plant": tuple(fsmc.Plant.specs()) + ("spread",),
          "controller": system.CONTROLLER_KEYS,
          "scenario": ("dt", "horizon", "n_sub", "q0", "qd0", "force_reference"),
          "scenario.reference": ("kind", "amplitude", "frequency", "phase", "space"),
          "environment": system.ENVIRONMENT_KEYS, "gains": tuple(fsmc.Gains.specs())}
TABLES = dict(SYSTEM, **{t: tuple(keys) for t, keys in study.SCHEMA.items()})
KEYS = [(t, k) for t, keys in TABLES.items() for k in keys]
WORDS = ["spsa", "pathwise", "mean", "max", "cvar:0.9", "cvar:2", "rms_error", "effort",
         "chattering", "dob_robot", "dob_function", "previous", "none", "hard", "smooth",
         "linear", "power", "C", "D", "g", "g_v", "alpha", "Gamma", "Q", "rho", ""]
NAME = st.from_regex(r"[a-z_]{1,8}", fullmatch=True)

SCALAR = st.one_of(
    st.booleans(),
    st.sampled_from([0, 1, -1, 2, 3, 7, 16, 2**31, 2**32, 2**32 - 1, 2**63, 2**64, 10**12,
                     -(2**70)]),
    st.integers(-10**6, 10**6),
    st.sampled_from([0.0, -0.0, 1e-4, 5e-4, 1e-3, 0.02, 0.5, 1.0, 1.5, 100.0, 1e6, 1e300, 1e-300,
                     math.nan, math.inf, -math.inf]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(WORDS),
    st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=6),
)
VALUE = st.one_of(SCALAR, st.lists(SCALAR, max_size=4), st.lists(st.sampled_from(WORDS), max_size=5),
                  st.dictionaries(NAME, SCALAR, max_size=2))

# values near and on the edges of each key's valid range
PLAUSIBLE = {
    "horizon": [1e-4, 0.01, 0.02, 0.05, 5e-5, 3e-4], "dt": [1e-4, 5e-4, 1e-3, 2e-4, 3e-4],
    "amplitude": [0.0, 1e-6, 2e-6, 1e-3, [1e-6, 0.0, 2e-6]], "frequency": [0.0, 1.0, 50.0],
    "phase": [0.0, 1.5], "space": ["legs", "function"],
    "kind": ["sine", "step", "ramp", "multisine", "min_jerk", "file"],
    "n_sub": [1, 2, 5, 0], "q0": [0.0, [1e-6, 0.0, 0.0]], "qd0": [0.0, [1e-6, 0.0, 0.0]],
    "force_reference": [0.0, [1.0, 0.0, 0.0]], "spread": [0.0, 0.1, 0.5, 0.999],
    "mass": [1.0, 1500.0, [1000.0, 1500.0, 2000.0]], "mass_nominal": [1500.0, 1.0],
    "viscous": [0.0, 100.0], "coulomb": [0.0, 6.0], "v_s": [1e-5, 1e-3],
    "gravity_load": [0.0, 1.6, -2.0], "force_limit": [10.0, 300.0], "quantum": [0.0, 1e-8, 2e-8],
    "pos_noise": [0.0, 1e-9], "smoothing": [1e-8, 1e-6], "contact_threshold": [0.0, 0.05, 2.0],
    "force_sensor": ["ideal", "observer"], "dob_discretisation": ["sampled", "exact"],
    "delay": [0, 1, 3, 64, 65, -1, 1.5], "sensor_location": ["motor", "load", "shaft"],
    "roles": [["motion", "motion", "motion"], ["motion", "motion", "force"], ["force"],
              ["motion", "speed", "force"], "motion"],
    "function_map": [[[1, 1, 1], [1, -1, 0], [1, 0, -1]], [[1, 1, 1], [1, 1, 1], [0, 0, 1]]],
    "position": [0.0, 1e-6], "stiffness": [0.0, 1e6], "damping": [0.0, 1e3],
    "mode": ["exact", "smooth"], "width": [1e-9, 1e-8],
    "C": [30.0, 1e3, [30.0, 40.0, 50.0]], "Q": [1.0, 2.0], "D": [50.0, 0.0], "rho": [50.0],
    "alpha": [0.5, 0.9, 0.0], "g": [500.0, 2000.0], "g_v": [1000.0], "Gamma": [0.0, 1e-6],
    "K_f": [0.0, 1e-4],
    "estimator": ["previous", "dob_function", "dob_robot", "none"],
    "reaching": ["linear", "power"], "saturation": ["smooth", "hard"], "ideal_sensor": [True, False],
    "params": [["C"], ["C", "D"], ["g", "g_v", "rho"], ["alpha", "Q"], ["C", "D", "g", "g_v"]],
    "objective": ["rms_error", "max_error", "effort", "chattering", ["rms_error", "effort"]],
    "weights": [[1.0], [1.0, 0.1], [2]], "risk": ["mean", "max", "cvar:0.5", "cvar:0.99"],
    "ensemble": [1, 2, 3, 8], "holdout": [1, 2, 16], "steps": [0, 1, 6, 150],
    "simulations": [1, 50, 200, 4000, 10**6], "per_coordinate": [[], ["C"], ["g"], ["Q"]],
    "baselines": [[], ["random"], ["cmaes", "tpe"], ["random", "random"], ["bogus"]],
    "pareto": [True, False],
    "constraints": [{}, {"peak_sensitivity": 2.0}, {"ms": 2.0}, {"phase_margin": -5.0}], "seed": [0, 1, 2**32 - 1], "checkpoint_every": [1, 5, 100],
}

MUTATION = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(KEYS), VALUE),
    st.sampled_from(KEYS).flatmap(lambda tk: st.tuples(
        st.just("set"), st.just(tk), st.sampled_from(PLAUSIBLE[tk[1]]))),
    st.sampled_from(KEYS).flatmap(lambda tk: st.tuples(
        st.just("set"), st.just(tk), st.sampled_from(PLAUSIBLE[tk[1]]))),
    st.tuples(st.just("unknown_key"), st.sampled_from(list(TABLES)), NAME, SCALAR),
    st.tuples(st.just("unknown_table"), NAME),
    st.tuples(st.just("table_value"), st.sampled_from([t for t in TABLES if "." not in t]), SCALAR),
)
FUZZ = dict(derandomize=True, deadline=None, database=None,
            suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
STUDY_EXAMPLES, CLI_EXAMPLES, BYTES_EXAMPLES = 250, 50, 100


def _table(data, table):
    """The (nested) dict of a dotted table name, created as needed."""
    node = data
    for part in table.split("."):
        if not isinstance(node.get(part, {}), dict):
            node[part] = {}
        node = node.setdefault(part, {})
    return node


def _apply(mutations):
    data = json.loads(json.dumps(BASE))
    names, set_values = set(), {}
    for m in mutations:
        if m[0] == "set":
            (table, key), value = m[1], m[2]
            _table(data, table)[key] = value
            names.add(f"{table}.{key}")
            set_values[(table, key)] = value
        elif m[0] == "unknown_key":
            if m[2] in TABLES[m[1]] or m[2] in ("reference", "disturbance"):
                continue
            _table(data, m[1])[m[2]] = m[3]
            names.add(f"{m[1]}.{m[2]}")
        elif m[0] == "unknown_table":
            if m[1] in TABLES:
                continue
            data[m[1]] = {}
            names.add(f"[{m[1]}]")
        else:
            data[m[1]] = m[2]
            names.add(f"[{m[1]}] must be a table")
            set_values = {k: v for k, v in set_values.items() if k[0] != m[1]}
    return data, names, set_values


def _named(msg: str, names: set) -> bool:
    wanted = set(names)
    for n in names:
        wanted |= RELATED.get(n, set())
    return any(n in msg for n in wanted)


def _same(a, b) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def _accepted(st_, data, set_values):
    """A study that loads holds exactly the values given and builds a valid tuning run."""
    for (table, key), value in set_values.items():
        if table in study.SCHEMA:
            assert _same(st_.values[table][key], value), (table, key)
        else:
            assert _same(_table(st_.tables, table)[key], value), (table, key)
    sc = st_.scenario()
    est = study.estimate(st_.values, sc.n_steps)
    assert est["memory_bytes"] <= study.LIMITS["memory_bytes"]
    assert est["seconds"] <= study.LIMITS["seconds"]
    kw = st_.tune_kwargs()
    search_mod.setup(kw["plant"], kw["gains0"], sc, kw["controller"], kw["environment"],
                     kw["params"], kw["objective"], kw["weights"], kw["risk"], kw["ensemble"],
                     kw["plant_spread"], kw["key"], kw["holdout"], None)


@settings(max_examples=STUDY_EXAMPLES, **FUZZ)
@given(mutations=st.lists(MUTATION, min_size=1, max_size=3))
def test_mutated_studies_are_refused_by_key_or_build_a_valid_run(mutations):
    data, names, set_values = _apply(mutations)
    try:
        st_ = study.from_dict(data, name="fuzz.toml")
    except ValueError as err:
        msg = str(err)
        assert msg.startswith("fuzz.toml: "), msg
        assert _named(msg, names), (msg, names)
        event("refused")
        return
    event("accepted")
    _accepted(st_, data, set_values)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"


def _toml(data, prefix="") -> str:
    lines = [f"{t} = {_toml_value(v)}" for t, v in data.items() if not isinstance(v, dict)] \
        if not prefix else []
    for table, keys in data.items():
        if isinstance(keys, dict):
            lines.append(f"[{prefix}{table}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in keys.items() if not isinstance(v, dict)]
            sub = {k: v for k, v in keys.items() if isinstance(v, dict)}
            if sub:
                lines.append(_toml(sub, f"{prefix}{table}.").rstrip("\n"))
    return "\n".join(lines) + "\n"


TOML_MUTATION = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(KEYS), VALUE.filter(
        lambda v: not (isinstance(v, list) and any(isinstance(x, dict) for x in v)))),
    st.sampled_from(KEYS).flatmap(lambda tk: st.tuples(
        st.just("set"), st.just(tk), st.sampled_from(PLAUSIBLE[tk[1]]))),
    st.tuples(st.just("unknown_key"), st.sampled_from(list(TABLES)), NAME, SCALAR),
    st.tuples(st.just("unknown_table"), NAME),
)


@settings(max_examples=CLI_EXAMPLES, **FUZZ)
@given(mutations=st.lists(TOML_MUTATION, min_size=1, max_size=2))
def test_mutated_study_files_exit_2_by_key_or_reach_the_run(mutations, tmp_path, monkeypatch,
                                                            capsys):
    data, names, _ = _apply(mutations)
    s = data.get("scenario", {})
    h = s.get("horizon", 1.0)
    if isinstance(h, (int, float)) and not isinstance(h, bool) and h > 10:
        s["horizon"] = 10.0  # the CLI builds the whole scenario; keep it small
    path = tmp_path / "fuzz.toml"
    path.write_text(_toml(data), encoding="utf-8")
    ran = []

    def fake_run(st_, out, progress=True):
        ran.append(st_)
        return {"holdout": {k: {"rms_error": 1.0} for k in ("paper", "random_search", "tuned")},
                "simulations": {"tuned": 1}, "files": []}

    monkeypatch.setattr(jobs, "run_tune_study", fake_run)
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    try:
        code = cli.main(["tune", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if code == 2:
        last = err.strip().splitlines()[-1]
        assert last.startswith("fsmc tune: error: ") and str(path) in last, last
        assert _named(last, names) or "not valid TOML" in last, (last, names)
        event("exit 2")
    else:
        assert code == 0 and len(ran) == 1
        event("reached the run")


@settings(max_examples=BYTES_EXAMPLES, **FUZZ)
@given(raw=st.one_of(st.binary(max_size=200),
                     st.text(max_size=100).map(lambda t: t.encode("utf-8", "surrogatepass"))))
def test_any_bytes_as_a_study_file_are_refused_naming_the_file(raw, tmp_path):
    path = tmp_path / "random.toml"
    path.write_bytes(raw)
    try:
        study.load(path)
    except ValueError as err:
        assert str(path) in str(err)
        event("refused")
        return
    event("loaded")  # bytes that happen to be a valid (e.g. empty) study


def test_the_fuzz_base_study_is_valid():
    study.from_dict(BASE)
