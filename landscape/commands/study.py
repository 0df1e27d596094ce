"""`landscape study`: reproduce the paper - train all variants, analyse, compare, report."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from landscape.args import (
    add_watch_option,
    grid_resolution,
    parse_seeds,
    positive_int,
    training_length,
    usable_cpus,
)
from landscape.commands.analyze import resolution_arg
from landscape.outputs import WEB_VIEWER_URL, written_summary

#: The paper's protocol (Section 3.2): 100 episodes of up to 5000 steps.
PAPER_EPISODES, PAPER_STEPS = 100, 5000


#: The quick look: long enough for the delayed actors to leave their 10,000-step freeze, on grids
#: of a third the points (the grids are most of a run's analysis).
QUICK = {"episodes": 30, "steps": 2500, "resolution": 31}
#: Grid points per axis of the full study.
RESOLUTION = 51


def add_study(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "study",
        help="reproduce the paper: train all variants, analyse, compare, report",
        description="Train the paper's ADHDP variants (in lockstep), analyse every run and write "
        "OUT/study.rrd (open it with `rerun`) and OUT/report.md beside the per-run recordings.",
    )
    p.add_argument("--variants", default="all", help="all, or a comma list of variants")
    p.add_argument("--seeds", default="0", help="seeds: 0, 0-3 or 0,2,5 (default 0)")
    p.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        help=f"episodes per run (default {PAPER_EPISODES}; --quick: {QUICK['episodes']})",
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help=f"steps per episode (default {PAPER_STEPS}; --quick: {QUICK['steps']})",
    )
    p.add_argument("--out", type=Path, default=Path("runs/study"), help="output folder (default runs/study)")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"{QUICK['episodes']} episodes × {QUICK['steps']} steps, {QUICK['resolution']} × "
        f"{QUICK['resolution']} grids: a first look in under a minute",
    )
    p.add_argument("--spawn", action="store_true", help="also stream to a live Rerun viewer while training")
    add_watch_option(p, "beside the study's own analysis of it")
    p.add_argument(
        "--resolution",
        type=resolution_arg,
        default=None,
        help=f"landscape grid points per axis, odd (default {RESOLUTION}; --quick: {QUICK['resolution']})",
    )
    p.add_argument(
        "--hessian",
        action="store_true",
        help="also each network's Hessian λ_max, λ_min and trace at its final checkpoint",
    )
    p.add_argument(
        "--checkpoints",
        default="all",
        choices=("all", "episode-ends"),
        help="the checkpoints of trajectories and planes: all (default) or the paper's episode ends",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes that train lockstep groups and analyse in parallel, one thread each "
        "(default: the CPUs this process may use; 1: everything in this process)",
    )
    p.add_argument(
        "--rrd",
        action="store_true",
        help="also write each run's own Rerun .rrd beside its MCAP (the viewer's copy of the run, "
        "about twice the MCAP's size; study.rrd has the study's views either way)",
    )
    p.add_argument("--force", action="store_true", help="replace a previous study in OUT")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return run_study_command


def run_study_command(args: argparse.Namespace) -> int:
    from analysis.defaults import check_resolution
    from analysis.evaluation import DEFAULT_STARTS
    from analysis.run import AnalysisOptions
    from analysis.truth import coarse_stride
    from landscape.commands.train import parse_variants
    from landscape.study import run_study

    variants = parse_variants(args.variants)
    seeds = parse_seeds(args.seeds)
    episodes, steps = training_length(
        args.episodes or (QUICK["episodes"] if args.quick else PAPER_EPISODES),
        args.steps or (QUICK["steps"] if args.quick else PAPER_STEPS),
    )
    resolution = grid_resolution(args.resolution or (QUICK["resolution"] if args.quick else RESOLUTION))
    t0 = time.perf_counter()
    result = run_study(
        variants,
        seeds,
        episodes=episodes,
        steps=steps,
        out=args.out,
        analysis=AnalysisOptions(
            resolution=resolution,
            hessian=args.hessian,
            checkpoints=args.checkpoints,
            truth=True,
            truth_stride=coarse_stride(check_resolution(resolution)),
            starts=DEFAULT_STARTS,
        ),
        force=args.force,
        spawn=args.spawn,
        progress=not args.no_progress,
        workers=args.workers or usable_cpus(),
        rrd=args.rrd,
        watch=args.watch,
    )
    total = time.perf_counter() - t0
    print(
        f"study done in {total:.0f} s (training {result.train_seconds:.0f} s, analysis "
        f"{result.analysis_seconds:.0f} s)"
    )
    print(f"  report:     {result.out / 'report.md'}")
    print(f"  recording:  {result.out / 'study.rrd'}")
    own_rrd = " (+ .rrd)" if args.rrd or args.spawn else ""
    print(f"  runs:       {result.out}/<variant>-seed<N>.mcap{own_rrd}")
    print(written_summary(result.out))
    print(f"open it with: rerun {result.out / 'study.rrd'}")
    print(
        f"or in a browser: rerun --web-viewer --bind 127.0.0.1 {result.out / 'study.rrd'}"
        f"  (then open {WEB_VIEWER_URL})"
    )
    return 0
