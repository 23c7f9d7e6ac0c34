"""The tuner benchmark (``fsmc bench --tuners``): `fsmc.tune` against CMA-ES, TPE and random
search at equal simulations, over several studies, budgets and seeds, in one run.

Every method runs the study's problem (its plant, sensor, mismatch, scenario, objective,
ensemble and search box) within the same budget, seed by seed (``key =
jax.random.key(seed)``: the same held-out keys for every method of a seed), and is scored on
those held-out keys: ``holdout`` of them (default 128, disjoint from training; more than the
study's 16, because near the optimum the methods differ by tenths of a percent and 16 keys
resolve only about half a percent per seed). Reported per study, budget and method: the mean
held-out RMS error (and objective) over the seeds, their spread (max - min), the mean
simulations spent and the mean wall time; and per study and budget the paired difference of
`fsmc.tune` against the best baseline (mean over seeds of the per-key log objective
difference, with two standard errors over the seeds). Written to ``--out``: ``tuners.json`` (every run), ``tuners.md`` (the table) and
``tuners_convergence.png`` (held-out error of each method's incumbent against simulations,
mean over seeds, one panel per study, at the largest budget).

The studies: the default study and those in ``fsmc/studies/bench`` (a coarser sensor and
+-30 % mismatch with the DOB in robot coordinates; an ideal sensor; eq. 8's estimator with
+-30 % mismatch; and, with ``--highdim``, the 24-parameter contact task).

Example:
    $ fsmc bench --tuners --out results/tuners                       # 4 studies x 2 budgets x 4 seeds
    $ fsmc bench --tuners --budgets 500 --seeds 2 --studies paper    # a quick look
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from fsmc.tuning.baselines import first_evaluation

BENCH_DIR = Path(__file__).resolve().parents[1] / "studies" / "bench"
STUDIES = ("paper", "q20_mm30_robot", "ideal_mm10", "q10_previous_mm30")
HIGHDIM = ("contact24",)
METHODS = ("tuned", "cmaes", "tpe", "random")
HOLDOUT = 128
CURVE_POINTS = 16  # incumbents scored along each run (the convergence figure, the reach table)
UNLIMITED = 2**62  # the simulation budget of a run that a wall time stops


def study_path(name: str):
    from fsmc.studies.study import DEFAULT_STUDY

    if name == "paper":
        return DEFAULT_STUDY
    p = BENCH_DIR / f"{name}.toml"
    if not p.is_file():
        from fsmc.studies.study import shipped

        p = shipped(name)
    if not p.is_file():
        known = ("paper",) + tuple(sorted(q.stem for q in BENCH_DIR.glob("*.toml")))
        raise ValueError(f"unknown benchmark study {name!r}; choose from {known} or give a file")
    return p


def run_method(st, method: str, budget: int, seed: int, holdout: int | None = None,
               wall_time_s: float | None = None):
    """One run of ``method`` (``"tuned"``: `fsmc.tune` with the study's estimator; else
    `fsmc.baseline`, stopped by ``wall_time_s`` if given) on study ``st`` with ``key =
    jax.random.key(seed)``: ``(TuneResult, wall time [s], the keyword arguments)``."""
    from fsmc.tuning.baselines import baseline
    from fsmc.tuning.search import tune

    kw = dict(st.common_kwargs(), key=jax.random.key(seed))
    if holdout is not None:
        kw["holdout"] = holdout
    t0 = time.perf_counter()
    if method == "tuned":
        res = tune(**kw, simulations=budget, estimator=st.values["tune"]["estimator"], progress=False)
    else:
        res = baseline(method, **kw, simulations=budget, seed=seed, wall_time_s=wall_time_s)
    return res, time.perf_counter() - t0, kw


def run_one(st, method: str, budget: int, seed: int, holdout: int | None = None) -> dict:
    from fsmc.tuning.search import holdout_curve

    res, wall, kw = run_method(st, method, budget, seed, holdout)
    curve = holdout_curve(res, **kw, points=CURVE_POINTS)
    return dict(method=method, budget=budget, seed=seed, simulations=res.simulations,
                wall_time_s=wall, rms_error=res.holdout_after["rms_error"],
                objective=res.holdout_after["objective"], selected=list(res.selected),
                objective_members=list(res.holdout_after["objective_members"]),
                gains={p: [float(v) for v in np.asarray(getattr(res.gains, p))] for p in res.params},
                curve=curve, warnings=list(res.warnings))


def time_calls(study: str, method: str, budget: int, seed: int = 0, calls: int = 2) -> dict:
    """Wall time of ``calls`` identical runs of ``method`` in this process: the first includes
    compiling (what a fresh ``fsmc tune`` costs), the later ones reuse the compiled programs."""
    from fsmc.studies import study as fstudy

    st = fstudy.load(study_path(study))
    walls = []
    for _ in range(calls):
        res, wall, _ = run_method(st, method, budget, seed)
        walls.append(wall)
    return dict(study=study, method=method, budget=budget, devices=jax.device_count(),
                first_s=walls[0], warm_s=min(walls[1:]) if calls > 1 else None,
                simulations=res.simulations, objective=res.holdout_after["objective"])


def wall_times(studies=("paper",), budgets=(2000, 8000), methods=("tuned", "cmaes"),
               devices=(1, 2), progress: bool = True) -> dict:
    """``fsmc bench --tuners --wall``: each method's wall time in a fresh process per
    (study, budget, device count), on a first call and warm (`time_calls`), with the ratios
    of `fsmc.tune` to each baseline and each method's speed-up from the fewest devices to the
    most."""
    from tqdm.auto import tqdm

    from fsmc.app.bench_common import worker_call

    for s in studies:
        study_path(s)
    jobs = [(s, b, m, d) for s in studies for b in budgets for d in devices for m in methods]
    rows = []
    for s, b, m, d in tqdm(jobs, desc="tuner wall time", unit="process", disable=not progress):
        rows.append(worker_call(dict(task="tuner_wall", study=s, method=m, budget=b), devices=d))
    by = {(r["study"], r["budget"], r["devices"], r["method"]): r for r in rows}
    ratios = [dict(study=s, budget=b, devices=d, against=m,
                   first=by[s, b, d, "tuned"]["first_s"] / by[s, b, d, m]["first_s"],
                   warm=by[s, b, d, "tuned"]["warm_s"] / by[s, b, d, m]["warm_s"])
              for s in studies for b in budgets for d in devices for m in methods
              if m != "tuned" and "tuned" in methods]
    lo, hi = min(devices), max(devices)
    scaling = [dict(study=s, budget=b, method=m, devices=(lo, hi),
                    first=by[s, b, lo, m]["first_s"] / by[s, b, hi, m]["first_s"],
                    warm=by[s, b, lo, m]["warm_s"] / by[s, b, hi, m]["warm_s"])
               for s in studies for b in budgets for m in methods] if hi > lo else []
    lines = ["| study | budget | devices | method | first call [s] | warm [s] | held-out objective |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['study']} | {r['budget']} | {r['devices']} | {r['method']} | "
              f"{r['first_s']:.1f} | {r['warm_s']:.1f} | {r['objective']:.4g} |" for r in rows]
    if ratios:
        lines += ["", "| study | budget | devices | fsmc.tune / baseline: first call | warm |",
                  "|---|---|---|---|---|"]
        lines += [f"| {r['study']} | {r['budget']} | {r['devices']} | {r['first']:.2f}x "
                  f"{r['against']} | {r['warm']:.2f}x |" for r in ratios]
    if scaling:
        lines += ["", f"| study | budget | method | speed-up, {lo} -> {hi} devices: first call | warm |",
                  "|---|---|---|---|---|"]
        lines += [f"| {r['study']} | {r['budget']} | {r['method']} | {r['first']:.2f}x | "
                  f"{r['warm']:.2f}x |" for r in scaling]
    return dict(rows=rows, ratios=ratios, scaling=scaling, table="\n".join(lines),
                jax=jax.__version__)


def equal_time(studies, budget: int, seeds: int, methods=("tuned", "cmaes", "tpe"),
               holdout: int = HOLDOUT, progress: bool = True) -> dict:
    """``fsmc bench --tuners --equal-time``: per study and seed, `fsmc.tune` runs ``budget``
    simulations and each baseline then gets the wall time that run took (`baseline`'s
    ``wall_time_s``, with no simulation budget), all on the same held-out
    keys. Every method first runs once on the study at a small budget, so that every timed
    run finds its programs compiled. Reported: the `summarise` rows and the `paired`
    comparison of `fsmc.tune` against the best baseline."""
    from tqdm.auto import tqdm

    from fsmc.studies import study as fstudy
    from fsmc.tuning.baselines import check_methods

    if "tuned" not in methods:
        raise ValueError(f"--equal-time compares against fsmc.tune: --methods must include "
                         f"'tuned', got {list(methods)}")
    others = check_methods([m for m in methods if m != "tuned"])
    loaded = {s: fstudy.load(study_path(s)) for s in studies}
    runs = []
    bar = tqdm(total=len(studies) * (seeds + 1) * len(methods), desc="tuner bench, equal time",
               unit="run", disable=not progress)
    for s, st in loaded.items():
        for m in methods:  # compile every program these runs use
            warm = max(first_evaluation(m, st.values["tune"]["ensemble"]), budget // 4)
            run_method(st, m, budget if m == "tuned" else warm, 10_000, holdout)
            bar.update(1)
        for seed in range(seeds):
            res, wall, _ = run_method(st, "tuned", budget, seed, holdout)
            got = {"tuned": (res, wall)}
            bar.update(1)
            for m in others:
                r, w, _ = run_method(st, m, UNLIMITED, seed, holdout, wall_time_s=wall)
                got[m] = (r, w)
                bar.update(1)
            for m, (r, w) in got.items():
                runs.append(dict(study=s, method=m, budget=budget, seed=seed,
                                 simulations=r.simulations, wall_time_s=w,
                                 rms_error=r.holdout_after["rms_error"],
                                 objective=r.holdout_after["objective"],
                                 objective_members=list(r.holdout_after["objective_members"])))
    bar.close()
    rows, pairs = summarise(runs), paired(runs)
    table = format_table(rows)
    if pairs:
        table += "\n\n" + format_paired(pairs, "tuned against the best baseline at equal wall time",
                                        budget=False)
    return dict(rows=rows, runs=runs, paired=pairs, holdout=holdout, table=table,
                jax=jax.__version__)


def summarise(runs: list[dict]) -> list[dict]:
    rows = {}
    for r in runs:
        rows.setdefault((r["study"], r["budget"], r["method"]), []).append(r)
    out = []
    for (study, budget, method), rs in rows.items():
        e = np.array([r["rms_error"] for r in rs])
        o = np.array([r["objective"] for r in rs])
        out.append(dict(study=study, budget=budget, method=method, seeds=len(rs),
                        mean_rms_error=float(np.mean(e)), spread_rms_error=float(np.ptp(e)),
                        mean_objective=float(np.mean(o)), spread_objective=float(np.ptp(o)),
                        mean_simulations=float(np.mean([r["simulations"] for r in rs])),
                        mean_wall_time_s=float(np.mean([r["wall_time_s"] for r in rs]))))
    return out


def paired(runs: list[dict], method: str = "tuned") -> list[dict]:
    """Per study and budget: ``method`` against the baseline of lowest mean held-out
    objective, as the mean over seeds of the mean per-key difference of the log objective on
    the seed's held-out keys (in percent; negative: ``method`` better), with two standard
    errors over the seeds."""
    out = []
    for (study, budget) in dict.fromkeys((r["study"], r["budget"]) for r in runs):
        rs = [r for r in runs if r["study"] == study and r["budget"] == budget]
        by = {}
        for r in rs:
            by.setdefault(r["method"], {})[r["seed"]] = np.log(np.asarray(r["objective_members"]))
        others = [m for m in by if m != method]
        if method not in by or not others:
            continue
        best = min(others, key=lambda m: np.mean([np.exp(v).mean() for v in by[m].values()]))
        seeds = sorted(set(by[method]) & set(by[best]))
        d = np.array([100 * np.mean(by[method][s] - by[best][s]) for s in seeds])
        se = float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
        out.append(dict(study=study, budget=budget, method=method, against=best,
                        mean_percent=float(np.mean(d)), two_se_percent=2 * se,
                        per_seed_percent=[float(v) for v in d]))
    return out


def reach(runs: list[dict], method: str = "tuned", against: str = "cmaes") -> list[dict]:
    """Per study and budget: the fewest simulations after which ``method``'s incumbent
    (mean over seeds of its held-out objective, on its curve) is at or below ``against``'s
    final mean held-out objective, as a fraction of the budget (None: not reached)."""
    out = []
    for (study, budget) in dict.fromkeys((r["study"], r["budget"]) for r in runs):
        rs = [r for r in runs if r["study"] == study and r["budget"] == budget]
        ref = [r["objective"] for r in rs if r["method"] == against]
        mine = [r["curve"] for r in rs if r["method"] == method and r["curve"]["simulations"]]
        if not ref or not mine:
            continue
        target = float(np.mean(ref))
        grid = np.unique(np.concatenate([c["simulations"] for c in mine]))
        mean = np.mean([np.interp(grid, c["simulations"], c["objective"], left=np.inf) for c in mine], axis=0)
        hit = np.nonzero(mean <= target)[0]
        out.append(dict(study=study, budget=budget, method=method, against=against, target=target,
                        simulations=int(grid[hit[0]]) if len(hit) else None,
                        fraction=float(grid[hit[0]] / budget) if len(hit) else None))
    return out


def format_table(rows: list[dict]) -> str:
    lines = ["| study | budget | method | held-out objective, mean (spread) | RMS error [nm], "
             "mean (spread) | simulations | wall time [s] |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['study']} | {r['budget']} | {r['method']} | {r['mean_objective']:.4g} "
                     f"({r['spread_objective']:.2g}) | {1e9 * r['mean_rms_error']:.4g} "
                     f"({1e9 * r['spread_rms_error']:.2g}) | {r['mean_simulations']:.0f} | "
                     f"{r['mean_wall_time_s']:.1f} |")
    return "\n".join(lines)


def format_paired(pairs: list[dict], title: str, budget: bool = True) -> str:
    """The Markdown table of `paired` rows (with a budget column unless ``budget`` is False)."""
    head = "| study | budget |" if budget else "| study |"
    lines = [f"{head} {title}: held-out log objective difference, mean over seeds (+-2 se) | "
             "per seed |", "|---|---|---|---|" if budget else "|---|---|---|"]
    for r in pairs:
        cells = f"| {r['study']} | {r['budget']} |" if budget else f"| {r['study']} |"
        lines.append(f"{cells} {r['mean_percent']:+.2f} % vs {r['against']} "
                     f"(+-{r['two_se_percent']:.2f} %) | "
                     + ", ".join(f"{v:+.2f}" for v in r["per_seed_percent"]) + " |")
    return "\n".join(lines)


def plot_convergence(runs: list[dict]):
    from matplotlib.figure import Figure

    studies = list(dict.fromkeys(r["study"] for r in runs))
    fig = Figure(figsize=(4.2 * len(studies), 4.0), layout="constrained")
    axes = fig.subplots(1, len(studies), squeeze=False)[0]
    for ax, s in zip(axes, studies):
        rs = [r for r in runs if r["study"] == s]
        top = max(r["budget"] for r in rs)
        for i, m in enumerate(dict.fromkeys(r["method"] for r in rs)):
            curves = [r["curve"] for r in rs if r["method"] == m and r["budget"] == top and r["curve"]["simulations"]]
            if not curves:
                continue
            grid = np.geomspace(max(min(c["simulations"][0] for c in curves), 1), top, 24)
            ys = [np.interp(grid, c["simulations"], np.asarray(c["rms_error"]) * 1e9,
                            right=c["rms_error"][-1] * 1e9) for c in curves]
            ax.plot(grid, np.mean(ys, axis=0), color=f"C{i}", lw=2.0 if m == "tuned" else 1.2, label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(s)
        ax.set_xlabel("simulations spent")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("held-out RMS error of the incumbent [nm] (mean over seeds)")
    axes[0].legend(fontsize="small")
    return fig


def check_budgets(loaded: dict, budgets, methods) -> None:
    """Every budget covers every baseline's first evaluation on every study (before any run)."""
    for s, st in loaded.items():
        ens = st.values["tune"]["ensemble"]
        for m in methods:
            if m == "tuned":
                continue
            need = first_evaluation(m, ens)
            low = [b for b in budgets if b < need]
            if low:
                raise ValueError(f"--budgets {low[0]} is too small for the {m} baseline's first "
                                 f"evaluation on study {s!r} (ensemble {ens}): give at least {need}")


def run(studies, budgets, seeds: int, methods, out=None, progress: bool = True,
        holdout: int = HOLDOUT, first_seed: int = 0) -> dict:
    """Every method on every study and budget for the seeds ``first_seed ..
    first_seed + seeds - 1`` (``key = jax.random.key(seed)``; the held-out draws are the same
    for every seed and method)."""
    from fsmc.studies import study as fstudy
    from fsmc.tuning.baselines import check_methods

    check_methods([m for m in methods if m != "tuned"])
    loaded = {s: fstudy.load(study_path(s)) for s in studies}
    check_budgets(loaded, budgets, methods)
    runs = []
    total = len(studies) * len(budgets) * seeds * len(methods)
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc="tuner bench", unit="run", disable=not progress)
    for s, st in loaded.items():
        for b in budgets:
            for seed in range(first_seed, first_seed + seeds):
                for m in methods:
                    r = run_one(st, m, b, seed, holdout)
                    r["study"] = s
                    runs.append(r)
                    bar.update(1)
                    bar.set_postfix(study=s, budget=b, method=m)
    bar.close()
    rows = summarise(runs)
    table = format_table(rows)
    reached = reach(runs) if {"tuned", "cmaes"} <= set(methods) else []
    pairs = paired(runs)
    if pairs:
        table += "\n\n" + format_paired(pairs, "tuned against the best baseline")
    if reached:
        table += "\n\n| study | budget | simulations for tuned to reach CMA-ES's final objective |\n|---|---|---|\n"
        table += "\n".join(f"| {r['study']} | {r['budget']} | "
                            + (f"{r['simulations']} ({r['fraction']:.0%} of the budget)"
                               if r["simulations"] is not None else "not reached") + " |"
                            for r in reached)
    result = dict(rows=rows, runs=runs, reach=reached, paired=pairs, holdout=holdout,
                  table=table, jax=jax.__version__,
                  backend=jax.default_backend())
    if out is not None:
        from fsmc._files import OutputDir

        with OutputDir(out, ("tuners.json", "tuners.md", "tuners_convergence.png")) as od:
            od.write_json("tuners.json", {k: v for k, v in result.items() if k != "table"})
            od.write_text("tuners.md", result["table"] + "\n")
            od.save_figure("tuners_convergence.png", plot_convergence(runs))
            result["files"] = [str(od.path / n) for n in ("tuners.json", "tuners.md",
                                                          "tuners_convergence.png")]
    return result


def _report(args, stem: str, result: dict) -> int:
    """Write ``STEM.json`` (the result but its table) and ``STEM.md`` (the table) to
    ``--out`` if given; print the table (``--json``: the rows)."""
    import json

    if args.out is not None:
        from fsmc._files import OutputDir

        with OutputDir(args.out, (f"{stem}.json", f"{stem}.md")) as od:
            od.write_json(f"{stem}.json", {k: v for k, v in result.items() if k != "table"})
            od.write_text(f"{stem}.md", result["table"] + "\n")
    print(json.dumps(result["rows"], indent=2) if args.json else result["table"])
    return 0


def run_from_args(args) -> int:
    """``fsmc bench --tuners``: check the options, run, print the table."""
    import json

    def names(text):
        return [v.strip() for v in text.split(",") if v.strip()]

    try:
        text = args.budgets if args.budgets is not None else ("2000" if args.equal_time
                                                               else "2000,8000")
        budgets = [int(v) for v in names(text)]
        if not budgets or min(budgets) < 1:
            raise ValueError
    except ValueError:
        args.parser.error(f"--budgets must be positive integers separated by commas, got {args.budgets!r}")
    if args.seeds < 1:
        args.parser.error(f"--seeds must be >= 1, got {args.seeds}")
    if args.first_seed < 0:
        args.parser.error(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.holdout < 1:
        args.parser.error(f"--holdout must be >= 1, got {args.holdout}")
    studies = names(args.studies) if args.studies else list(STUDIES)
    if args.highdim:
        studies += list(HIGHDIM)
    methods = names(args.methods) if args.methods else (["tuned", "cmaes"] if args.wall
                                                         else list(METHODS))
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        args.parser.error(f"--methods: {bad or methods} not among {METHODS}")
    if args.equal_time:
        try:
            if len(budgets) != 1:
                raise ValueError(f"--equal-time takes one budget (fsmc.tune's), got {budgets}")
            methods = names(args.methods) if args.methods else ["tuned", "cmaes", "tpe"]
            for s in studies:
                study_path(s)
            result = equal_time(studies, budgets[0], args.seeds, methods, args.holdout)
        except ValueError as err:
            args.parser.error(str(err))
        return _report(args, "tuners_equal_time", result)
    if args.wall:
        try:
            studies = names(args.studies) if args.studies else ["paper"]
            try:
                devices = [int(v) for v in names(args.devices)]
            except ValueError:
                devices = []
            if not devices or min(devices) < 1:
                raise ValueError(f"--devices must be positive integers separated by commas, "
                                 f"got {args.devices!r}")
            result = wall_times(studies, budgets, methods, devices)
        except ValueError as err:
            args.parser.error(str(err))
        return _report(args, "tuner_wall", result)
    try:
        for s in studies:
            study_path(s)
        result = run(studies, budgets, args.seeds, methods, out=args.out, progress=True,
                     holdout=args.holdout, first_seed=args.first_seed)
    except ValueError as err:
        args.parser.error(str(err))
    print(json.dumps(result["rows"], indent=2) if args.json else result["table"])
    return 0
