"""The long-running jobs behind the command line: a tuning study and a gain sweep, each
writing its numbers (JSON / NPZ) and figures (PNG) to one output folder.

Layering: these call `fsmc.tune`, `fsmc.random_search` and `fsmc.sweep`, and draw with
`fsmc.tune_plots`; the CLI only parses arguments. Every file goes through
`fsmc._files.OutputDir`: the folder is checked and locked before any work, and every
write is atomic.

A tuning study keeps its finished stages in ``DIR/checkpoint``: ``run.json`` (the study's
settings, budget included, the float width, backend, device count and versions: everything
that changes the result; a rerun with other settings is refused, naming the differences),
the tuner's checkpoint, ``tune.json`` (the tuned result with its held-out metrics),
``baseline_<method>.json`` (each baseline at the same budget, on the same held-out keys) and
``pareto.json``, each with a content hash, checked on reuse. A rerun (after an interruption,
a full disk, ...) does only the stages not yet done.

Example:
    >>> from fsmc import jobs, study
    >>> jobs.run_tune_study(study.load(simulations=1000), "results/tune/quick")
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time

import jax
import numpy as np

from fsmc.model.gains import Gains, paper_gains
from fsmc.rollout.simulation import simulate
from fsmc.studies.study import Study
from fsmc.tuning.search import holdout_keys, random_search, tune  # noqa: F401
from fsmc.tuning.baselines import baseline
from fsmc.tuning.pareto import tune_pareto
from fsmc.tuning.result import TuneResult, gains_dict, result_from_dict
from fsmc._files import OutputDir

GRID_FIELDS = tuple(Gains.specs())
RUN, STAGE_TUNE, STAGE_PARETO = "checkpoint/run.json", "checkpoint/tune.json", "checkpoint/pareto.json"
STAGE_BASELINE = "checkpoint/baseline_{}.json"


def pareto_error(objective) -> str:
    """The error axis of a study's Pareto front: its objective's first error metric
    (``force_error`` for a bilateral study), else ``rms_error``."""
    from fsmc.tuning.pareto import ERRORS

    names = (objective,) if isinstance(objective, str) else tuple(objective or ())
    return next((n for n in names if n in ERRORS), "rms_error")

STAGE_RANDOM = STAGE_BASELINE.format("random")
TUNE_FILES = ("result.json", "loss.png", "gains.png", "holdout.png", "convergence.png",
              "pareto.json", "pareto.png", RUN, STAGE_TUNE, STAGE_PARETO,
              "checkpoint/checkpoint.npz", "checkpoint/checkpoint.npz.tmp") + tuple(
    STAGE_BASELINE.format(m) for m in ("random", "cmaes", "tpe"))
STAGE_FORMAT = 2  # 2: run.json holds the system (tables and a digest of its numbers)


def _gains_json(gains) -> dict:
    return gains_dict(gains)


@contextlib.contextmanager
def _output(out_dir, names):
    """``out_dir`` as an open `OutputDir` (opened, checked and locked here if given a path)."""
    if isinstance(out_dir, OutputDir):
        yield out_dir.open()
    else:
        with OutputDir(out_dir, names) as out:
            yield out


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, allow_nan=True).encode()).hexdigest()


def run_identity(study: Study) -> dict:
    """Everything that changes a tuning study's result: its settings (steps included; not
    ``tune.checkpoint_every``, which only sets how often it saves), the float width, the
    backend and device count (float32 results differ in the last bits across device layouts)
    and the versions."""
    import fsmc

    settings = {t: {k: v for k, v in keys.items() if (t, k) != ("tune", "checkpoint_every")}
                for t, keys in study.values.items()}
    return {"format": STAGE_FORMAT, "settings": settings,
            # the system as written (a change is named by its key) and as built (the numbers
            # of the plant, controller, scenario, environment and start gains, which also
            # cover the files the tables read)
            "system": json.loads(json.dumps(study.tables, default=str, allow_nan=True)),
            "system_numbers (plant, controller, scenario, environment, gains, files read)":
                system_digest(study),
            "x64": bool(jax.config.jax_enable_x64), "backend": jax.default_backend(),
            "devices": jax.device_count(), "jax": jax.__version__, "fsmc": fsmc.__version__}


def system_digest(study: Study) -> str:
    """A digest of the numbers a study's system is built from: every array of its plant,
    scenario, environment and start gains (values, dtype, shape), its controller and machine."""
    plant, spread, controller, scenario, environment, gains, machine = study.built
    h = hashlib.sha256()
    leaves, tree = jax.tree_util.tree_flatten((plant, scenario, environment, gains))
    h.update(str(tree).encode())
    for leaf in leaves:
        a = np.asarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((spread, controller, machine.name)).encode())
    return h.hexdigest()


def _differences(old, new, where="") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            sub = f"{where}.{k}" if where else str(k)
            if k not in old or k not in new:
                out.append(f"{sub} only in {'this run' if k in new else 'the saved run'}")
            else:
                out += _differences(old[k], new[k], sub)
        return out
    return [] if old == new else [f"{where.removeprefix('settings.')}: {old!r} saved, {new!r} now"]


def _parse_json(raw: bytes, path) -> object:
    try:
        return json.loads(raw.decode("utf-8"))
    except ValueError as err:  # UnicodeDecodeError included
        raise ValueError(f"{path} is corrupt ({err}); move {path.rsplit('/', 1)[0]} away to "
                         "start afresh") from None


def _claim(out: OutputDir, identity: dict) -> str:
    """Check (or write) ``checkpoint/run.json`` against this run; returns its digest."""
    path = f"{out.path}/{RUN}"
    raw = out.read_bytes(RUN)
    if raw is None:
        leftovers = [n for n in (STAGE_TUNE, STAGE_RANDOM, "checkpoint/checkpoint.npz") if out.exists(n)]
        if leftovers:
            raise ValueError(f"{out.path} holds {', '.join(leftovers)} but no {RUN} (written by "
                             f"another version of fsmc or by fsmc.tune directly); move "
                             f"{out.path}/checkpoint away to start afresh")
        out.write_json(RUN, identity)
        return _digest(identity)
    saved = _parse_json(raw, path)
    if not isinstance(saved, dict) or saved.get("format") != STAGE_FORMAT:
        raise ValueError(f"{path} is corrupt or from another version of fsmc; move "
                         f"{out.path}/checkpoint away to start afresh")
    diff = _differences(saved, json.loads(json.dumps(identity)))
    if diff:
        shown = "; ".join(diff[:4]) + (f"; and {len(diff) - 4} more" if len(diff) > 4 else "")
        raise ValueError(f"{out.path} holds a run with other settings ({shown}); use another "
                         "output folder, or the original settings to resume it")
    return _digest(identity)


def _save_stage(out: OutputDir, name: str, run: str, payload: dict) -> None:
    out.write_json(name, {"format": STAGE_FORMAT, "run": run, "hash": _digest(payload),
                          "payload": payload})


def _load_stage(out: OutputDir, name: str, run: str):
    """A finished stage's payload, or None if the stage has not finished."""
    raw = out.read_bytes(name)
    if raw is None:
        return None
    path = f"{out.path}/{name}"
    data = _parse_json(raw, path)
    if not (isinstance(data, dict) and set(data) == {"format", "run", "hash", "payload"}
            and data["format"] == STAGE_FORMAT and isinstance(data["payload"], dict)):
        raise ValueError(f"{path} is corrupt (not a stage of this version of fsmc); move "
                         f"{out.path}/checkpoint away to start afresh")
    if data["run"] != run:
        raise ValueError(f"{path} belongs to another run than {out.path}/{RUN}; move "
                         f"{out.path}/checkpoint away to start afresh")
    if data["hash"] != _digest(data["payload"]):
        raise ValueError(f"{path} is corrupt (content hash does not match); move "
                         f"{out.path}/checkpoint away to start afresh")
    return data["payload"]


def _array(payload, key, shape, path, *, finite=False):
    try:
        a = np.asarray(payload[key], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: field {key!r} is missing or not numbers") from None
    if a.size == 0 and math.prod(shape) == 0:
        a = a.reshape(shape)
    if a.shape != shape or (finite and not np.all(np.isfinite(a))):
        raise ValueError(f"{path}: field {key!r} has shape {a.shape}, expected {shape}"
                         + (" of finite numbers" if finite else ""))
    return a


def _metrics(payload, key, path) -> dict:
    m = payload.get(key)
    from fsmc.rollout.evaluation import METRICS

    want = set(METRICS) | {"objective", "objective_members"}
    if not isinstance(m, dict) or set(m) != want or not all(
            isinstance(v, float) for k, v in m.items() if k != "objective_members") or not (
            isinstance(m["objective_members"], list)
            and all(isinstance(v, float) for v in m["objective_members"])):
        raise ValueError(f"{path}: field {key!r} is not a record of held-out metrics")
    return m


def _gains_from(payload, key, path) -> Gains:
    g0 = paper_gains()
    d = payload.get(key)
    if not isinstance(d, dict) or set(d) != set(g0.specs()):
        raise ValueError(f"{path}: field {key!r} does not list every gain")
    fields = {}
    for f in g0.specs():
        ref = np.asarray(getattr(g0, f))
        a = _array(d, f, ref.shape, f"{path}: {key}", finite=True)
        fields[f] = jax.numpy.asarray(a, dtype=ref.dtype)
    return g0.replace(**fields)


def _encode_result(res: TuneResult, wall: float) -> dict:
    return {"result": res.to_dict(), "wall_time_s": float(wall)}


def _decode_result(p: dict, study: Study, path: str, method: str) -> tuple[TuneResult, float]:
    if not isinstance(p, dict) or set(p) != {"result", "wall_time_s"}:
        raise ValueError(f"{path}: expected the fields 'result' and 'wall_time_s'")
    res = result_from_dict(p["result"], path)
    t = study.values["tune"]
    if res.params != tuple(t["params"]):
        raise ValueError(f"{path}: field 'params' is {list(res.params)!r}, expected {t['params']}")
    if not 1 <= res.simulations <= t["simulations"]:
        raise ValueError(f"{path}: field 'simulations' = {res.simulations} is outside the "
                         f"budget 1 .. {t['simulations']}")
    if method != "tune" and res.selected != (method,):
        raise ValueError(f"{path}: field 'selected' = {list(res.selected)} is not the {method} baseline")
    wall = p["wall_time_s"]
    if not isinstance(wall, float) or not math.isfinite(wall) or wall < 0:
        raise ValueError(f"{path}: field 'wall_time_s' is not a number of seconds")
    return res, wall


def _stage(out, name, run, study, method, compute):
    """A finished stage from ``out`` or, if absent, computed and saved; (result, wall)."""
    saved = _load_stage(out, name, run)
    if saved is None:
        t0 = time.perf_counter()
        res = compute()
        payload = _encode_result(res, time.perf_counter() - t0)
        _save_stage(out, name, run, payload)
        saved = json.loads(json.dumps(payload))  # exactly as a reuse would read it
        where = name
    else:
        where = f"{out.path}/{name}"
    return _decode_result(saved, study, where, method)


def run_tune_study(study: Study, out_dir, *, progress: bool = True) -> dict:
    """Tune the study's gains (resuming from ``out_dir/checkpoint`` if present), run the
    random-search baseline at the same number of simulations, and write ``result.json`` and
    the figures. ``out_dir``: a folder, or an open `OutputDir`. Stages already finished in
    ``out_dir`` are reused, not redone. Returns the result dict."""
    from fsmc.viz import tune_plots

    with _output(out_dir, TUNE_FILES) as out:
        return _run_tune_study(study, out, progress, tune_plots)


def _run_tune_study(study: Study, out: OutputDir, progress: bool, tune_plots) -> dict:
    run = _claim(out, run_identity(study))
    t = study.values["tune"]
    res, t_tune = _stage(out, STAGE_TUNE, run, study, "tune", lambda: tune(
        **study.tune_kwargs(checkpoint_dir=out.path / "checkpoint", progress=progress)))
    kw = study.common_kwargs()
    methods = {"tuned": (res, t_tune)}
    for m in t["baselines"]:
        methods[m] = _stage(out, STAGE_BASELINE.format(m), run, study, m, lambda m=m: baseline(
            m, **kw, simulations=t["simulations"], progress=progress))
    for m, (r, _) in methods.items():
        for w in r.warnings:
            print(f"warning ({m}): {w}")
    paper = res.holdout_before
    result = {
        "study": study.name,
        "settings": study.values,
        "system": study.tables,  # the system tables as given (fsmc export rebuilds the study)
        "simulations": {m: r.simulations for m, (r, _) in methods.items()},
        "holdout": {"paper": paper, **{m: r.holdout_after for m, (r, _) in methods.items()}},
        "improvement": {},
        "gains": {"paper": _gains_json(study.gains0()),
                  **{m: _gains_json(r.gains) for m, (r, _) in methods.items()}},
        "selected": list(res.selected),
        "stages": res.stages,
        "warnings": list(res.warnings),
        "history": {m: {"simulations": [int(v) for v in r.history_simulations],
                        "best_training_loss": [float(v) for v in r.history]}
                    for m, (r, _) in methods.items()},
        "wall_time_s": {m: w for m, (_, w) in methods.items()},
        "jax": {"version": jax.__version__, "backend": jax.default_backend(),
                "devices": jax.device_count()},
    }
    from fsmc.tuning.search import holdout_curve

    result["holdout_curve"] = {m: holdout_curve(r, **kw) for m, (r, _) in methods.items()}
    tuned_err = res.holdout_after["rms_error"]
    result["improvement"] = {f"rms_error_{m}_over_tuned": h["rms_error"] / tuned_err
                             for m, h in result["holdout"].items() if m != "tuned"}
    if t["pareto"]:
        saved = _load_stage(out, STAGE_PARETO, run)
        if saved is None:
            front = tune_pareto(**{k: v for k, v in kw.items()
                                   if k not in ("objective", "weights", "risk", "constraints")},
                                simulations=4 * t["simulations"], progress=progress,
                                error=pareto_error(kw.get("objective")))
            saved = json.loads(json.dumps(front.to_dict()))
            _save_stage(out, STAGE_PARETO, run, saved)
        result["pareto"] = saved
    files = [out.write_json("result.json", result)]
    if t["pareto"]:
        files.append(out.write_json("pareto.json", result["pareto"]))
        files.append(out.save_figure("pareto.png", tune_plots.pareto(result["pareto"])))
    files.append(out.save_figure("convergence.png", tune_plots.convergence(
        {m: r for m, (r, _) in methods.items()}, title=study.name,
        curves=result["holdout_curve"])))
    if len(res.history):
        files.append(out.save_figure("loss.png", tune_plots.loss_curve(res)))
        files.append(out.save_figure("gains.png", tune_plots.gains_history(res, gains0=study.gains0())))
    # One held-out disturbance, nominal plant: the start gains against the tuned gains.
    key = holdout_keys(kw["key"], 1)[0]
    before, after = (simulate(kw["plant"], g, kw["scenario"], controller=kw["controller"], key=key,
                              environment=kw["environment"])
                     for g in (study.gains0(), res.gains))
    machine = study.machine()
    files.append(out.save_figure("holdout.png", tune_plots.holdout_trajectories(
        before, after, "held-out disturbance, nominal plant",
        coordinates=machine.coordinates, axes_names=machine.axis_names)))
    result["files"] = files
    return result
