"""TD3 on Gymnasium's Pendulum-v1, single file and CleanRL-style, recorded for rl-landscape.

This follows CleanRL's ``td3_continuous_action.py`` (https://docs.cleanrl.dev/rl-algorithms/td3/):
two-input Q networks and an actor with ``action_scale``/``action_bias`` buffers (256-unit ReLU MLPs),
twin critics, target networks with Polyak averaging, a replay buffer, Gaussian exploration noise,
target policy smoothing and a delayed policy update. Its only additions for rl-landscape are the
lines marked ``# rl-landscape``: the import, an ``--out`` option, an ``ActorCriticRecorder`` around
the loop and one ``rec.record(...)`` per step (and three lines that let ``LANDSCAPE_STEPS`` shorten
the run for the README's test, :mod:`agents.budget`). Then::

    python examples/td3_pendulum.py --out runs/td3.mcap
    landscape analyze runs/td3.mcap
    rerun runs/td3.rrd runs/td3.analysis.rrd

(the README's commands). Every field of ``Args`` is a command-line option (``--total-timesteps 20000``,
``--no-torch-deterministic``).
The defaults (8,000 steps) train on 2 CPU cores in about 75 s and learn (mean episodic returns from
about -1500 to about -150).
"""

from __future__ import annotations

import argparse
import dataclasses
import random
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim

from agents.budget import STEPS_VAR, capped  # rl-landscape (the README's test)
from agents.recorder import ActorCriticRecorder  # rl-landscape


@dataclass
class Args:
    exp_name: str = "td3_pendulum"
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.use_deterministic_algorithms(True)`"""
    threads: int = 1
    """torch's intra-op threads (one is fastest for these small networks, and on a busy CPU)"""
    out: str = ""  # rl-landscape
    """the recording to write (MCAP, with the .rrd beside it); default runs/{run_name}.mcap"""

    # Algorithm specific arguments
    env_id: str = "Pendulum-v1"
    """the id of the environment"""
    total_timesteps: int = 8000
    """total timesteps of the experiment"""
    learning_rate: float = 1e-3
    """the learning rate of the optimizers"""
    num_envs: int = 1
    """the number of parallel game environments"""
    buffer_size: int = 100000
    """the replay memory buffer size"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """the batch size of samples from the replay memory"""
    policy_noise: float = 0.2
    """the scale of policy noise"""
    exploration_noise: float = 0.1
    """the scale of exploration noise"""
    learning_starts: int = 1000
    """timestep to start learning"""
    policy_frequency: int = 2
    """the frequency of training the policy (delayed)"""
    noise_clip: float = 0.5
    """noise clip parameter of the Target Policy Smoothing Regularization"""
    print_every: int = 2000
    """print progress every this many steps"""


def parse_args() -> Args:
    """Every field of :class:`Args` as ``--field-name VALUE`` (booleans: ``--flag`` / ``--no-flag``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for field in dataclasses.fields(Args):
        flag = "--" + field.name.replace("_", "-")
        if isinstance(field.default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default)
        else:
            parser.add_argument(flag, type=type(field.default), default=field.default)
    args = Args(**vars(parser.parse_args()))
    # rl-landscape: LANDSCAPE_STEPS (agents.budget) shortens the run, as the README's test does
    args.total_timesteps = capped(args.total_timesteps, STEPS_VAR)
    args.learning_starts = min(args.learning_starts, args.total_timesteps // 2)
    return args


def make_env(env_id, seed):
    def thunk():
        env = gym.make(env_id)
        env.action_space.seed(seed)
        return env

    return thunk


# ALGO LOGIC: initialize agent here:
class QNetwork(nn.Module):
    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(
            int(np.prod(env.single_observation_space.shape) + np.prod(env.single_action_space.shape)), 256
        )
        self.fc2 = nn.Linear(256, 256)
        self.fc3 = nn.Linear(256, 1)

    def forward(self, x, a):
        x = torch.cat([x, a], 1)
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        return self.fc3(x)


class Actor(nn.Module):
    def __init__(self, env):
        super().__init__()
        self.fc1 = nn.Linear(int(np.prod(env.single_observation_space.shape)), 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mu = nn.Linear(256, int(np.prod(env.single_action_space.shape)))
        # action rescaling
        space = env.single_action_space
        self.register_buffer(
            "action_scale", torch.tensor((space.high - space.low) / 2.0, dtype=torch.float32)
        )
        self.register_buffer("action_bias", torch.tensor((space.high + space.low) / 2.0, dtype=torch.float32))

    def forward(self, x):
        x = F.relu(self.fc1(x))
        x = F.relu(self.fc2(x))
        x = torch.tanh(self.fc_mu(x))
        return x * self.action_scale + self.action_bias


class ReplayBuffer:
    """A small numpy replay buffer of (obs, next_obs, action, reward, termination)."""

    def __init__(self, size, obs_dim, act_dim, seed):
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.actions = np.zeros((size, act_dim), np.float32)
        self.rewards = np.zeros(size, np.float32)
        self.dones = np.zeros(size, np.float32)
        self.size, self.pos, self.full = size, 0, False
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, actions, rewards, terminations):
        for i in range(len(obs)):
            self.obs[self.pos], self.next_obs[self.pos] = obs[i], next_obs[i]
            self.actions[self.pos], self.rewards[self.pos], self.dones[self.pos] = (
                actions[i],
                rewards[i],
                terminations[i],
            )
            self.pos = (self.pos + 1) % self.size
            self.full = self.full or self.pos == 0

    def sample(self, batch_size):
        idx = self.rng.integers(0, self.size if self.full else self.pos, batch_size)
        return tuple(
            torch.from_numpy(x[idx])
            for x in (self.obs, self.next_obs, self.actions, self.rewards, self.dones)
        )


@dataclass
class TD3Agent:
    """TD3's networks and optimisers."""

    actor: Actor
    qf1: QNetwork
    qf2: QNetwork
    target_actor: Actor
    qf1_target: QNetwork
    qf2_target: QNetwork
    q_optimizer: optim.Optimizer
    actor_optimizer: optim.Optimizer


def make_agent(envs, args: Args) -> TD3Agent:
    actor = Actor(envs)
    qf1 = QNetwork(envs)
    qf2 = QNetwork(envs)
    qf1_target = QNetwork(envs)
    qf2_target = QNetwork(envs)
    target_actor = Actor(envs)
    target_actor.load_state_dict(actor.state_dict())
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.learning_rate)
    actor_optimizer = optim.Adam(list(actor.parameters()), lr=args.learning_rate)
    return TD3Agent(actor, qf1, qf2, target_actor, qf1_target, qf2_target, q_optimizer, actor_optimizer)


def act(agent: TD3Agent, obs, envs, args: Args, global_step: int) -> np.ndarray:
    """Random actions until ``learning_starts``, then the actor's with Gaussian exploration noise."""
    if global_step < args.learning_starts:
        return np.array([envs.single_action_space.sample() for _ in range(envs.num_envs)])
    with torch.no_grad():
        actions = agent.actor(torch.Tensor(obs))
        actions += torch.normal(0, agent.actor.action_scale * args.exploration_noise)
        return actions.numpy().clip(envs.single_action_space.low, envs.single_action_space.high)


def td3_update(agent: TD3Agent, rb: ReplayBuffer, envs, args: Args, global_step: int) -> None:
    """One TD3 update: twin critics on a batch, and every ``policy_frequency`` steps the actor and
    the Polyak update of the targets."""
    actor, qf1, qf2, target_actor = agent.actor, agent.qf1, agent.qf2, agent.target_actor
    low, high = envs.single_action_space.low, envs.single_action_space.high
    b_obs, b_next_obs, b_actions, b_rewards, b_dones = rb.sample(args.batch_size)
    with torch.no_grad():
        clipped_noise = (torch.randn_like(b_actions) * args.policy_noise).clamp(
            -args.noise_clip, args.noise_clip
        ) * target_actor.action_scale
        next_state_actions = (target_actor(b_next_obs) + clipped_noise).clamp(float(low[0]), float(high[0]))
        qf1_next_target = agent.qf1_target(b_next_obs, next_state_actions)
        qf2_next_target = agent.qf2_target(b_next_obs, next_state_actions)
        min_qf_next_target = torch.min(qf1_next_target, qf2_next_target)
        next_q_value = b_rewards + (1 - b_dones) * args.gamma * min_qf_next_target.view(-1)

    qf1_a_values = qf1(b_obs, b_actions).view(-1)
    qf2_a_values = qf2(b_obs, b_actions).view(-1)
    qf_loss = F.mse_loss(qf1_a_values, next_q_value) + F.mse_loss(qf2_a_values, next_q_value)

    # optimize the model
    agent.q_optimizer.zero_grad()
    qf_loss.backward()
    agent.q_optimizer.step()

    if global_step % args.policy_frequency == 0:
        actor_loss = -qf1(b_obs, actor(b_obs)).mean()
        agent.actor_optimizer.zero_grad()
        actor_loss.backward()
        agent.actor_optimizer.step()

        # update the target network
        with torch.no_grad():
            for net, target in ((actor, target_actor), (qf1, agent.qf1_target), (qf2, agent.qf2_target)):
                for param, target_param in zip(net.parameters(), target.parameters()):
                    target_param.lerp_(param, args.tau)


def real_next_observations(next_obs: np.ndarray, infos: dict) -> np.ndarray:
    """``next_obs`` with the final observation of each episode that just ended (SAME_STEP autoreset
    put the reset one in ``next_obs``)."""
    real_next_obs = next_obs.copy()
    if "_final_obs" in infos:
        for idx in np.flatnonzero(infos["_final_obs"]):
            real_next_obs[idx] = infos["final_obs"][idx]
    return real_next_obs


def main(args: Args) -> list[float]:
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)  # noqa: NPY002 (CleanRL's seeding)
    torch.manual_seed(args.seed)
    torch.use_deterministic_algorithms(args.torch_deterministic)
    torch.set_num_threads(args.threads)

    # env setup: SAME_STEP autoreset, so a finished episode's last observation is in infos["final_obs"]
    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env_id, args.seed + i) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    assert isinstance(envs.single_action_space, gym.spaces.Box), "only continuous action space is supported"

    agent = make_agent(envs, args)

    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, args.seed)
    episodic_returns, running = [], np.zeros(args.num_envs)
    start_time = time.time()

    # TRY NOT TO MODIFY: start the game
    obs, _ = envs.reset(seed=args.seed)
    with ActorCriticRecorder(  # rl-landscape
        args.out or f"runs/{run_name}.mcap", actor=agent.actor, critic=agent.qf1, critic2=agent.qf2,
        target_actor=agent.target_actor, target_critic=agent.qf1_target, target_critic2=agent.qf2_target,
        objective="reward", gamma=args.gamma,
        observation_space=envs.single_observation_space, action_space=envs.single_action_space,
        config=args, seed=args.seed,
    ) as rec:  # fmt: skip
        for global_step in range(args.total_timesteps):
            # ALGO LOGIC: put action logic here
            actions = act(agent, obs, envs, args, global_step)

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs, rewards, terminations, truncations, infos = envs.step(actions)
            real_next_obs = real_next_observations(next_obs, infos)  # the real s' of a finished episode
            rec.record(obs, actions, rewards, real_next_obs, terminations, truncations)  # rl-landscape
            rb.add(obs, real_next_obs, actions, rewards, terminations)

            # record rewards for plotting purposes
            running += rewards
            for idx in np.flatnonzero(terminations | truncations):
                episodic_returns.append(float(running[idx]))
                running[idx] = 0.0

            # TRY NOT TO MODIFY: CRUCIAL step easy to overlook
            obs = next_obs

            # ALGO LOGIC: training.
            if global_step > args.learning_starts:
                td3_update(agent, rb, envs, args, global_step)

            if (global_step + 1) % args.print_every == 0:
                recent = episodic_returns[-5:]
                mean = f"{np.mean(recent):.1f}" if recent else "n/a"
                sps = int((global_step + 1) / (time.time() - start_time))
                print(
                    f"global_step={global_step + 1}, mean episodic_return (last 5)={mean}, SPS={sps}",
                    flush=True,
                )

    envs.close()
    seconds = time.time() - start_time
    print(f"recorded {rec.path}: {rec.steps} transitions, {rec.episodes_ended} episodes, {seconds:.1f} s")
    return episodic_returns


if __name__ == "__main__":
    main(parse_args())
