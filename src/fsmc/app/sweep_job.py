"""The job behind ``fsmc sweep``: a log-spaced grid of gains, any system, several keys.

Writes to the output folder: ``sweep.npz`` (the axes and every metric per gain set and key),
``sweep.json`` (means over keys, the best cell, the settings with the controller as fields)
and figures: heatmaps of the RMS error [nm] and the RMS force [N] for two axes (the error
map marks its best cell; the force map has no "best"), curves for one axis, and for three or
more axes the heatmaps of the first two axes through the best cell of the others.

Example:
    >>> from fsmc.app import sweep_job
    >>> sweep_job.run_sweep(sweep_job.parse_grid(["C=3:300:8", "D=5:500:8"]), "results/sweep")
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import numpy as np

from fsmc._files import OutputDir
from fsmc.model.controller import Controller
from fsmc.model.gains import FIELDS, label as gain_label, paper_gains
from fsmc.model.plant import paper_plant
from fsmc.model.scenario import paper_scenario
from fsmc.rollout.sweeps import batch_gains, sweep

FILES = ("sweep.npz", "sweep.json", "rms_error.png", "rms_force.png")
SEED_MAX = 2**32 - 1
METRICS = ("rms_error", "max_error", "rms_force", "chattering")


def controller_fields(ctrl: Controller) -> dict:
    """A controller as plain fields (JSON-ready; the function map as its matrix)."""
    out = {}
    for f in dataclasses.fields(ctrl):
        v = getattr(ctrl, f.name)
        if f.name == "function_map":
            v = [list(r) for r in v.matrix] if v.is_linear else "nonlinear (a Python function)"
        out[f.name] = v
    return out


def parse_grid(items: list[str]) -> dict[str, np.ndarray]:
    """``["C=3:300:12", ...]`` -> {name: log-spaced values}; errors name the bad item."""
    grid: dict[str, np.ndarray] = {}
    for item in items:
        name, sep, spec = item.partition("=")
        parts = spec.split(":")
        if not sep or len(parts) != 3:
            raise ValueError(f"grid {item!r}: expected NAME=LO:HI:N, e.g. C=3:300:12")
        if name not in FIELDS:
            raise ValueError(f"grid {item!r}: {name!r} is not a gain; choose from {FIELDS}")
        if name in grid:
            raise ValueError(f"grid {item!r}: {name} given twice")
        try:
            lo, hi, n = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise ValueError(f"grid {item!r}: LO and HI must be numbers and N an integer") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"grid {item!r}: need 0 < LO <= HI, got LO={lo:g}, HI={hi:g}")
        if name == "alpha" and hi >= 1:
            raise ValueError(f"grid {item!r}: alpha must stay below 1, got HI={hi:g}")
        if n < 1 or (n == 1 and lo != hi):
            raise ValueError(f"grid {item!r}: N must be >= 1 (and 1 only if LO == HI), got {n}")
        grid[name] = np.geomspace(lo, hi, n)
    if not grid:
        raise ValueError("grid: give at least one NAME=LO:HI:N")
    return grid


def check_sweep_size(grid: dict, samples: int, keys: int) -> None:
    """Refuse a sweep whose estimated memory or time exceeds `fsmc.study.LIMITS` (the same
    model as a study's: 4 KiB + 16 bytes per sample for each of the chunk's runs, the gain
    sets and metrics on the host, at `fsmc.study.THROUGHPUT` samples per second)."""
    from fsmc.studies import study as fstudy

    configs = float(np.prod([float(len(v)) for v in grid.values()]))
    n = max(1.0, float(samples))
    memory = configs * keys * 8.0 * 8 + configs * 3 * 8.0 * len(grid) * 4 \
        + min(configs, 4096.0) * keys * (4096.0 + 16.0 * n) + 1024.0 * n
    seconds = configs * keys * n / fstudy.THROUGHPUT
    for amount, limit, fmt, what in (
            (memory, fstudy.LIMITS["memory_bytes"], fstudy.human_bytes, "of memory"),
            (seconds, fstudy.LIMITS["seconds"], fstudy._human_seconds,
             f"at {fstudy.THROUGHPUT:.0e} simulated samples per second")):
        if amount > limit:
            sizes = " x ".join(f"{k}:{len(v)}" for k, v in grid.items())
            raise ValueError(f"grid {sizes} ({configs:.4g} gain sets) x {keys} keys x {n:.4g} samples "
                             f"would take about {fmt(amount)} {what} (the limit is {fmt(limit)}, "
                             "fsmc.study.LIMITS); use fewer points, keys or a shorter horizon")


def run_sweep(grid: dict[str, np.ndarray], out_dir, *, plant=None, gains0=None, scenario=None,
              controller: Controller = Controller(), environment=None, keys: int = 4,
              seed: int = 0, progress: bool = True, horizon: float = 10.0) -> dict:
    """Sweep the outer product of ``grid`` (other gains from ``gains0``) on ``scenario``
    (default: the paper's, ``horizon`` s) under ``keys`` disturbance keys and write the files
    of the module docstring."""
    if not isinstance(keys, int) or isinstance(keys, bool) or keys < 1:
        raise ValueError(f"keys must be a positive int, got {keys!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise ValueError(f"seed must be an integer in 0 .. 2**32 - 1, got {seed!r}")
    plant = paper_plant() if plant is None else plant
    gains0 = paper_gains() if gains0 is None else gains0
    scenario = paper_scenario(horizon) if scenario is None else scenario
    check_sweep_size(grid, scenario.n_steps, keys)
    with OutputDir(out_dir, FILES) as out:
        return _run(grid, out, plant, gains0, scenario, controller, environment, keys, seed, progress)


def _run(grid, out, plant, gains0, scenario, controller, environment, keys, seed, progress) -> dict:
    from fsmc.viz import tune_plots

    names = list(grid)
    mesh = np.meshgrid(*[grid[n] for n in names], indexing="ij")
    shape = mesh[0].shape
    gains = batch_gains(gains0, **{n: m.ravel() for n, m in zip(names, mesh)})
    t0 = time.perf_counter()
    raw = sweep(plant, gains, scenario, controller=controller, environment=environment,
                keys=jax.random.split(jax.random.key(seed), keys), metrics=METRICS,
                progress=progress)
    wall = time.perf_counter() - t0
    files = [out.save_npz("sweep.npz", **{f"axis_{n}": grid[n] for n in names},
                          **{m: v.reshape(shape + (keys,)) for m, v in raw.items()})]
    bad = raw["diverged"] | raw["invalid"]
    mean = {m: np.mean(np.where(bad, np.nan, raw[m]), axis=1).reshape(shape) for m in METRICS}
    flat = np.where(np.isfinite(mean["rms_error"]), mean["rms_error"], np.inf).ravel()
    best = np.unravel_index(int(np.argmin(flat)), shape) if np.isfinite(flat).any() else None
    horizon = scenario.horizon
    summary = {
        "format": "fsmc.Sweep/1", "axes": {n: grid[n].tolist() for n in names},
        "horizon_s": horizon, "keys": keys, "seed": seed, "controller": controller_fields(controller),
        "environment": environment is not None, "wall_time_s": wall,
        "configurations": int(np.prod(shape)), "diverged": int(np.sum(np.any(bad, axis=1))),
        "best": None if best is None else {
            "gains": {n: float(grid[n][i]) for n, i in zip(names, best)},
            **{m: float(mean[m][best]) for m in mean}},
        "mean_over_keys": {m: np.where(np.isfinite(v), v, None).tolist() for m, v in mean.items()},
        "units": {"rms_error": "m", "max_error": "m", "rms_force": "N", "chattering": "N/sample"},
    }
    files.append(out.write_json("sweep.json", summary, allow_nan=False))
    start = [float(np.asarray(getattr(gains0, n))[0]) for n in names]
    maps = {"rms_error": (1e9, "RMS error [nm]", "min"), "rms_force": (1.0, "RMS force [N]", None)}
    note = ""
    if len(names) > 2:  # the first two axes through the best cell of the others
        if best is None:
            summary["figures"] = "none: every gain set diverged"
            summary["files"] = files
            return summary
        cut = tuple(slice(None) if i < 2 else best[i] for i in range(len(names)))
        note = ", " + ", ".join(f"{n} = {grid[n][best[i]]:.3g}" for i, n in enumerate(names) if i >= 2)
    for m, (scale, label, pick) in maps.items():
        title = f"{label}, mean over {keys} keys, {horizon:g} s{note}"
        if len(names) >= 2:
            vals = mean[m][cut] if len(names) > 2 else mean[m]
            fig = tune_plots.heatmap(scale * vals.T, grid[names[0]], grid[names[1]],
                                     gain_label(names[0]), gain_label(names[1]), title, log=True,
                                     cbar_label=label, mark=tuple(start[:2]), mark_label="start gains",
                                     best=pick)
        else:
            fig = tune_plots.sweep_curves(grid[names[0]], {controller.estimator: scale * raw[m]},
                                          gain_label(names[0]), label, title)
        files.append(out.save_figure(f"{m}.png", fig))
    summary["files"] = files
    return summary


def add_parser(subparsers) -> None:
    """Register ``fsmc sweep [STUDY]``."""
    from fsmc.app.args import positive_float, positive_int, out_dir

    p = subparsers.add_parser(
        "sweep", help="sweep gains over a grid (any study's system): heatmaps and raw numbers",
        description="Evaluate a system (the paper's, or a study's) over the outer product of "
        "log-spaced gain grids and several disturbance keys; write sweep.npz, sweep.json and "
        "heatmaps.")
    p.add_argument("study", nargs="?", default=None, metavar="STUDY.toml",
                   help="a study whose plant, controller, scenario, environment and start gains "
                        "to use (default: the paper's, 10 s)")
    p.add_argument("--grid", action="append", default=None, metavar="NAME=LO:HI:N",
                   help="a log-spaced axis, repeatable (default: C=3:300:12 D=5:500:12)")
    p.add_argument("--out", type=out_dir, default="results/sweep", metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--horizon", type=positive_float, default=None, metavar="SECONDS",
                   help="simulated time per run (default: the study's, or 10 s)")
    p.add_argument("--keys", type=positive_int, default=4, metavar="K",
                   help="disturbance keys per gain set (default: %(default)s)")
    p.add_argument("--estimator", default=None,
                   choices=("previous", "dob_function", "dob_robot", "none"),
                   help="override the controller's estimator")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.epilog = ("The sweep shards its gain sets over every CPU core (one JAX host device per "
                "core) unless XLA_FLAGS already sets a device count.")
    p.set_defaults(func=_run_cli, parser=p)


def _run_cli(args) -> int:
    from fsmc.devices import use_all_cpu_cores

    use_all_cpu_cores()  # before anything starts JAX's backends
    try:
        grid = parse_grid(args.grid or ["C=3:300:12", "D=5:500:12"])
        if args.study is not None:
            from fsmc.studies import study as fstudy

            st = fstudy.load(args.study, horizon=args.horizon)
            system = dict(plant=st.plant(), gains0=st.gains0(), scenario=st.scenario(),
                          controller=st.controller(), environment=st.environment())
        else:
            system = dict(scenario=paper_scenario(args.horizon or 10.0), controller=Controller())
        if args.estimator:
            system["controller"] = system["controller"].replace(estimator=args.estimator)
        s = run_sweep(grid, args.out, keys=args.keys, progress=not args.no_progress, **system)
    except ValueError as err:
        args.parser.error(str(err))
    head = f"{s['configurations']} gain sets x {args.keys} keys in {s['wall_time_s']:.1f} s; "
    if s["best"] is None:
        print(head + "every gain set diverged")
    else:
        best = ", ".join(f"{k}={v:.4g}" for k, v in s["best"]["gains"].items())
        print(head + f"best mean RMS error {s['best']['rms_error']:.3e} m at {best}")
    print(f"wrote {len(s['files'])} files to {args.out}")
    return 0
