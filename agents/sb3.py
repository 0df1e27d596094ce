"""Record a Stable-Baselines3 off-policy run (TD3, DDPG, SAC) for rl-landscape, as a callback.

    from stable_baselines3 import TD3
    from agents.sb3 import LandscapeCallback

    model = TD3("MlpPolicy", "Pendulum-v1")
    model.learn(20_000, callback=LandscapeCallback("runs/td3-sb3.mcap"))
    # then: landscape analyze runs/td3-sb3.mcap

Needs the optional extra: ``pip install "rl-landscape[sb3]"``.

What is recorded, per transition, through :class:`agents.recorder.ActorCriticRecorder`:

* ``state`` the observation before the step and ``next_state`` the real next observation (the
  terminal observation where the vector env auto-reset), ``action`` the action as SB3 stores it in
  its replay buffer and feeds its critics: scaled to [-1, 1] (so the recorded action space is
  ``Box(-1, 1)``), ``reward`` the env's reward (objective "reward").
* ``td_target`` from the model's own target networks, without the noise the algorithm samples:
  TD3/DDPG y = r + γ (1 − terminated) min_k Q̄_k(s', π̄(s')); SAC y = r + γ (1 − terminated)
  (min_k Q̄_k(s', ã') − α log π(ã'|s')) with ã' drawn from the current policy and α the current
  entropy coefficient. ``critic_value`` is the first online critic's Q_1(s, a).
* Weights of the actor (SAC: its deterministic, mean-action form), the critic (all its Q-heads: the
  landscapes show the first unless asked for another output) and their targets.
* SAC (without gSDE) also records its policy distribution (mean and log std of the Gaussian before
  the tanh, as ``get_action_dist_params`` gives them) and α at every step, for ``landscape analyze
  --entropy``. With gSDE (``use_sde=True``) the noise is not a function of the state alone, so only
  the mean action is recorded (the config says ``policy_distribution: none (gSDE)``).
* With ``VecNormalize``, observations and rewards as the networks see them: normalised by the
  running statistics of the moment (SB3 normalises the replay buffer's samples the same way); the
  config says so under ``normalization``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from agents.budget import STEPS_VAR, capped
from agents.recorder import ActorCriticRecorder


class _MeanAction(torch.nn.Module):
    """A SAC actor as a deterministic policy: the tanh of the mean action (what the landscape of a
    stochastic actor shows)."""

    def __init__(self, actor: torch.nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # What ``actor(obs, deterministic=True)`` returns, without building the distribution (whose
        # argument checks depend on the data, so it cannot be traced).
        mean, _log_std, _ = self.actor.get_action_dist_params(obs)
        return torch.tanh(mean)


class _Distribution(torch.nn.Module):
    """A SAC actor's Gaussian before the tanh squash: ``(mean, log_std)`` (log_std clamped as SB3
    clamps it)."""

    def __init__(self, actor: torch.nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std, _ = self.actor.get_action_dist_params(obs)
        return mean, log_std


class LandscapeCallback(BaseCallback):
    """Records every transition and the weights of an SB3 TD3, DDPG or SAC model while it learns.

    Args:
        path: the MCAP to write (a ``.rrd`` beside it unless ``rrd=False``).
        weights_every: record the weights every this many transitions (and at every episode end).
        rrd: also write the Rerun recording.
        overwrite: replace existing files instead of refusing them.
        config: more to archive in the recording (the model's hyperparameters are added).
        watch: start ``landscape watch`` on the recording when training starts (True, or a list of
            its arguments, e.g. ``["--spawn"]``), as :class:`agents.ActorCriticRecorder`'s ``watch``.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        weights_every: int = 1000,
        rrd: bool = True,
        overwrite: bool = False,
        config: dict | None = None,
        verbose: int = 0,
        watch: bool | list[str] = False,
    ) -> None:
        super().__init__(verbose)
        self.watch = watch
        self.path, self.weights_every, self.rrd, self.overwrite = Path(path), weights_every, rrd, overwrite
        self.extra_config = dict(config or {})
        self.recorder: ActorCriticRecorder | None = None
        #: ``LANDSCAPE_STEPS`` (:mod:`agents.budget`) stops training after this many steps, as SB3 stops
        #: when a callback returns False (the README's test shortens runs so).
        self.step_cap = capped(2**62, STEPS_VAR)

    # --- SB3 hooks ---------------------------------------------------------------------------------

    def _on_training_start(self) -> None:
        model, policy = self.model, self.model.policy
        self._sac = hasattr(model, "ent_coef_optimizer")
        if not hasattr(policy, "critic") or not isinstance(model.action_space, gym.spaces.Box):
            raise TypeError(f"LandscapeCallback records TD3, DDPG and SAC models, not {type(model).__name__}")
        actor = _MeanAction(policy.actor) if self._sac else policy.actor
        targets = {} if self._sac else {"target_actor": policy.actor_target}
        gsde = self._sac and bool(getattr(policy.actor, "use_sde", False))
        if self._sac and not gsde:
            targets["policy_distribution"] = _Distribution(policy.actor)
        distribution = "none (gSDE)" if gsde else "squashed_gaussian" if self._sac else "none"
        normalizer = model.get_vec_normalize_env()
        normalization = "none" if normalizer is None else (
            f"VecNormalize (obs: {bool(normalizer.norm_obs)}, reward: {bool(normalizer.norm_reward)}); "
            "recorded as the networks see them, by the running statistics of each step"
        )  # fmt: skip
        shape = model.action_space.shape
        low, high = np.asarray(model.action_space.low, float), np.asarray(model.action_space.high, float)
        self.recorder = ActorCriticRecorder(
            self.path,
            actor=actor,
            critic=policy.critic,
            target_critic=policy.critic_target,
            observation_space=model.observation_space,
            action_space=gym.spaces.Box(-1.0, 1.0, shape, np.float32),  # SB3's scaled actions
            objective="reward",
            gamma=float(model.gamma),
            config={
                "algorithm": type(model).__name__,
                "learning_rate": str(model.learning_rate),
                "batch_size": model.batch_size,
                "tau": model.tau,
                "buffer_size": model.buffer_size,
                "normalization": normalization,
                "policy_distribution": distribution,
                **self.extra_config,
            },
            weights_every=self.weights_every,
            rrd=self.rrd,
            overwrite=self.overwrite,
            **_env_of(model, normalizer),
            env_action_scale=((high - low) / 2).ravel(),
            env_action_bias=((high + low) / 2).ravel(),
            watch=self.watch,
            **targets,
        )

    def _on_step(self) -> bool:
        obs = np.asarray(self.model._last_obs, dtype=np.float32)  # before this step (SB3 updates it after)
        new_obs = np.array(self.locals["new_obs"], dtype=np.float32)
        dones, infos = np.asarray(self.locals["dones"], bool), self.locals["infos"]
        truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        for i in np.flatnonzero(dones):  # the vector env has already reset: the real s' is here
            new_obs[i] = infos[i]["terminal_observation"]
        actions = np.asarray(self.locals["buffer_actions"], dtype=np.float32)
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64)
        terminated = dones & ~truncated
        td_target, critic_value = self._targets(obs, actions, rewards, new_obs, terminated)
        self.recorder.record(
            obs,
            actions,
            rewards,
            new_obs,
            terminated,
            truncated,
            td_target=td_target,
            critic_value=critic_value,
            entropy_coef=None if self.recorder.policy_distribution is None else self._entropy_coefficient(),
        )
        return self.num_timesteps < self.step_cap

    def _on_training_end(self) -> None:
        self.close()

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()

    # --- the model's own TD target ------------------------------------------------------------------

    @torch.no_grad()
    def _targets(self, obs, actions, rewards, next_obs, terminated) -> tuple[np.ndarray, np.ndarray]:
        policy, device = self.model.policy, self.model.device

        def tensor(x: Any) -> torch.Tensor:
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        s, a, s2 = tensor(obs), tensor(actions), tensor(next_obs)
        if self._sac:
            next_a, log_prob = policy.actor.action_log_prob(s2)
            q_next = torch.cat(policy.critic_target(s2, next_a), dim=1).min(dim=1).values
            q_next = q_next - self._entropy_coefficient() * log_prob.reshape(-1)
        else:
            q_next = torch.cat(policy.critic_target(s2, policy.actor_target(s2)), dim=1).min(dim=1).values
        y = tensor(rewards) + float(self.model.gamma) * (1.0 - tensor(terminated)) * q_next
        q1 = policy.critic(s, a)[0].reshape(-1)
        return y.cpu().numpy().astype(np.float64), q1.cpu().numpy().astype(np.float64)

    def _entropy_coefficient(self) -> float:
        model = self.model
        if getattr(model, "log_ent_coef", None) is not None:
            return float(torch.exp(model.log_ent_coef.detach()).item())
        return float(model.ent_coef_tensor.item())


def _env_of(model, normalizer) -> dict:
    """``env_id`` and ``env_kwargs`` of the model's (first) environment where a flight of its recorded
    policies in a new one would see what the policy saw: a registered id with JSON kwargs, and no
    VecNormalize (whose running statistics the recording does not hold). Else nothing."""
    import json

    specs = model.get_env().get_attr("spec") if normalizer is None else []
    spec = specs[0] if specs else None
    if spec is None or spec.id not in gym.registry:
        return {}
    kwargs = {k: v for k, v in spec.kwargs.items() if k != "render_mode"}  # how it is shown, not the task
    try:
        json.dumps(kwargs, allow_nan=False)
    except (TypeError, ValueError):
        return {}
    return {"env_id": spec.id, "env_kwargs": kwargs}
