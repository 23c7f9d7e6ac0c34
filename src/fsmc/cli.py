"""The ``fsmc`` command line.

Each subcommand is one ``_add_<name>(subparsers)`` function that registers its parser and
sets ``func`` to the function that runs it (``func(args) -> exit code``); `SUBCOMMANDS`
lists them. Bad argument values are rejected by argparse (message naming the value, exit
code 2) before anything is simulated.

Example:
    $ fsmc reproduce --out results/paper --horizon 10 --key 0
"""

from __future__ import annotations

import argparse
import math
import sys


def positive_float(text: str) -> float:
    """argparse type: a positive, finite float."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive, finite number, got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text!r}")
    return value


def _add_reproduce(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="rerun the paper's simulation study (figures, metrics.json, metrics.md)",
        description="Simulate the paper scenario for every estimator, with the quantised "
        "and the ideal position sensor; write Figs. 2-5, comparisons and metrics to --out.",
    )
    p.add_argument("--out", default="results/paper", metavar="DIR",
                   help="output folder (default: %(default)s)")
    p.add_argument("--horizon", type=positive_float, default=10.0, metavar="SECONDS",
                   help="simulated time per run, >= one sample of 1e-4 s (default: %(default)s)")
    p.add_argument("--key", type=non_negative_int, default=0, metavar="INT",
                   help="PRNG key of the disturbance, shared by all runs (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--float32", action="store_true",
                   help="simulate in float32 instead of float64")
    p.set_defaults(func=_run_reproduce, parser=p)


def _run_reproduce(args) -> int:
    from fsmc.reproduce import run_reproduction
    from fsmc.scenario import paper_scenario

    try:  # the scenario's own checks (e.g. a horizon shorter than one sample), before any run
        paper_scenario(args.horizon)
    except ValueError as err:
        args.parser.error(f"argument --horizon: {err}")
    result = run_reproduction(args.out, horizon=args.horizon, key=args.key,
                              progress=not args.no_progress, x64=not args.float32)
    print(f"wrote {len(result['files'])} files to {args.out} "
          f"in {result['wall_time_s']:.1f} s")
    return 0


SUBCOMMANDS = (_add_reproduce,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fsmc",
        description="Function-space sliding-mode motion control: simulation and studies.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``) and run the subcommand; returns its exit
    code. Invalid arguments exit with code 2 (`SystemExit`) and a message on stderr."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
