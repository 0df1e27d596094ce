"""The plain ADHDP learner: torch modules, autograd and ``torch.optim.Adam``, one sample per step.

This is the straightforward implementation of the paper's algorithm. It is the independent
reference the fast lockstep learner (:mod:`agents.stacked`) is tested against, and the baseline of
``benchmarks/train_bench.py``. It reads top to bottom: one call of :meth:`ReferenceADHDP.step` is one
online ADHDP update.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from agents.config import ADHDPConfig
from agents.networks import Actor, Critic, QuadraticCritic, initial_parameters
from agents.noise import NoiseStream, agent_generator


class ReferenceADHDP:
    """One ADHDP agent trained online with autograd."""

    def __init__(self, config: ADHDPConfig, seed: int) -> None:
        self.config = c = config
        gen = agent_generator(seed)
        self.actor = Actor(c.actor_hidden, c.actor_scale, c.state_scale)
        self.critic = Critic(c.hidden, c.max_torque)
        torch.nn.utils.vector_to_parameters(
            initial_parameters("actor", c.actor_hidden, gen, c.actor_output_init), self.actor.parameters()
        )
        torch.nn.utils.vector_to_parameters(
            initial_parameters("critic", c.hidden, gen), self.critic.parameters()
        )
        self.target = Critic(c.hidden, c.max_torque)
        self.target.load_state_dict(self.critic.state_dict())
        if c.actor_l2_mode == "decoupled":  # λ as AdamW's decay, outside the loss
            self.actor_opt = torch.optim.AdamW(
                self.actor.parameters(), lr=c.actor_lr, weight_decay=c.actor_l2
            )
        else:  # AdamW's default decay would act too: the loss term below is the only L2
            self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.actor_lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.critic_lr)
        self.noise = NoiseStream(seed)

    def act(self, state: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torque to apply at ``state`` (actor + exploration noise, clipped) and the noise used."""
        with torch.no_grad():
            mean = self.actor(torch.as_tensor(state, dtype=torch.float32)[None])[0].double().numpy()
        noise = self.config.exploration_sigma(step) * self.noise.next("explore")
        return np.clip(mean + noise, -self.config.max_torque, self.config.max_torque), noise

    def step(self, state, action, cost: float, next_state, terminal: bool, step: int) -> dict[str, float]:
        """One online update on the transition (state, action) → next_state with cost ``cost``."""
        c = self.config
        x = torch.as_tensor(state, dtype=torch.float32)[None]
        u = torch.as_tensor(action, dtype=torch.float32)[None]
        x_next = torch.as_tensor(next_state, dtype=torch.float32)[None]
        scaled_cost = cost / c.cost_scale

        # TD target y = c' + γ Ĵ(x', ũ'), or c' (which holds the terminal penalty) at termination.
        with torch.no_grad():
            u_next = self.actor(x_next)
            if c.tps:
                smooth = torch.as_tensor(self.noise.next("tps"), dtype=torch.float32)[None]
                u_next = (u_next + c.tps_sigma_fraction * c.max_torque * smooth).clamp(
                    -c.max_torque, c.max_torque
                )
            bootstrap = (self.target if c.target_network else self.critic)(x_next, u_next)
            target = (
                torch.tensor([scaled_cost], dtype=torch.float32) + (0.0 if terminal else c.gamma) * bootstrap
            )

        # Critic: regress J(x, u) on the target.
        value = self.critic(x, u)
        if c.critic_loss == "huber":
            critic_loss = F.huber_loss(value, target, delta=c.huber_kappa)
        else:
            critic_loss = 0.5 * F.mse_loss(value, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), c.grad_clip)
        self.critic_opt.step()
        if c.target_network:
            with torch.no_grad():
                for p_target, p in zip(self.target.parameters(), self.critic.parameters()):
                    p_target.lerp_(p, c.tau)

        actor_updated = self.actor_step(x, self.critic, step)
        td_error = float(target[0] - value.detach()[0])
        return {
            "td_error": td_error,
            "td_target": float(target[0]),
            "critic_value": float(value.detach()[0]),
            "scaled_cost": scaled_cost,
            "critic_loss": float(critic_loss.detach()),
            "actor_updated": actor_updated,
        }

    def actor_step(self, x: torch.Tensor, critic, step: int) -> bool:
        """If the schedule says so, one actor step: minimise the (updated) critic's cost-to-go of its
        own action, plus ½ λ ‖w‖² and the penalties on r = π(x) / u_max: effort ½ ρ ‖r‖², saturation
        barrier ½ μ Σ max(0, |r| − m)². ``critic(x, u)`` is the critic as a function."""
        c = self.config
        if not c.actor_updates_at(step):
            return False
        u_pi = self.actor(x)
        actor_loss = critic(x, u_pi).sum()
        r = u_pi / c.max_torque
        if c.effort_penalty > 0:
            actor_loss = actor_loss + 0.5 * c.effort_penalty * r.square().sum()
        if c.saturation_penalty > 0:
            excess = (r.abs() - c.saturation_margin).clamp(min=0)
            actor_loss = actor_loss + 0.5 * c.saturation_penalty * excess.square().sum()
        if c.actor_l2 > 0 and c.actor_l2_mode == "loss":
            actor_loss = actor_loss + 0.5 * c.actor_l2 * sum((p * p).sum() for p in self.actor.parameters())
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.critic_opt.zero_grad()  # the actor's backward pass must not leak into the critic
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), c.grad_clip)
        self.actor_opt.step()
        return True

    def vectors(self) -> dict[str, np.ndarray]:
        """Flat float32 parameter vectors (torch parameter order)."""
        return _vectors(self)


class ReferenceQuadraticLSTD(ReferenceADHDP):
    """One agent with the quadratic critic (``critic_form="quadratic"``, :mod:`agents.quadratic`)
    written plainly: the critic's weights solved from the forgetting-weighted LSTD normal equations
    at every step (numpy float64, ``np.linalg.solve``; not the fast learner's recursion), the
    actor's step :meth:`ReferenceADHDP.actor_step` through a float64 :class:`QuadraticCritic`."""

    def __init__(self, config: ADHDPConfig, seed: int) -> None:
        super().__init__(config, seed)  # the actor, its optimiser and the noise as ADHDP's
        self.quadratic = QuadraticCritic(config.max_torque).double()
        features = self.quadratic.weight.numel() + 1
        self.normal = np.eye(features) / config.critic_prior  # A = λ^t P₀⁻¹ + Σ λ^(t−i) φ_i d_iᵀ
        self.moment = np.zeros(features)  # b = Σ λ^(t−i) φ_i c'_i
        self.weights = np.zeros(features)

    def features(self, state, action) -> np.ndarray:
        """φ(x, u): the upper triangle of z zᵀ (row-major), then 1."""
        sign = 1.0 if state[0] >= 0 else -1.0
        z = np.concatenate(
            [sign * np.asarray(state[1:4]), state[4:7], np.asarray(action) / self.config.max_torque]
        )
        return np.append(np.outer(z, z)[np.triu_indices(len(z))], 1.0)

    def step(self, state, action, cost: float, next_state, terminal: bool, step: int) -> dict[str, float]:
        """One LSTD solve on all transitions so far, then (maybe) one actor step."""
        c = self.config
        with torch.no_grad():
            u_next = self.actor(torch.as_tensor(next_state, dtype=torch.float32)[None])[0].double().numpy()
        phi, phi_next = self.features(state, action), self.features(next_state, u_next)
        discount = 0.0 if terminal else c.gamma
        scaled_cost = cost / c.cost_scale
        value = float(self.weights @ phi)
        target = scaled_cost + discount * float(self.weights @ phi_next)
        lam = c.critic_forgetting
        self.normal = lam * self.normal + np.outer(phi, phi - discount * phi_next)
        self.moment = lam * self.moment + phi * scaled_cost
        self.weights = np.linalg.solve(self.normal, self.moment)
        with torch.no_grad():
            self.quadratic.weight.copy_(torch.from_numpy(self.weights[:-1]))
            self.quadratic.bias.copy_(torch.from_numpy(self.weights[-1:]))
        x = torch.as_tensor(state, dtype=torch.float32)[None]
        actor_updated = self.actor_step(x, lambda x, u: self.quadratic(x.double(), u.double()), step)
        return {
            "td_error": target - value,
            "td_target": target,
            "critic_value": value,
            "scaled_cost": scaled_cost,
            "actor_updated": actor_updated,
        }

    def vectors(self) -> dict[str, np.ndarray]:
        """The actor's flat float32 vector and the critic's weights rounded to float32."""
        return {"actor": _vectors(self)["actor"], "critic": self.weights.astype(np.float32)}


def _vectors(agent) -> dict[str, np.ndarray]:
    """A reference agent's actor, critic (and target critic) as flat float32 copies."""

    def flat(module: torch.nn.Module) -> np.ndarray:
        return torch.nn.utils.parameters_to_vector(module.parameters()).detach().numpy().copy()

    out = {"actor": flat(agent.actor), "critic": flat(agent.critic)}
    if agent.config.target_network:
        out["target_critic"] = flat(agent.target)
    return out
