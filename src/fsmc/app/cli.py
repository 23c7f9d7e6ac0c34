"""The ``fsmc`` command line.

Each subcommand is one ``_add_<name>(subparsers)`` function that registers its parser and
sets ``func`` to the function that runs it (``func(args) -> exit code``); `SUBCOMMANDS`
lists them. Bad argument values, studies and output folders are rejected (a one-line message
naming the value, the key or the file, exit code 2) before anything is simulated: the output
folder is opened, checked and locked by `fsmc._files.OutputDir` first. Errors met later
(a full disk, a corrupt checkpoint) end the same way, never in a traceback.

Example:
    $ fsmc reproduce --out results/paper --horizon 10 --key 0
"""

from __future__ import annotations

import argparse
import os
import sys


from fsmc.app.args import non_negative_int, positive_float, positive_int, seed_int, out_dir  # noqa: E402,F401
from fsmc.devices import usable_cores, use_all_cpu_cores  # noqa: E402,F401  (the CLI's)


def _add_reproduce(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="rerun the paper's simulation study (figures, metrics.json, metrics.md)",
        description="Simulate the paper scenario for every estimator, with the quantised "
        "and the ideal position sensor; write Figs. 2-5, comparisons and metrics to --out.",
    )
    p.add_argument("study", nargs="?", default=None, metavar="STUDY.toml",
                   help="a study whose system replaces the paper's (plant, start gains, "
                        "scenario, controller options, environment)")
    p.add_argument("--out", type=out_dir, default="results/paper", metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--horizon", type=positive_float, default=None, metavar="SECONDS",
                   help="simulated time per run (default: the study's, or 10 s)")
    p.add_argument("--key", type=seed_int, default=0, metavar="INT",
                   help="PRNG key of the disturbance, shared by all runs (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--float32", action="store_true",
                   help="simulate in float32 instead of float64")
    p.set_defaults(func=_run_reproduce, parser=p)


def _run_reproduce(args) -> int:
    from fsmc.app import reproduce
    from fsmc._files import OutputDir
    from fsmc.model.scenario import paper_scenario

    st = None
    try:  # the scenario's own checks (e.g. a horizon shorter than one sample), before any run
        if args.study is not None:
            from fsmc.studies import study as fstudy

            st = fstudy.load(args.study, horizon=args.horizon)
        horizon = st.scenario().horizon if st is not None else (args.horizon or 10.0)
        reproduce.check_size(horizon)
        if st is None:
            paper_scenario(horizon)
    except ValueError as err:
        args.parser.error(str(err) if st is None and args.study else f"{err}")
    try:
        with OutputDir(args.out, reproduce.output_names()) as out:
            result = reproduce.run_reproduction(out, horizon=horizon, key=args.key,
                                                progress=not args.no_progress, x64=not args.float32,
                                                study=st)
    except ValueError as err:  # an unusable --out (fsmc._files.OutputError), a full disk
        args.parser.error(str(err))
    print(f"wrote {len(result['files'])} files to {args.out} "
          f"in {result['wall_time_s']:.1f} s")
    return 0


def _add_tune(subparsers) -> None:
    p = subparsers.add_parser(
        "tune",
        help="run a tuning study (default: the paper study): result.json and figures",
        description="Tune the gains of a study (TOML) within its simulation budget; compare "
        "the start gains, the baselines at the same budget and the tuned gains on held-out "
        "disturbances. Interrupted runs resume from DIR/checkpoint.",
    )
    p.add_argument("study", nargs="?", default=None, metavar="STUDY.toml",
                   help="study file (default: the paper study shipped in the package)")
    p.add_argument("--simulations", type=positive_int, default=None, metavar="N",
                   help="the tuner's budget, every rollout counted (overrides the study)")
    p.add_argument("--baselines", default=None, metavar="LIST",
                   help="comma-separated baselines at the same budget: random, cmaes, tpe "
                   "(overrides the study; 'none' for none)")
    p.add_argument("--pareto", action="store_true",
                   help="also tune the front of the error (the study objective's: the RMS error, "
                   "or a bilateral study's force error) against RMS force (pareto.json, pareto.png)")
    p.add_argument("--out", type=out_dir, default=None, metavar="DIR",
                   help="output folder (default: results/tune/<study name>)")
    p.add_argument("--steps", type=non_negative_int, default=None, metavar="N",
                   help="at most N gradient steps (overrides the study)")
    p.add_argument("--horizon", type=positive_float, default=None, metavar="SECONDS",
                   help="rollout horizon (overrides the study)")
    p.add_argument("--seed", type=seed_int, default=None, metavar="INT",
                   help="study seed (overrides the study)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_tune, parser=p)


def _run_tune(args) -> int:
    from pathlib import Path

    from fsmc.app import jobs
    from fsmc._files import OutputDir, safe_name
    from fsmc.studies import study as fstudy

    use_all_cpu_cores()  # before anything starts JAX's backends
    try:
        baselines = None
        if args.baselines is not None:
            baselines = [] if args.baselines.strip() == "none" else [
                m.strip() for m in args.baselines.split(",") if m.strip()]
        st = fstudy.load(args.study, steps=args.steps, horizon=args.horizon, seed=args.seed,
                         simulations=args.simulations, baselines=baselines,
                         pareto=True if args.pareto else None)
        st.scenario()  # the scenario's own checks (horizon vs dt) before any run
    except ValueError as err:
        args.parser.error(str(err))
    name = safe_name(Path(args.study).stem) if args.study else "paper"
    out = args.out or f"results/tune/{name}"
    try:  # the folder, its lock, the saved run's settings and the checkpoint, before any compile
        with OutputDir(out, jobs.TUNE_FILES) as od:
            r = jobs.run_tune_study(st, od, progress=not args.no_progress)
    except ValueError as err:  # fsmc._files.OutputError included (a full disk, a link, ...)
        args.parser.error(str(err))
    h = r["holdout"]
    sims = lambda m: f" ({r['simulations'][m]} simulations)" if m in r["simulations"] else ""
    label = lambda m: "start" if m == "paper" else m  # the start gains are stored as "paper"
    print("held-out RMS error: " + ", ".join(
        f"{label(m)} {v['rms_error']:.3e} m" + sims(m) for m, v in h.items()))
    objective = st.values["tune"]["objective"]
    if objective != "rms_error":  # the study's own objective too (a force error, a weighted sum)
        print("held-out objective (" + (objective if isinstance(objective, str) else
                                        "+".join(objective)) + "): " + ", ".join(
            f"{label(m)} {v['objective']:.4g}" for m, v in h.items()))
    print(f"wrote {len(r['files'])} files to {out}")
    return 0


def _add_sweep(subparsers) -> None:
    from fsmc.app import sweep_job

    sweep_job.add_parser(subparsers)


def _add_identify(subparsers) -> None:
    p = subparsers.add_parser(
        "identify",
        help="fit the plant to a recorded run: plant.toml, identify.json and fit figures",
        description="Fit masses, friction and gravity load of the axes to a recorded run (CSV "
        "or NPZ with columns t, q1..qn [m], F1..Fn [N]; see fsmc.identification.records) by replaying the "
        "recorded forces through the plant model; write the plant as a study fragment.")
    p.add_argument("data", nargs="?", default=None, metavar="DATA",
                   help="the record (default: the example shipped with fsmc, a stage that is "
                        "not the paper plant)")
    p.add_argument("--out", type=out_dir, default="results/identify", metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--start", default=None, metavar="STUDY",
                   help="a study whose plant (and axis names) start the fit (default: the "
                        "paper's leg on each axis of the record)")
    p.add_argument("--params", default="mass,viscous,coulomb,gravity_load", metavar="LIST",
                   help="comma-separated plant fields to fit (default: %(default)s)")
    p.add_argument("--holdout", type=float, default=0.25, metavar="FRACTION",
                   help="the last fraction of the record kept for validation (default: %(default)s)")
    p.add_argument("--segment", type=positive_float, default=0.1, metavar="SECONDS",
                   help="length of the open-loop shooting segments (default: %(default)s)")
    p.add_argument("--n-sub", type=positive_int, default=None, metavar="N",
                   help="RK4 substeps per sample of the replay (default: the --start study's "
                        "integration step, [scenario] dt / n_sub, else 1; a stiff transmission "
                        "needs several)")
    p.add_argument("--iterations", type=positive_int, default=30, metavar="N",
                   help="Levenberg-Marquardt iterations at most (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run_identify, parser=p)


def _run_identify(args) -> int:
    from fsmc.app import examples, identify_job

    data = args.data or examples.example_path()
    params = tuple(x.strip() for x in args.params.split(",") if x.strip())
    try:
        plant0 = names = None
        sensor, step = "motor", None
        if args.start is not None:
            import jax

            from fsmc.studies import study as fstudy

            with jax.enable_x64(True):  # the start's fields as written (the fit runs in float64)
                st = fstudy.load(args.start)
            plant0, names = st.plant(), st.machine().axis_names
            sensor = st.controller().sensor_location  # where the study's axes are measured
            sc = st.scenario()
            step = float(sc.dt) / int(sc.n_sub)  # the study's integration step
        import warnings

        from fsmc.identification.identify import IdentificationWarning

        with warnings.catch_warnings():  # said once, below, as the command's own warning
            warnings.simplefilter("ignore", IdentificationWarning)
            r = identify_job.run_identification(data, args.out, plant0=plant0, names=names,
                                                params=params, holdout=args.holdout,
                                                segment=args.segment,
                                                progress=not args.no_progress,
                                                sensor_location=sensor, n_sub=args.n_sub,
                                                integration_step=step,
                                                iterations=args.iterations)
    except ValueError as err:
        args.parser.error(str(err))
    rms = ", ".join(f"{1e9 * v:.3g}" for v in r["validation_rms_m"] if v is not None)
    print(f"fitted {', '.join(r['params'])} to {data} in {r['wall_time_s']:.1f} s "
          f"(held-out residual RMS {rms or 'n/a'} nm per axis)")
    print(f"wrote {len(r['files'])} files to {args.out}")
    trouble = []
    if not r["converged"]:
        trouble.append(f"the fit did not converge in {args.iterations} iterations (raise "
                       "--iterations, or start closer with --start)")
    if r["undetermined"]:
        trouble.append(f"the record does not determine {', '.join(r['undetermined'])} (one of "
                       "many values that fit equally well, standard deviation inf): fit fewer "
                       "--params or record motion that excites them")
    for line in trouble:
        print(f"fsmc identify: warning: {line}", file=sys.stderr)
    return 1 if trouble else 0


def _add_bench(subparsers) -> None:
    from fsmc.app import bench

    bench.add_parser(subparsers)


def _add_analyze(subparsers) -> None:
    from fsmc.app import analyze

    analyze.add_parser(subparsers)


def _add_export(subparsers) -> None:
    from fsmc.app import export_job

    export_job.add_parser(subparsers)


def _add_machines(subparsers) -> None:
    p = subparsers.add_parser(
        "machines", help="list the catalogue of machines (a study selects one: [machine] name)",
        description="The shipped machines: their number of axes, axes and function coordinates "
        "with units, and where their numbers come from.")
    p.set_defaults(func=_run_machines, parser=p)


def _run_machines(args) -> int:
    from fsmc import machines

    for name in machines.names():
        m = machines.get(name)
        print(f"{name} (n = {m.n})")
        print(f"  axes:        {', '.join(a.label for a in m.axes)}")
        print(f"  coordinates: {', '.join(c.label for c in m.coordinates)}")
        if m.roles is not None:
            print(f"  roles:       {', '.join(m.roles)}")
        print(f"  source:      {m.source}")
    return 0


SUBCOMMANDS = (_add_reproduce, _add_tune, _add_sweep, _add_identify, _add_analyze, _add_bench,
               _add_export, _add_machines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fsmc",
        description="Function-space sliding-mode motion control: simulation and studies.",
    )
    from fsmc import __version__

    parser.add_argument("--version", action="version", version=f"fsmc {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    for name, sub in subparsers.choices.items():
        # every command that compiles, but the benchmark, which times compilation itself
        if name not in ("machines", "bench"):
            sub.add_argument(
                "--compile-cache", default=os.environ.get("FSMC_COMPILE_CACHE") or None,
                metavar="DIR", help="keep compiled programs in DIR and reuse them in later "
                "runs (default: $FSMC_COMPILE_CACHE if set, else off)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the subcommand; returns its exit
    code. Invalid arguments exit with code 2 (`SystemExit`) and a message on stderr; Ctrl-C
    ends with code 130 and one line (a tuning run resumes when run again)."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if getattr(args, "compile_cache", None):
        from fsmc.devices import use_compile_cache

        os.environ.setdefault("NPROC", "1")  # one intra-op thread before the cache writes
        try:
            use_compile_cache(args.compile_cache)
        except ValueError as err:
            args.parser.error(str(err))
    try:
        return args.func(args)
    except KeyboardInterrupt:
        hint = "; run the same command again to resume" if args.command == "tune" else ""
        print(f"fsmc {args.command}: interrupted{hint}", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``fsmc`` command: `main`, then exit with its code. After Ctrl-C (code 130) it leaves
    without the interpreter's shutdown: with XLA's threads still running, that shutdown ended
    in a segmentation fault after the "interrupted" line (``fsmc tune`` and ``fsmc sweep``,
    4 of 5 tries); every output file is already written and closed by then."""
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    entry()
