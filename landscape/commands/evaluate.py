"""`landscape evaluate`: a spacecraft run's final actor flown from random start states."""

from __future__ import annotations

import argparse
from pathlib import Path

from analysis.evaluation import DEFAULT_MAX_ANGLE_DEG, DEFAULT_MAX_RATE, DEFAULT_START_SEED, DEFAULT_STARTS
from landscape.args import positive_int


def add_evaluate(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "evaluate",
        help="fly a run's final actor from random start states: success rate, final error by start angle",
        description="Greedy episodes of RUN.mcap's final actor (no exploration noise, no learning) from N "
        "random start attitudes and rates, judged by the run's success criterion; writes OUT.mcap (stream "
        "'starts'), OUT.rrd and OUT.md (default OUT: RUN.evaluate.mcap).",
    )
    p.add_argument("run", type=Path, help="a recording written by `landscape train`")
    p.add_argument("-o", "--output", type=Path, default=None, help="output .mcap (default RUN.evaluate.mcap)")
    p.add_argument(
        "--starts", type=positive_int, default=DEFAULT_STARTS, help=f"start states (default {DEFAULT_STARTS})"
    )
    p.add_argument("--max-angle", type=float, default=DEFAULT_MAX_ANGLE_DEG, metavar="DEG",
                   help=f"largest start angle, degrees (default {DEFAULT_MAX_ANGLE_DEG:g})")  # fmt: skip
    p.add_argument("--max-rate", type=float, default=DEFAULT_MAX_RATE, metavar="RAD_S",
                   help=f"largest initial body rate, rad/s (default {DEFAULT_MAX_RATE:g})")  # fmt: skip
    p.add_argument(
        "--seed",
        type=int,
        default=DEFAULT_START_SEED,
        help=f"seed of the start states (default {DEFAULT_START_SEED})",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    return run_evaluate


def run_evaluate(args: argparse.Namespace) -> int:
    from landscape.evaluate import evaluate_file
    from landscape.outputs import written_summary

    result, out = evaluate_file(
        args.run, args.output, force=args.force, starts=args.starts, max_angle_deg=args.max_angle,
        max_rate=args.max_rate, seed=args.seed,
    )  # fmt: skip
    print(
        f"{args.run}: {int(result.success.sum())} of {len(result.success)} random starts succeeded "
        f"({result.success_rate:.0%}; angles up to {result.max_angle_deg:g}°, rates up to "
        f"{result.max_rate:g} rad/s)"
    )
    print(written_summary([out, out.with_suffix(".rrd"), out.with_suffix(".md")]))
    print(f"open with: rerun {out.with_suffix('.rrd')}")
    return 0
