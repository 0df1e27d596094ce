"""`landscape sweep`: train and analyse a grid of configurations × seeds as Ray tasks (or local processes)."""

from __future__ import annotations

import argparse
from pathlib import Path

from landscape.args import positive_int


def add_sweep(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "sweep",
        help="train and analyse a grid of configurations × seeds on Ray (or local processes)",
        description="Run every trial (configuration × seed) of SWEEP.toml, in lockstep groups, as Ray "
        "tasks (or, with --local or without Ray installed, in processes of this machine): train, then "
        "analyse; outputs in DIR/<trial-id>/, DIR/manifest.json and DIR/sweep.md. The file format is "
        "documented in landscape/sweep_file.py and the README.",
    )
    p.add_argument("sweep_file", type=Path, metavar="SWEEP.toml", help="the sweep file")
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/sweep/<file name>)")
    p.add_argument(
        "--address",
        default=None,
        help="join this Ray cluster (auto or HOST:PORT); default: a local cluster for this sweep",
    )
    p.add_argument(
        "--local",
        action="store_true",
        help="run the tasks in processes of this machine instead of on Ray (also the default where Ray "
        "is not installed); --num-cpus of them",
    )
    p.add_argument("--resume", action="store_true", help="re-run only the trials not finished in --out")
    p.add_argument("--force", action="store_true", help="delete a previous sweep in --out and start over")
    p.add_argument(
        "--max-parallel",
        type=positive_int,
        default=None,
        help="at most N tasks (lockstep groups of trials) at once",
    )
    p.add_argument(
        "--num-cpus",
        type=positive_int,
        default=None,
        help="CPUs of the local cluster or --local pool (default: all)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return run_sweep_command


def run_sweep_command(args: argparse.Namespace) -> int:
    from landscape.outputs import written_summary
    from landscape.sweep import run_sweep
    from landscape.sweep_file import load_sweep

    sweep = load_sweep(args.sweep_file)
    out = args.out if args.out is not None else Path("runs/sweep") / args.sweep_file.stem
    result = run_sweep(
        sweep,
        out,
        address=args.address,
        local=args.local,
        resume=args.resume,
        force=args.force,
        max_parallel=args.max_parallel,
        num_cpus=args.num_cpus,
        progress=not args.no_progress,
    )
    statuses = [r["status"] for r in result.records.values()]
    print(
        f"{len(result.ran)} trials run in {result.seconds:.1f} s; {statuses.count('finished')} finished, "
        f"{statuses.count('failed')} failed of {len(statuses)}. Report: {out / 'sweep.md'}"
    )
    for trial_id in result.ran:  # a retried trial: where its unfinished attempt's recording went
        record = result.records[trial_id]
        partial = record.get("partial")
        if isinstance(partial, dict):
            kept = "salvaged recording" if partial["complete"] else "torn recording (could not be recovered)"
            print(
                f"  {trial_id}: {record['status']} on attempt {record['attempts']}; attempt "
                f"{partial['attempt']}'s {kept}: {out / partial['path']}"
            )
    print(written_summary(out))
    print(f"open it with: rerun {out / 'sweep.rrd'}")
    return 0 if "failed" not in statuses else 1
