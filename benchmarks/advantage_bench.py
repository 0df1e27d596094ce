"""The advantage-replay learner's speed, against the plain reference and ADHDP's, in one invocation.

Learners alone (no telemetry), one thread, the actor learning every step (freeze 0), minibatches of
64 from a buffer that has filled past them: the plain one-agent reference
(agents.reference.ReferenceAdvantageReplay), the batched lockstep learner (agents.advantage) for
K = 1 and K = 8 agents, and ADHDP's compiled learner (agents.stacked, variant ``target``) for the same K.
No target: it documents what a replay learner costs (docs/benchmarks.md).
Run: python benchmarks/advantage_bench.py [--steps N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from agents.advantage import StackedAdvantageReplay
from agents.config import VARIANTS
from agents.reference import ReferenceAdvantageReplay
from agents.stacked import StackedADHDP, compile_kernels
from dynamics import SpacecraftAttitudeEnv, SpacecraftBatch

WARMUP = 300
CONFIG = VARIANTS["advantage-replay"].replace(actor_freeze_steps=0)


def reference(steps: int) -> float:
    """Steps/s of the plain one-agent learner."""
    agent, env = ReferenceAdvantageReplay(CONFIG, 0), SpacecraftAttitudeEnv()
    x, _ = env.reset()
    for step in range(steps + WARMUP):
        if step == WARMUP:
            t0 = time.perf_counter()
        u, _ = agent.act(x, step)
        x_next, _, terminated, truncated, info = env.step(u)
        agent.step(x, info["applied_torque"], info["cost"], x_next, terminated, step)
        x = env.reset()[0] if terminated or truncated else x_next
    return steps / (time.perf_counter() - t0)


def lockstep(learner, steps: int) -> float:
    """Agent-steps/s of a lockstep learner (StackedAdvantageReplay or StackedADHDP)."""
    env = SpacecraftBatch(learner.k)
    x = env.reset()
    for step in range(steps + WARMUP):
        if step == WARMUP:
            t0 = time.perf_counter()
        u, _ = learner.act(x, step)
        x_next, cost, terminated, truncated, info = env.step(u)
        learner.update(x, info["applied_torque"], cost, x_next, terminated, step)
        done = terminated | truncated
        x = env.reset(mask=done) if done.any() else x_next
    return steps * learner.k / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=1500)
    args = p.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    compile_kernels(VARIANTS["target"])
    base = reference(args.steps)
    print(f"plain reference, 1 agent:          {base:8,.0f} steps/s")
    for k in (1, 8):
        seeds = list(range(k))
        adv = lockstep(StackedAdvantageReplay([CONFIG] * k, seeds), args.steps)
        adhdp = lockstep(StackedADHDP([VARIANTS["target"]] * k, seeds), 20 * args.steps)
        print(
            f"K = {k}: advantage-replay {adv:8,.0f} agent-steps/s ({adv / base:.2f}x the reference); "
            f"ADHDP {adhdp:9,.0f} ({adhdp / adv:.0f}x advantage-replay)"
        )
    print(f"numpy {np.__version__}, torch {torch.__version__}, one thread")


if __name__ == "__main__":
    main()
