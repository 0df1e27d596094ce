"""How much ``landscape watch`` slows the training it watches, and how far behind its surfaces run.

In one invocation: the same recorded training run (one ADHDP agent, MCAP + .rrd) alone and with
``--watch`` (the watcher a separate process at nice 19, one thread, as ``landscape train --watch``
starts it), ``--pairs`` times (alternating which goes first) after a warm-up that compiles the
kernels. Prints each pair's training seconds (the trainer's own clock, to its last step), their
ratio, when the watcher first looked, and its lag behind the newest recorded checkpoint while it
followed (checkpoints and seconds, from its log).

    python benchmarks/watch_bench.py [--variant remedy] [--episodes 600] [--steps 5000] [--pairs 3] [--no-rrd]
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

from agents.config import VARIANTS
from agents.train import output_paths, train_agents
from landscape.commands.train import Watcher


def train_once(
    folder: Path, variant: str, episodes: int, steps: int, watch: bool, rrd: bool = True
) -> tuple[float, str]:
    agents = output_paths(folder, [VARIANTS[variant]], [0])
    watcher = Watcher(agents[0].path, ["--force", "--no-final"]) if watch else None
    t0 = time.perf_counter()
    summaries = train_agents(
        agents, episodes=episodes, steps=steps, weights_every=max(1, episodes * steps // 250), force=True,
        progress=False, on_step=watcher.on_step if watcher else None, rrd=rrd,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    del summaries
    log = ""
    if watcher is not None and watcher.process is not None:
        watcher.process.wait()
        log = watcher.log.read_text()
    return seconds, log


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="remedy")
    p.add_argument("--episodes", type=int, default=600)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--no-rrd", action="store_true", help="the training writes MCAP only (no Rerun .rrd)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        train_once(folder, args.variant, 2, 500, watch=False)  # compile, warm the caches
        ratios, lags, seconds_behind, skipped, starts = [], [], [], [], []
        for pair in range(args.pairs):
            run = (folder, args.variant, args.episodes, args.steps)
            order = (False, True) if pair % 2 == 0 else (True, False)  # alternate which goes first
            times = {}
            for watch in order:
                times[watch] = train_once(*run, watch=watch, rrd=not args.no_rrd)
            (alone, _), (watched, log) = times[False], times[True]
            ratios.append(watched / alone)
            steps = re.findall(r"; (\d+) checkpoint\(s\), ([\d.]+) s behind the newest\n", log)  # following
            live = [(int(c), float(s)) for c, s in steps]
            first = re.search(r"first look: (\d+) checkpoints recorded, the first ([\d.]+) s ago", log)
            starts.append(float(first.group(2)) if first else float("nan"))
            lags += [c for c, _ in live]
            seconds_behind += [s for _, s in live]
            summary = re.search(r"(\d+) critic and (\d+) actor surfaces .*?, (\d+) skipped", log)
            skipped.append(summary.groups() if summary else ("?", "?", "?"))
            print(
                f"pair {pair + 1}: training alone {alone:.1f} s, watched {watched:.1f} s: ratio "
                f"{watched / alone:.3f}; watcher: {summary.group(0) if summary else 'no summary'}",
                flush=True,
            )
    print(f"slowdown (watched / alone): median {statistics.median(ratios):.3f}, max {max(ratios):.3f}")
    if lags:
        print(
            f"first look {', '.join(f'{x:.1f}' for x in starts)} s after the run's first checkpoint; then, "
            "following: "
            f"surfaces behind the newest checkpoint: median {statistics.median(lags):.0f} checkpoints "
            f"(max {max(lags)}), median {statistics.median(seconds_behind):.1f} s after it was recorded "
            f"(max {max(seconds_behind):.1f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
