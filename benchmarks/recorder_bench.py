"""The cost of recording from a user's loop: a CleanRL-style TD3 step with and without
``ActorCriticRecorder.record(...)``, measured against each other in this same process.

The step is one iteration of ``examples/td3_pendulum.py``'s loop after ``learning_starts``: the
actor's action with exploration noise, ``Pendulum-v1`` stepped (a ``SyncVectorEnv`` of one env with
SAME_STEP autoreset, as the example), the replay buffer fed, and the TD3 update on a batch of 256
(twin critics, target policy smoothing, the actor and the Polyak update of the targets every second
step: policy delay 2). The networks, the replay buffer and the hyperparameters are the example's own
(``QNetwork``, ``Actor``, ``ReplayBuffer``, ``Args``), imported from ``examples/td3_pendulum.py`` with
importlib (importing it has no side effects: its loop runs only under ``__main__``). With recording,
each step also calls ``rec.record(obs, actions, rewards, real_next_obs, terminations, truncations)``
as the example does, at default granularity: the recorder's own TD target and critic value (no
``td_target``/``critic_value`` given), weights of all six networks every 1,000 steps
(``weights_every=1000``) and at every episode end (every 200 steps on Pendulum), MCAP and the .rrd
beside it.

Off and on run in alternating blocks of ``--block-steps`` steps on the same agent, env and buffer
(one recorder open across all "on" blocks, as in a user's run); the figure is the best block of each
(this machine's speed drifts by tens of percent within a minute), with the median beside it. Torch
runs on one intra-op thread (``torch.set_num_threads(1)``, the example's default) with
``torch.use_deterministic_algorithms(True)`` (also its default); the recorder's writer threads run
beside it. Target: overhead <= 10 % of the TD3 step.

Run: python benchmarks/recorder_bench.py [--blocks N] [--block-steps N]
"""

from __future__ import annotations

import argparse
import importlib.util
import random
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from agents.recorder import ActorCriticRecorder

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "td3_pendulum.py"


def load_example():
    """``examples/td3_pendulum.py`` as a module (not a package: loaded from its file)."""
    spec = importlib.util.spec_from_file_location("td3_pendulum_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclass (with postponed annotations) looks itself up there
    spec.loader.exec_module(module)
    return module


class TD3:
    """The example's agent, env and buffer, and its loop body as :meth:`step` (the example's own
    ``make_agent``, ``act``, ``real_next_observations`` and ``td3_update``)."""

    def __init__(self, ex, seed: int = 1) -> None:
        self.ex, self.args = ex, (args := ex.Args(seed=seed))
        random.seed(seed)
        np.random.seed(seed)  # noqa: NPY002 (CleanRL's seeding, as the example)
        torch.manual_seed(seed)
        torch.use_deterministic_algorithms(args.torch_deterministic)
        self.envs = envs = gym.vector.SyncVectorEnv(
            [ex.make_env(args.env_id, seed)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
        )
        self.agent = ex.make_agent(envs, args)
        obs_dim = int(np.prod(envs.single_observation_space.shape))
        act_dim = int(np.prod(envs.single_action_space.shape))
        self.rb = ex.ReplayBuffer(args.buffer_size, obs_dim, act_dim, seed)
        self.obs, _ = envs.reset(seed=seed)
        self.global_step = 0

    def recorder(self, path: Path) -> ActorCriticRecorder:
        """The example's recorder call, at default granularity (weights_every=1000, .rrd on)."""
        envs, agent = self.envs, self.agent
        return ActorCriticRecorder(
            path,
            actor=agent.actor,
            critic=agent.qf1,
            critic2=agent.qf2,
            target_actor=agent.target_actor,
            target_critic=agent.qf1_target,
            target_critic2=agent.qf2_target,
            objective="reward",
            gamma=self.args.gamma,
            observation_space=envs.single_observation_space,
            action_space=envs.single_action_space,
            config=self.args,
            seed=self.args.seed,
        )

    def step(self, rec: ActorCriticRecorder | None) -> None:
        """One iteration of the example's loop (random actions until ``learning_starts``)."""
        ex, args, envs, global_step = self.ex, self.args, self.envs, self.global_step
        actions = ex.act(self.agent, self.obs, envs, args, global_step)
        next_obs, rewards, terminations, truncations, infos = envs.step(actions)
        real_next_obs = ex.real_next_observations(next_obs, infos)
        if rec is not None:
            rec.record(self.obs, actions, rewards, real_next_obs, terminations, truncations)
        self.rb.add(self.obs, real_next_obs, actions, rewards, terminations)
        self.obs = next_obs
        if global_step > args.learning_starts:
            ex.td3_update(self.agent, self.rb, envs, args, global_step)
        self.global_step += 1


def block(agent: TD3, steps: int, rec: ActorCriticRecorder | None) -> tuple[float, float]:
    """Wall seconds and the training thread's own CPU seconds of ``steps`` loop iterations."""
    t0, c0 = time.perf_counter(), time.thread_time()
    for _ in range(steps):
        agent.step(rec)
    return time.perf_counter() - t0, time.thread_time() - c0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=6, help="blocks of each, off and on interleaved")
    parser.add_argument("--block-steps", type=int, default=1000, help="TD3 steps per block")
    args = parser.parse_args()
    started = time.perf_counter()
    torch.set_num_threads(1)  # as the example (Args.threads = 1)
    agent = TD3(load_example())
    while agent.global_step <= agent.args.learning_starts + 50:  # fill the buffer, warm the update up
        agent.step(None)
    off_wall, on_wall, off_cpu, on_cpu = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        with agent.recorder(Path(tmp) / "td3.mcap") as rec:
            block(agent, 50, rec)  # warm-up of the recorder's per-step path
            for i in range(2 * args.blocks):  # off, on, on, off, off, on, ...: neither always goes first
                on = (i % 4) in (1, 2)
                wall, cpu = block(agent, args.block_steps, rec if on else None)
                (on_wall if on else off_wall).append(wall)
                (on_cpu if on else off_cpu).append(cpu)
        steps_recorded, episodes, wait = rec.steps, rec.episodes_ended, rec.recorder.producer_wait_s
        sizes = rec.path.stat().st_size / 1e6, rec.rrd_path.stat().st_size / 1e6
    per = 1e3 / args.block_steps
    best_off, best_on = min(off_wall), min(on_wall)
    med_off, med_on = float(np.median(off_wall)), float(np.median(on_wall))
    print(
        f"TD3 step (examples/td3_pendulum.py's networks and loop body, batch {agent.args.batch_size}, "
        f"policy delay {agent.args.policy_frequency}, Pendulum-v1, torch.set_num_threads(1)): "
        f"best of {args.blocks} interleaved blocks of {args.block_steps} steps each"
    )
    print(
        f"  without recording {best_off * per:.3f} ms/step, with rec.record(...) per step "
        f"{best_on * per:.3f} ms/step: overhead {best_on / best_off - 1:+.1%} of the TD3 step "
        f"(target <= 10%); medians {med_off * per:.3f} vs {med_on * per:.3f} ms/step = "
        f"{med_on / med_off - 1:+.1%}"
    )
    print(
        f"  training thread's CPU time, best: {min(off_cpu) * per:.3f} vs {min(on_cpu) * per:.3f} ms/step = "
        f"{min(on_cpu) / min(off_cpu) - 1:+.1%}; recorded {steps_recorded:,} transitions, {episodes} "
        f"episodes, weights_every=1000: MCAP {sizes[0]:.1f} MB, .rrd {sizes[1]:.1f} MB; "
        f"waited on writers {wait:.3f} s"
    )
    print(f"whole benchmark: {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
