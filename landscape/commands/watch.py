"""`landscape watch`: follow a recording while it is written; live landscapes in a viewer or an .rrd."""

from __future__ import annotations

import argparse
from pathlib import Path

from landscape.args import UsageError, positive_int
from landscape.commands.analyze import (
    add_analysis_options,
    add_output_options,
    positive_float,
    resolution_arg,
)


def add_watch(sub: argparse._SubParsersAction):
    from landscape.watch import CATCH_UP, DEFAULT_EVERY, DEFAULT_STALE_AFTER

    p = sub.add_parser(
        "watch",
        help="follow a recording while it trains: live loss landscapes and indices, then the analysis",
        description="Follow RUN.mcap while it is written (by `landscape train`, ActorCriticRecorder or the "
        "SB3 callback): at every --every-th checkpoint, the critic's and the actor's surfaces on the PCA "
        "plane of the run so far (re-fitted each time the checkpoints double), their indices, TD and "
        "episode totals, logged on the step timeline to a viewer (--spawn, --connect) and RUN.watch.rrd. "
        "When the recording is finished, writes the final analysis as `landscape analyze` with the same "
        "options (its --timeline is 8 unless given; the live surfaces use every recorded checkpoint). It "
        "only reads the recording.",
    )
    p.add_argument("run", type=Path, help="a recording being written (it may not exist yet)")
    p.add_argument(
        "--every",
        type=positive_int,
        default=DEFAULT_EVERY,
        metavar="N",
        help=f"live surfaces at every N-th recorded checkpoint (default {DEFAULT_EVERY}); when the watcher "
        "falls behind it skips to the newest and says so",
    )
    p.add_argument(
        "--live-resolution",
        type=resolution_arg,
        default=31,
        metavar="R",
        help="grid points per axis of the live surfaces, odd (default 31; the final analysis: --resolution)",
    )
    p.add_argument(
        "--spawn", action="store_true", help="start a Rerun viewer and stream the live surfaces to it"
    )
    p.add_argument("--connect", default=None, metavar="URL", help="stream to a running viewer at URL")
    p.add_argument("--rrd", type=Path, default=None, help="the live .rrd (default RUN.watch.rrd)")
    p.add_argument("--no-rrd", action="store_true", help="no live .rrd (with --spawn or --connect)")
    p.add_argument(
        "-o", "--output", type=Path, default=None, help="the final analysis .rrd (default RUN.analysis.rrd)"
    )
    p.add_argument("--no-final", action="store_true", help="no final analysis when the recording ends")
    p.add_argument(
        "--poll", type=positive_float, default=1.0, metavar="S", help="seconds between looks (default 1)"
    )
    p.add_argument(
        "--writer-pid",
        type=positive_int,
        default=None,
        metavar="PID",
        help="the writing process: when it is gone without finishing the file, watching ends",
    )
    p.add_argument(
        "--stale-after",
        type=positive_float,
        default=DEFAULT_STALE_AFTER,
        metavar="S",
        help=f"without --writer-pid: a file that has not grown for S seconds ends the watch (default "
        f"{DEFAULT_STALE_AFTER:.0f})",
    )
    p.add_argument(
        "--catch-up",
        type=positive_int,
        default=CATCH_UP,
        metavar="N",
        help=f"live surfaces at most for what was recorded before the watcher started (default {CATCH_UP})",
    )
    p.add_argument(
        "--nice", type=int, default=0, metavar="N", help="lower the watcher's priority by N (e.g. 19)"
    )
    add_analysis_options(p)
    add_output_options(p)
    p.set_defaults(timeline=8)
    return run_watch


def run_watch(args: argparse.Namespace) -> int:
    import os
    import time

    import numpy as np

    from landscape.args import grid_resolution
    from landscape.commands.analyze import analysis_options, print_analysis
    from landscape.study import spawn_viewer
    from landscape.watch import WatchOptions, watch

    if args.no_rrd and args.rrd is not None:
        raise UsageError("give --rrd or --no-rrd, not both")
    if args.no_rrd and not (args.spawn or args.connect):
        raise UsageError("--no-rrd leaves the live surfaces nowhere: add --spawn or --connect")
    if args.spawn and args.connect:
        raise UsageError("give --spawn or --connect, not both")
    if args.connect is not None:
        check_viewer_url(args.connect)
    analysis = analysis_options(args)
    live_rrd = None if args.no_rrd else (args.rrd or args.run.with_suffix(".watch.rrd"))
    options = WatchOptions(
        every=args.every,
        resolution=grid_resolution(args.live_resolution),
        samples=analysis.samples,
        probes=analysis.probes,
        poll=args.poll,
        writer_pid=args.writer_pid,
        stale_after=args.stale_after,
        final=not args.no_final,
        catch_up=args.catch_up,
    )
    if args.nice:
        os.nice(args.nice)
    live_url = (
        spawn_viewer(str(live_rrd or args.run.with_suffix(".watch.rrd"))) if args.spawn else args.connect
    )
    t0 = time.perf_counter()
    result = watch(args.run, options, analysis, live_rrd=live_rrd, live_url=live_url, out=args.output,
                   force=args.force, say=lambda line: print(line, flush=True))  # fmt: skip
    lags, seconds = result.following(result.lag_checkpoints), result.following(result.lag_seconds)
    print(
        f"watched {args.run} for {time.perf_counter() - t0:.1f} s: "
        f"{len(result.steps['critic'])} critic and {len(result.steps['actor'])} actor surfaces "
        f"({sum(result.catching_up)} catching up on what was recorded before), {result.skipped} skipped"
        + (f"; while following, behind the newest checkpoint by {np.median(lags):.0f} checkpoints (median, "
           f"max {max(lags)}), {np.median(seconds):.1f} s (median, max {max(seconds):.1f})" if lags else "")
    )  # fmt: skip
    if live_rrd is not None:
        print(f"live surfaces: {live_rrd}")
    if result.analysis is not None:
        print_analysis(args.run, result.analysis, result.final_path, also=(live_rrd,) if live_rrd else ())
    return 0


def check_viewer_url(url: str) -> None:
    """Refuse, as a usage error, a ``--connect`` URL that Rerun cannot stream to."""
    import rerun as rr

    try:
        rr.GrpcSink(url)
    except (RuntimeError, ValueError) as exc:
        raise UsageError(f"--connect {url}: {str(exc).splitlines()[0]}") from None
