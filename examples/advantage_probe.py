"""Probe the advantage-replay learner while it trains (issue #15; the numbers of docs/fidelity.md).

Trains K seeds of a configuration in lockstep without recording, and every ``--every`` steps prints:
the episodes each seed has run, the cosine between each critic's ∂J/∂u at the paper's start state
(u = 0) and the true ∂Q/∂u there of the zero-torque policy (central finite differences of simulator
rollouts: the truth while the actor is still frozen at zero torque), and each seed's greedy episode
(final error / ‖ω‖ / share of saturated torques, or TERM). Override any field with key=value::

    python examples/advantage_probe.py --seeds 0-7 --steps 150000 --every 25000
    python examples/advantage_probe.py --seeds 0-7 target_network=True
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from agents.advantage import StackedAdvantageReplay
from agents.config import VARIANTS
from agents.train import SATURATION_THRESHOLD
from dynamics import AttitudeTask, SpacecraftBatch
from landscape_args import parse_seeds


def zero_policy_action_gradient(
    task: AttitudeTask, gamma: float, cost_scale: float, h: float = 0.05
) -> np.ndarray:
    """∂Q/∂u at the start state of the policy that applies u for one step, then zero torque
    (discounted scaled cost over 2000 steps, γ^2000 ≈ 2e-9 at γ = 0.99), by central differences."""
    torques = np.concatenate([h * np.eye(3), -h * np.eye(3)])
    env = SpacecraftBatch(len(torques), task)
    env.reset()
    total, discount = np.zeros(len(torques)), 1.0
    for t in range(2000):
        _, cost, _, _, _ = env.step(torques if t == 0 else np.zeros_like(torques))
        env.done[:] = False  # keep integrating past the limits: this is the value, not an episode
        total += discount * cost / cost_scale
        discount *= gamma
    return (total[:3] - total[3:]) / (2 * h)


def greedy(learner: StackedAdvantageReplay, task: AttitudeTask) -> list[str]:
    """Each agent's greedy episode from the start state: 'err°/‖ω‖/saturated' or 'TERM'."""
    env = SpacecraftBatch(learner.k, task)
    x = env.reset()
    alive, saturated = np.ones(learner.k, bool), np.zeros(learner.k)
    ended = [""] * learner.k
    for _ in range(task.max_steps):
        x, _, terminated, _, info = env.step(learner.greedy_actions(x))
        saturated += (np.abs(info["applied_torque"]) >= SATURATION_THRESHOLD * task.max_torque).sum(1) * alive
        for k in np.flatnonzero(terminated & alive):
            ended[k], alive[k] = "TERM", False
        env.done[:] = False
        if not alive.any():
            break
    rate = np.linalg.norm(x[:, 4:], axis=1)
    err = np.rad2deg(info["attitude_error"])
    share = saturated / (3 * task.max_steps)
    return [ended[k] or f"{err[k]:.1f}°/{rate[k]:.3f}/{share[k]:.0%}" for k in range(learner.k)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--variant", default="advantage-replay")
    p.add_argument("--seeds", type=parse_seeds, default=[0, 1, 2, 3, 4, 5, 6, 7])
    p.add_argument("--steps", type=int, default=150_000)
    p.add_argument("--every", type=int, default=25_000)
    p.add_argument("overrides", nargs="*", help="ADHDPConfig field=value")
    args = p.parse_args()
    config = VARIANTS[args.variant]
    changes = {}
    for item in args.overrides:
        key, value = item.split("=", 1)
        current = getattr(config, key)
        if isinstance(current, bool):
            changes[key] = value == "True"
        elif key == "state_scale":  # a comma list of 7 numbers
            changes[key] = tuple(float(v) for v in value.split(","))
        else:
            changes[key] = type(current)(value)
    config = config.replace(**changes)
    torch.set_num_threads(1)
    task = AttitudeTask()
    learner = StackedAdvantageReplay([config] * len(args.seeds), args.seeds)
    truth = zero_policy_action_gradient(task, config.gamma, config.cost_scale)
    env = SpacecraftBatch(learner.k, task)
    x = env.reset()
    start = x.copy()  # the paper's start state, every row
    episodes, t0 = np.zeros(learner.k, int), time.perf_counter()
    for step in range(args.steps):
        actions, _ = learner.act(x, step)
        x_next, cost, terminated, truncated, info = env.step(actions)
        learner.update(x, info["applied_torque"], cost, x_next, terminated, step)
        done = terminated | truncated
        episodes += done
        x = env.reset(mask=done) if done.any() else x_next
        if (step + 1) % args.every == 0:
            grad = learner.action_gradient(start, np.zeros((learner.k, 3)))
            cos = grad @ truth / (np.linalg.norm(grad, axis=1) * np.linalg.norm(truth))
            print(
                f"step {step + 1} ({time.perf_counter() - t0:.0f} s) episodes {episodes.tolist()} "
                f"cos(∂J/∂u, truth) {np.round(cos, 2).tolist()} greedy {' '.join(greedy(learner, task))}",
                flush=True,
            )


if __name__ == "__main__":
    main()
