"""``fsmc export [STUDY | RESULT] [--gains FILE] [--out DIR] [--float] [--verify]``.

Writes the study's controller, with the gains of a tuning result or a gains file, as C99
(`fsmc.export.c_controller`); with ``--verify`` compiles it and replays the study's scenario
through it (`fsmc.export.verify`), printing the force error, the code size and the time per
`fsmc_step` call, and exits 1 if the forces differ from the simulator's beyond tolerance.
"""

from __future__ import annotations

from fsmc.app.args import file_path, out_dir

import json
import sys
from pathlib import Path

DEFAULT_OUT = "results/export"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="write the controller as dependency-free C (and verify it against the simulator)",
        description="Write the study's controller with the given gains as C99 "
        "(fsmc_controller.h/.c, a replay program and a Makefile). STUDY is a study TOML (default: "
        "the paper study); RESULT is the result.json of fsmc tune (or its folder), whose tuned "
        "gains are exported unless --gains is given.")
    p.add_argument("source", nargs="?", default=None, metavar="STUDY | RESULT",
                   help="a study TOML or a tune job's result.json or folder (default: the paper study)")
    p.add_argument("--gains", type=file_path, default=None, metavar="FILE",
                   help="gains to export (a gains JSON or TOML, a saved result, a result.json); "
                   "default: a result's tuned gains, a study's start gains")
    p.add_argument("--out", type=out_dir, default=None, metavar="DIR",
                   help=f"output folder (default: {DEFAULT_OUT}/<name>)")
    p.add_argument("--float", dest="float32", action="store_true",
                   help="float arithmetic (targets without double); default double")
    p.add_argument("--verify", action="store_true",
                   help="compile the code, replay the study's scenario through it and compare "
                   "the forces with the simulator's")
    p.add_argument("--sanitize", action="store_true",
                   help="with --verify: build the replay with the address and undefined-"
                   "behaviour sanitizers")
    p.add_argument("--cc", default=None, metavar="COMPILER",
                   help="C compiler for --verify (default: $CC, cc, gcc or clang)")
    p.set_defaults(func=run, parser=p)


def _study_of_result(path: Path):
    """(study, result.json path) of a tune result: the system it recorded, else its study file."""
    from fsmc.studies import study as fstudy

    file = path / "result.json" if path.is_dir() else path
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ValueError(f"{file}: cannot read a tune result ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("settings"), dict):
        raise ValueError(f"{file}: not the result.json of fsmc tune (no 'settings')")
    if isinstance(data.get("system"), dict):
        return fstudy.from_dict({**data["system"], **data["settings"]}, name=str(data.get("study")),
                                base=file.parent), file
    named = Path(str(data.get("study", "")))
    if named.is_file():
        return fstudy.load(named), file
    raise ValueError(f"{file}: the result does not record its system and its study "
                     f"{str(named)!r} is not found; give the study file and --gains {file}")


def run(args) -> int:
    import jax

    from fsmc import export
    from fsmc._files import safe_name
    from fsmc.studies import study as fstudy
    from fsmc.tuning.result import load_gains

    if args.sanitize and not args.verify:
        args.parser.error("--sanitize applies to the replay of --verify; give --verify too")
    # the study is built in the export's precision, so that its numbers are not rounded first
    with jax.enable_x64(not args.float32):
        try:
            src = None if args.source is None else Path(args.source)
            gains_file = args.gains
            if src is not None and (src.is_dir() or src.suffix.lower() == ".json"):
                st, result_file = _study_of_result(src)
                gains_file = gains_file or str(result_file)
                name = safe_name(src.parent.name if src.suffix.lower() == ".json" else src.name)
            else:
                st = fstudy.load(args.source)
                name = safe_name(src.stem) if src is not None else "paper"
            plant, controller, scenario = st.plant(), st.controller(), st.scenario()
            # numbers only in a gains file broadcast to the study's n coordinates
            gains = load_gains(gains_file, plant.n) if gains_file else st.gains0()
            env = st.environment()
            f_ref = jax.numpy.asarray(scenario.f_ref)[0]
            source = f"study {st.name}" + (f", gains {gains_file}" if gains_file else ", its start gains")
            ex = export.c_controller(plant, gains, controller, float(scenario.dt),
                                     args.out or f"{DEFAULT_OUT}/{name}",
                                     force_loop=env is not None, f_ref=f_ref,
                                     float32=args.float32, source=source)
        except ValueError as err:
            args.parser.error(str(err))
        size = ex.code_size()
        print(f"wrote {', '.join(ex.files)} to {ex.out_dir} (controller "
              f"{sum(size.values())} bytes of C, n = {ex.n}, dt = {ex.dt:g} s, "
              f"{'float' if ex.float32 else 'double'})")
        if not args.verify:
            return 0
        seed = int(st.values["tune"]["seed"])
        try:
            report = export.verify(ex, scenario, key=jax.random.key(seed), environment=env,
                                   cc=args.cc, sanitize=args.sanitize)
        except (ValueError, RuntimeError) as err:  # no compiler, a failed build or replay
            print(f"fsmc export: the code is written but not verified: {err}", file=sys.stderr)
            return 1
    print(f"verify: {report}")
    return 0 if report.ok else 1
