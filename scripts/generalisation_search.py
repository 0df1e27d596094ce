"""Train ADHDPConfig candidates on several seeds and evaluate each run's final actor from random
start states (and the paper's start): the experiment behind the generalising variant
(docs/fidelity.md). Prints one row per (candidate, seed) and a summary per candidate.

    python scripts/generalisation_search.py --seeds 100-107 --out /tmp/gen start_states=random
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from agents.config import VARIANTS
from agents.train import AgentSpec, train_agents
from analysis.evaluation import evaluate
from analysis.trajectories import evaluation_outcome
from landscape.args import parse_seeds
from telemetry import open_recording


def parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", default="remedy", help="the variant the changes apply to")
    p.add_argument("--seeds", default="100-107")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--starts", type=int, default=64)
    p.add_argument("--max-angle", type=float, default=60.0)
    p.add_argument("--max-rate", type=float, default=0.05)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--name", default="candidate")
    p.add_argument("changes", nargs="*", help="FIELD=VALUE changes of the base variant (JSON values)")
    args = p.parse_args()
    seeds = parse_seeds(args.seeds)
    changes = dict(c.split("=", 1) for c in args.changes)
    config = VARIANTS[args.base].replace(name=args.name, **{k: parse_value(v) for k, v in changes.items()})
    args.out.mkdir(parents=True, exist_ok=True)
    agents = [AgentSpec(config, s, args.out / f"{args.name}-seed{s}.mcap") for s in seeds]
    t0 = time.perf_counter()
    train_agents(agents, episodes=args.episodes, steps=args.steps, rrd=False, force=True, progress=False)
    print(f"trained {len(seeds)} seeds in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rates, paper = [], []
    for a in agents:
        with open_recording(a.path) as rec:
            e = evaluate(rec, starts=args.starts, max_angle_deg=args.max_angle, max_rate=args.max_rate)
            own = evaluation_outcome(rec)
        rates.append(e.success_rate)
        paper.append(bool(own and own["success"]))
        failed = ~e.success
        print(
            f"{args.name} seed {a.seed}: random starts {e.success_rate:.0%} "
            f"(median final error {np.median(e.final_attitude_error_deg):.2f} deg, "
            f"terminated {e.terminated.mean():.0%}, failures' start angles "
            f"{sorted(e.start_angle_deg[failed].round(0).tolist())[:8]}), paper start "
            f"{'success' if paper[-1] else 'failure'} ({own and own['final_attitude_error_deg']:.3f} deg)"
        )
    good = sum(r >= 0.9 for r in rates)
    print(
        f"{args.name}: {good}/{len(seeds)} seeds >= 90% of random starts; paper start "
        f"{sum(paper)}/{len(seeds)}; changes {changes}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
