"""``landscape compare RUN.mcap ... -o OUT.rrd``."""

from __future__ import annotations

import argparse
from pathlib import Path

from analysis.defaults import COMPARE_DIRECTIONS, DEFAULT_POINTS
from landscape.args import grid_resolution, positive_int
from landscape.commands.analyze import add_budget_options, add_grid_options, add_output_options


def add_compare(sub: argparse._SubParsersAction):

    p = sub.add_parser(
        "compare",
        help="several runs on one plane: surfaces, trajectories and interpolation barriers, as an .rrd",
        description="Put the runs RUN.mcap ... on one plane per network (PCA over all their checkpoints, "
        "or the first run's Hessian plane), draw every run's loss surface with every trajectory on it, "
        "and interpolate between the runs' final weights; write OUT.rrd, OUT.npz and OUT.md. The runs' "
        "networks must have the same shapes.",
    )
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN.mcap", help="two or more recordings")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .rrd (.npz and .md beside it)")
    add_grid_options(p, " per run")
    p.add_argument(
        "--directions",
        choices=COMPARE_DIRECTIONS,
        default="pca",
        help="pca: PCA over every run's checkpoints (default); hessian: the first run's top two Hessian "
        "eigenvectors at its final checkpoint",
    )
    p.add_argument(
        "--points",
        type=positive_int,
        default=DEFAULT_POINTS,
        help=f"values of t in [-0.25, 1.25] per interpolation (default {DEFAULT_POINTS})",
    )
    add_budget_options(p)
    add_output_options(p)
    return run_compare


def run_compare(args: argparse.Namespace) -> int:
    import time

    from analysis.compare import CompareOptions
    from landscape.compare import compare_files, output_paths
    from landscape.outputs import written_summary
    from landscape.reports.analysis import fmt
    from landscape.views.compare import TITLES

    options = CompareOptions(
        resolution=grid_resolution(args.resolution),
        samples=args.samples,
        probes=args.probes,
        directions=args.directions,
        points=args.points,
        device=args.device,
        progress=not args.no_progress,
        max_memory=args.max_memory,
        max_flops=args.max_flops,
    )
    t0 = time.perf_counter()
    result, out = compare_files(args.runs, args.output, options, force=args.force)
    print(f"compared {len(result.paths)} runs in {time.perf_counter() - t0:.1f} s")
    for network, net in result.networks.items():
        barriers = ", ".join(
            f"{result.labels[a]} → {result.labels[b]} {fmt(line.barrier)}" for a, b, line in net.between
        )
        print(f"  {TITLES[network].lower():<18} interpolation barrier: {barriers}")
    rrd, npz, md = output_paths(out)
    print(written_summary([rrd, npz, md]))
    print(f"open with: rerun {rrd}")
    return 0
