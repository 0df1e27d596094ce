"""`landscape train`: train ADHDP variants and record every step."""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.config import DEFAULT_VARIANTS, VARIANTS
from landscape.args import UsageError, add_watch_option, parse_seeds, positive_int, training_length
from landscape.planner import CHECKPOINTS_PER_RUN, MAX_WEIGHTS_EVERY, checkpoint_stride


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
        default=None,
        help="record weight vectors every N steps and at each episode end (default: about "
        f"{CHECKPOINTS_PER_RUN} per run, at most every {MAX_WEIGHTS_EVERY} steps)",
    )
    p.add_argument("--no-rrd", action="store_true", help="write MCAP only, no Rerun .rrd")
    p.add_argument("--force", action="store_true", help="overwrite existing recordings")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_watch_option(p, "then its final analysis")
    return run_train


def run_train(args: argparse.Namespace) -> int:
    from agents.train import format_summary, output_paths, train_agents
    from landscape.outputs import written_summary

    variants = parse_variants(args.variant)
    if args.seed is not None and args.seeds is not None:
        raise UsageError("give --seed or --seeds, not both")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed must be non-negative, got {args.seed}")
    seeds = parse_seeds(args.seeds) if args.seeds is not None else [0 if args.seed is None else args.seed]
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"{args.out}: exists and is not a directory")
    episodes, steps = training_length(args.episodes, args.steps)
    agents = output_paths(args.out, [VARIANTS[v] for v in variants], seeds)
    watcher = Watcher(agents[0].path, ["--force"] if args.force else []) if args.watch else None
    summaries = train_agents(
        agents,
        episodes=episodes,
        steps=steps,
        weights_every=args.weights_every or checkpoint_stride(episodes, steps),
        rrd=not args.no_rrd,
        force=args.force,
        progress=not args.no_progress,
        on_step=watcher.on_step if watcher is not None else None,
    )
    print(format_summary(summaries))
    written = [a.path for a in agents] + ([] if args.no_rrd else [a.path.with_suffix(".rrd") for a in agents])
    print(written_summary([p for p in written if p.exists()]))
    if watcher is not None:
        watcher.wait()
    return 0


class Watcher:
    """``--watch``: ``landscape watch`` on one recording, started once the training has created it
    (its first block of steps), output to RUN.watch.log; :meth:`wait` for its final analysis."""

    def __init__(self, recording: Path, arguments: list[str]) -> None:
        self.recording, self.arguments, self.process = recording, arguments, None
        self.log = recording.with_suffix(".watch.log")

    def on_step(self, step: int) -> None:
        if self.process is None:
            from agents.watching import start_watcher

            self.process = start_watcher(self.recording, self.arguments, log=self.log)

    def wait(self) -> None:
        if self.process is None:
            return
        print(f"waiting for the watcher of {self.recording} (its log: {self.log})", flush=True)
        code = self.process.wait()
        lines = self.log.read_text(errors="replace").splitlines() if self.log.exists() else []
        tail = [line for line in lines if not line.startswith("step ")][-12:]
        print("\n".join(f"  watch: {line}" for line in tail))
        if code != 0:
            print(f"landscape train: warning: the watcher ended with status {code} (see {self.log})")
