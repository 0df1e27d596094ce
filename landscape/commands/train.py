"""`landscape train`: train ADHDP variants and record every step."""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.config import DEFAULT_VARIANTS, VARIANTS
from landscape.args import UsageError, parse_seeds, positive_int
from telemetry import DEFAULT_WEIGHTS_EVERY


def parse_variants(text: str) -> list[str]:
    """``"all"`` (:data:`agents.config.DEFAULT_VARIANTS`) or a comma list of :data:`agents.VARIANTS` names."""
    names = list(DEFAULT_VARIANTS) if text == "all" else [v.strip() for v in text.split(",") if v.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown or not names:
        raise UsageError(
            f"unknown variant {', '.join(unknown) or text!r}; choose from {', '.join(VARIANTS)} or all"
        )
    return names


def add_train(sub: argparse._SubParsersAction):
    p = sub.add_parser(
        "train",
        help="train ADHDP variants online and record every step",
        description="Train the paper's ADHDP variants on SpacecraftAttitude-v0. All "
        "(variant, seed) runs train in lockstep; each writes DIR/VARIANT-seedN.mcap (+ .rrd).",
    )
    p.add_argument(
        "--variant",
        default="basic",
        help=f"one of {', '.join(VARIANTS)}, a comma list, or all ({', '.join(DEFAULT_VARIANTS)})",
    )
    p.add_argument("--episodes", type=positive_int, default=100, help="episodes per run (default 100)")
    p.add_argument("--steps", type=positive_int, default=5000, help="steps per episode (default 5000)")
    p.add_argument("--seed", type=int, default=None, help="one seed (default 0)")
    p.add_argument("--seeds", default=None, help="several seeds: 0-7 or 0,2,5 (trained in lockstep)")
    p.add_argument("--out", type=Path, default=Path("runs/train"), help="output folder (default runs/train)")
    p.add_argument(
        "--weights-every",
        type=positive_int,
        default=DEFAULT_WEIGHTS_EVERY,
        help=f"record weight vectors every N steps and at each episode end (default {DEFAULT_WEIGHTS_EVERY})",
    )
    p.add_argument("--no-rrd", action="store_true", help="write MCAP only, no Rerun .rrd")
    p.add_argument("--force", action="store_true", help="overwrite existing recordings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return run_train


def run_train(args: argparse.Namespace) -> int:
    from agents.train import format_summary, output_paths, train_agents

    variants = parse_variants(args.variant)
    if args.seed is not None and args.seeds is not None:
        raise UsageError("give --seed or --seeds, not both")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    seeds = parse_seeds(args.seeds) if args.seeds is not None else [0 if args.seed is None else args.seed]
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"{args.out}: exists and is not a directory")
    agents = output_paths(args.out, [VARIANTS[v] for v in variants], seeds)
    summaries = train_agents(
        agents,
        episodes=args.episodes,
        steps=args.steps,
        weights_every=args.weights_every,
        rrd=not args.no_rrd,
        force=args.force,
        progress=not args.no_progress,
    )
    print(format_summary(summaries))
    return 0
