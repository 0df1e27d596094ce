"""Training speed: the straightforward loop vs the fast lockstep learner, in one invocation.

Baseline: one agent, autograd + torch.optim.Adam on single samples (agents.reference), no telemetry.
Fast: agents.train with telemetry on at default granularity (scalars every step, weights every 500
steps and at episode ends), MCAP + .rrd, for one agent and for K agents in lockstep; also K agents
with MCAP only. Steady-state rates (the first 200 steps, start-up included, are not timed).

Targets: one agent >= 10x the baseline; stacked agents >= 40k agent-steps/s.
Run: python benchmarks/train_bench.py [--steps N] [--k 32]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents.config import VARIANTS
from agents.reference import ReferenceADHDP
from agents.train import output_paths, train_agents
from dynamics import SpacecraftAttitudeEnv

WARMUP = 200


def baseline(steps: int) -> float:
    """Steps/s of the straightforward loop."""
    config = VARIANTS["target"]
    agent, env = ReferenceADHDP(config, 0), SpacecraftAttitudeEnv()
    x, _ = env.reset()
    for step in range(steps + WARMUP):
        if step == WARMUP:
            t0 = time.perf_counter()
        u, _ = agent.act(x, step)
        x_next, _, terminated, truncated, info = env.step(u)
        agent.step(x, info["applied_torque"], info["cost"], x_next, terminated, step)
        x = env.reset()[0] if terminated or truncated else x_next
    return steps / (time.perf_counter() - t0)


def fast(steps: int, k: int, rrd: bool, out: Path) -> float:
    """Agent-steps/s of the lockstep trainer with K target-network agents."""
    marks = {}

    def on_step(step: int) -> None:
        if step in (WARMUP, WARMUP + steps):
            marks[step] = time.perf_counter()

    agents = output_paths(out, [VARIANTS["target"]], list(range(k)))
    train_agents(
        agents,
        episodes=10**6,
        steps=5000,
        weights_every=500,
        rrd=rrd,
        progress=False,
        on_step=on_step,
        step_limit=WARMUP + steps,
    )
    return k * steps / (marks[WARMUP + steps] - marks[WARMUP])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--k", type=int, default=32)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        base = baseline(args.steps)
        one1 = fast(args.steps, 1, True, tmp / "one")
        many_rrd = fast(max(args.steps // 4, 300), args.k, True, tmp / "many_rrd")
        many = fast(max(args.steps // 4, 300), args.k, False, tmp / "many")
        one2 = fast(args.steps, 1, True, tmp / "one2")  # again, and the baseline too: the machine drifts
        base2 = baseline(args.steps)
    b, one = float(np.mean([base, base2])), float(np.mean([one1, one2]))
    print(
        f"baseline (autograd + Adam, no telemetry): {b:,.0f} steps/s = {1e6 / b:,.0f} us/step "
        f"(runs: {base:,.0f}, {base2:,.0f})"
    )
    print(
        f"fast, 1 agent, MCAP+rrd telemetry:  {one:,.0f} steps/s = {one / b:.1f}x baseline (target >= 10x) "
        f"(runs: {one1:,.0f}, {one2:,.0f})"
    )
    print(f"fast, {args.k} agents lockstep, MCAP+rrd: {many_rrd:,.0f} agent-steps/s = {many_rrd / b:.1f}x")
    print(
        f"fast, {args.k} agents lockstep, MCAP:     {many:,.0f} agent-steps/s = {many / b:.1f}x "
        "(target >= 40,000 agent-steps/s)"
    )


if __name__ == "__main__":
    main()
