"""How much ``landscape watch`` slows the training it watches, and how far behind its surfaces run.

In one invocation: the same recorded training run (one ADHDP agent, MCAP + .rrd) alone and with
``--watch`` (the watcher a separate process at nice 19, one thread, as ``landscape train --watch``
starts it), alternately ``--pairs`` times after a warm-up that compiles the kernels. Prints each
pair's training seconds (the trainer's own clock, to its last step), their ratio, and the watcher's
lag behind the newest recorded checkpoint (checkpoints and seconds, from its log).

    python benchmarks/watch_bench.py [--variant basic] [--episodes 60] [--steps 5000] [--pairs 3]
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


def train_once(folder: Path, variant: str, episodes: int, steps: int, watch: bool) -> tuple[float, str]:
    agents = output_paths(folder, [VARIANTS[variant]], [0])
    watcher = Watcher(agents[0].path, ["--force", "--no-final"]) if watch else None
    t0 = time.perf_counter()
    summaries = train_agents(
        agents, episodes=episodes, steps=steps, weights_every=max(1, episodes * steps // 250), force=True,
        progress=False, on_step=watcher.on_step if watcher else None,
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
    p.add_argument("--variant", default="basic")
    p.add_argument("--episodes", type=int, default=60)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--pairs", type=int, default=3)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        train_once(folder, args.variant, 2, 500, watch=False)  # compile, warm the caches
        ratios, lags, seconds_behind, skipped = [], [], [], []
        for pair in range(args.pairs):
            alone, _ = train_once(folder, args.variant, args.episodes, args.steps, watch=False)
            watched, log = train_once(folder, args.variant, args.episodes, args.steps, watch=True)
            ratios.append(watched / alone)
            steps = re.findall(r"; (\d+) checkpoint\(s\), ([\d.]+) s behind the newest", log)
            live = [(int(c), float(s)) for c, s in steps]
            lags += [c for c, _ in live]
            seconds_behind += [s for _, s in live]
            summary = re.search(r"(\d+) critic and (\d+) actor surfaces, (\d+) skipped", log)
            skipped.append(summary.groups() if summary else ("?", "?", "?"))
            print(
                f"pair {pair + 1}: training alone {alone:.1f} s, watched {watched:.1f} s: ratio "
                f"{watched / alone:.3f}; watcher: {summary.group(0) if summary else 'no summary'}",
                flush=True,
            )
    print(f"slowdown (watched / alone): median {statistics.median(ratios):.3f}, max {max(ratios):.3f}")
    if lags:
        print(
            f"surfaces behind the newest checkpoint: median {statistics.median(lags):.0f} checkpoints "
            f"(max {max(lags)}), median {statistics.median(seconds_behind):.1f} s after it was recorded "
            f"(max {max(seconds_behind):.1f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
