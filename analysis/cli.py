"""`landscape analyze`: one recording → loss landscapes and trajectories in Rerun, .npz and a report."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_analyze(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "analyze",
        help="loss landscapes and TD trajectories of a recorded run, as an .rrd",
        description="Compute the paper's four indices for RUN.mcap and write OUT.rrd (it opens "
        "together with the training run's .rrd), OUT.npz and OUT.md.",
    )
    p.add_argument("run", type=Path, help="a recording written by `landscape train`")
    p.add_argument("-o", "--output", type=Path, default=None, help="output .rrd (default RUN.analysis.rrd)")
    p.add_argument("--resolution", type=int, default=51, help="grid points per axis, odd (default 51)")
    p.add_argument("--samples", type=int, default=2048, help="critic reference samples (default 2048)")
    p.add_argument("--probes", type=int, default=512, help="actor probe states (default 512)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="where grids are evaluated")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    return run_analyze


def run_analyze(args: argparse.Namespace) -> int:
    import time

    from analysis.run import analyse_file

    for name in ("samples", "probes"):
        if getattr(args, name) < 1:
            from analysis.core import AnalysisError

            raise AnalysisError(f"--{name} must be positive, got {getattr(args, name)}")
    t0 = time.perf_counter()
    result, out = analyse_file(
        args.run,
        args.output,
        resolution=args.resolution,
        samples=args.samples,
        probes=args.probes,
        device=args.device,
        force=args.force,
    )
    print(f"analysed {args.run} in {time.perf_counter() - t0:.1f} s")
    for title, idx in (("critic match loss", result.critic_indices), ("actor loss", result.actor_indices)):
        print(
            f"  {title:<18} min {idx['min']:.4g}  max {idx['max']:.4g}  sharpness {idx['sharpness']:.3g}  "
            f"anisotropy {idx['anisotropy']:.3g}"
        )
    print(f"  actor PC1 explains {result.actor_td.explained_variance:.1%}")
    print(f"wrote {out}, {out.with_suffix('.npz')}, {out.with_suffix('.md')}")
    print(f"open with: rerun {args.run.with_suffix('.rrd')} {out}")
    return 0
