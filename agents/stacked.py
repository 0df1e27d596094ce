"""The fast ADHDP learner: K agents in lockstep, explicit forward/backward with batched matmuls.

Each of the K agents (any mix of seeds and of the paper's variants) has its own actor, critic,
target critic and Adam state, stored as rows of stacked flat tensors; one environment step of all K
agents is a fixed sequence of ~50 batched torch ops whatever K is. The math is the plain learner's
(:mod:`agents.reference`) written out by hand - tests hold the two to a tight tolerance - with two
identities that make every variant the same program:

* the basic variant bootstraps from its online critic as it was before this step's update, which is
  a target critic with Polyak rate τ = 1;
* ½e² (MSE) has the gradient of Huber with κ = ∞, and no TPS is TPS with σ = 0.

Per step (one transition x_t, u_t → x_{t+1} per agent), in the reference's order:
  1. ũ' = clip(π(x') + σ_tps ε, ±u_max); y = c' + γ (1 − terminal) J̄(x', ũ')
  2. critic: gradient of the loss on e = y − J(x, u), clip to norm 1, Adam; then w̄ ← lerp(w̄, w, τ)
  3. actor (agents whose schedule says so): gradient of J(x, π(x)) + ½ λ ‖w_a‖² through the updated
     critic, clip, Adam.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from agents.config import ADHDPConfig
from agents.networks import (
    ACTION_DIM,
    STATE_DIM,
    NoiseStream,
    agent_generator,
    initial_parameters,
    layer_sizes,
)

_BETA1, _BETA2, _EPS = 0.9, 0.999, 1e-8  # torch.optim.Adam defaults


class _Layers:
    """Views (K, out, in), their transposes and (K, 1, out) biases of the three linear layers inside
    stacked flat vectors (views: in-place updates of the flat vectors show through)."""

    def __init__(self, flat: torch.Tensor, sizes: list[int]) -> None:
        self.transposed: list[torch.Tensor] = []
        self.weights, self.biases = [], []
        offset, k = 0, flat.shape[0]
        for i, o in zip(sizes[:-1], sizes[1:]):
            self.weights.append(flat[:, offset : offset + o * i].view(k, o, i))
            self.transposed.append(self.weights[-1].transpose(1, 2))
            offset += o * i
            self.biases.append(flat[:, offset : offset + o].view(k, 1, o))
            offset += o


class _Adam:
    """torch.optim.Adam (defaults, no weight decay) on rows of a stacked tensor, each row with its own
    step count, so agents that skip an update keep their moments and bias corrections. Runs the
    fused kernel of ``torch.optim.Adam(fused=True)``: on the whole tensor when all rows step
    together, else on the list of the stepping rows."""

    def __init__(self, params: torch.Tensor, lr: float) -> None:
        self.params, self.lr = params, lr
        self.exp_avg = torch.zeros_like(params)
        self.exp_avg_sq = torch.zeros_like(params)
        self.steps = np.zeros(params.shape[0], dtype=np.int64)
        self._step = torch.zeros(())

    def _fused(self, params, grads, exp_avgs, exp_avg_sqs, steps) -> None:
        torch._fused_adam_(
            params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            lr=self.lr,
            beta1=_BETA1,
            beta2=_BETA2,
            weight_decay=0.0,
            eps=_EPS,
            amsgrad=False,
            maximize=False,
        )

    def step(self, grad: torch.Tensor, rows: np.ndarray | None = None) -> None:
        """One Adam step for all rows (``grad`` (K, P)), or for ``rows`` only (``grad`` still (K, P))."""
        if rows is None and (self.steps == self.steps[0]).all():
            self.steps += 1
            self._step.fill_(float(self.steps[0]))
            self._fused([self.params], [grad], [self.exp_avg], [self.exp_avg_sq], [self._step])
            return
        rows = np.arange(len(self.steps)) if rows is None else np.asarray(rows)
        self.steps[rows] += 1
        self._fused(
            [self.params[r] for r in rows],
            [grad[r] for r in rows],
            [self.exp_avg[r] for r in rows],
            [self.exp_avg_sq[r] for r in rows],
            [torch.tensor(float(self.steps[r])) for r in rows],
        )


def _clip_rows(grad: torch.Tensor, max_norm: torch.Tensor) -> torch.Tensor:
    """``clip_grad_norm_`` per row: scale each row by min(1, max_norm / (‖row‖ + 1e-6))."""
    coef = (max_norm / (torch.linalg.vector_norm(grad, dim=1, keepdim=True) + 1e-6)).clamp_(max=1.0)
    return grad.mul_(coef)


class _StackedNoise:
    """The K agents' :class:`NoiseStream` draws, handed out as (K, 3) arrays; refilled in blocks so
    that each agent's noise still comes from its own seed alone."""

    def __init__(self, seeds: Sequence[int], block: int = 4096) -> None:
        self.streams = [NoiseStream(s, block) for s in seeds]
        self.block = block
        self._buffers: dict[str, np.ndarray] = {}
        self._pos: dict[str, int] = {}

    def next(self, name: str) -> np.ndarray:
        pos = self._pos.get(name, self.block)
        if pos == self.block:
            self._buffers[name] = np.stack([s.draw_block(name) for s in self.streams], axis=0)
            pos = 0
        self._pos[name] = pos + 1
        return self._buffers[name][:, pos]


class StackedADHDP:
    """K ADHDP agents trained in lockstep. Agent k has ``configs[k]`` and ``seeds[k]``."""

    def __init__(self, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> None:
        if len(configs) != len(seeds) or not configs:
            raise ValueError("need one config per seed")
        hidden = {c.hidden for c in configs}
        torque = {c.max_torque for c in configs}
        if len(hidden) != 1 or len(torque) != 1:
            raise ValueError("agents trained in lockstep must share hidden size and max_torque")
        self.configs, self.seeds = list(configs), list(seeds)
        self.k = k = len(configs)
        self.hidden, self.max_torque = hidden.pop(), torque.pop()
        self.actor_sizes = layer_sizes("actor", self.hidden)
        self.critic_sizes = layer_sizes("critic", self.hidden)
        actors, critics = [], []
        for seed in seeds:
            gen = agent_generator(seed)
            actors.append(initial_parameters("actor", self.hidden, gen))
            critics.append(initial_parameters("critic", self.hidden, gen))
        self.actor = torch.stack(actors)
        # Rows 0..K-1: online critics; rows K..2K-1: target critics (start as copies).
        self.critics = torch.cat([torch.stack(critics), torch.stack(critics)])
        self.critic = self.critics[:k]
        self.target = self.critics[k:]
        self._actor_layers = _Layers(self.actor, self.actor_sizes)
        self._critic_layers = _Layers(self.critics, self.critic_sizes)
        self._online_layers = _Layers(self.critic, self.critic_sizes)
        lrs = {(c.actor_lr, c.critic_lr) for c in configs}
        if len(lrs) != 1:
            raise ValueError("agents trained in lockstep must share learning rates")
        actor_lr, critic_lr = lrs.pop()
        self.actor_opt = _Adam(self.actor, actor_lr)
        self.critic_opt = _Adam(self.critic, critic_lr)
        self.noise = _StackedNoise(seeds)
        # Per-agent constants as broadcastable columns.
        self.gamma = np.array([c.gamma for c in configs])
        self.cost_scale = np.array([c.cost_scale for c in configs])
        self._kappa_np = np.array(
            [c.huber_kappa if c.critic_loss == "huber" else np.inf for c in configs], dtype=np.float32
        )
        self.tau = torch.tensor([c.tau if c.target_network else 1.0 for c in configs]).view(-1, 1)
        self.tps_sigma = np.array([c.tps_sigma_fraction * c.max_torque if c.tps else 0.0 for c in configs])
        self.actor_l2 = torch.tensor([c.actor_l2 for c in configs]).view(-1, 1)
        self.grad_clip = torch.tensor([c.grad_clip for c in configs]).view(-1, 1)
        self._sigma_start = np.array([c.exploration_sigma_start for c in configs])
        self._sigma_span = np.array([c.exploration_sigma_end for c in configs]) - self._sigma_start
        self._inv_decay = np.array(
            [1.0 / c.exploration_decay_steps if c.exploration_decay_steps > 0 else np.inf for c in configs]
        )
        self._freeze = np.array([c.actor_freeze_steps for c in configs])
        self._every = np.array([c.actor_every for c in configs])
        self._cache: dict | None = None  # π at the last next-states, for the next action

    # --- forward passes ------------------------------------------------------------------------

    def _actor_forward(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """x (K, R, 7) → actions (K, R, 3) and the activations [x, h1, h2, tanh_out]."""
        (w1, w2, w3), (b1, b2, b3) = self._actor_layers.transposed, self._actor_layers.biases
        h1 = torch.baddbmm(b1, x, w1).tanh_()
        h2 = torch.baddbmm(b2, h1, w2).tanh_()
        out = torch.baddbmm(b3, h2, w3).tanh_()
        return out * self.max_torque, [x, h1, h2, out]

    @staticmethod
    def _critic_forward(layers: _Layers, z: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """z (N, R, 10) → values (N, R, 1) and the activations [z, h1, h2]."""
        (w1, w2, w3), (b1, b2, b3) = layers.transposed, layers.biases
        h1 = torch.baddbmm(b1, z, w1).tanh_()
        h2 = torch.baddbmm(b2, h1, w2).tanh_()
        return torch.baddbmm(b3, h2, w3), [z, h1, h2]

    def _critic_input(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return torch.cat([x, u * (1.0 / self.max_torque)], dim=-1)

    # --- acting --------------------------------------------------------------------------------

    def act(self, states: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torques (K, 3) to apply at ``states`` (actor + exploration noise, clipped), and the noise.

        ``step`` is the global step (the same for all agents in lockstep) that sets the noise σ.
        """
        cache = self._cache
        if cache is None or not (cache["states"] is states or np.array_equal(cache["states"], states)):
            with torch.inference_mode():
                x = torch.from_numpy(np.asarray(states, dtype=np.float32)).view(self.k, 1, STATE_DIM)
                mean, acts = self._actor_forward(x)
            cache = {"states": states, "mean": mean, "acts": acts}
            self._cache = cache
        sigma = self._sigma_start + np.minimum(1.0, step * self._inv_decay) * self._sigma_span
        noise = sigma[:, None] * self.noise.next("explore")
        actions = np.clip(
            cache["mean"].view(self.k, ACTION_DIM).numpy().astype(np.float64) + noise,
            -self.max_torque,
            self.max_torque,
        )
        return actions, noise

    # --- learning ------------------------------------------------------------------------------

    def update(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        costs: np.ndarray,
        next_states: np.ndarray,
        terminated: np.ndarray,
        step: int,
    ) -> dict[str, np.ndarray]:
        """One online ADHDP update of every agent on its transition; returns per-agent values.

        ``critic_value`` and ``td_error`` are those of the critic before this update; the weights
        after it are what :meth:`vectors` returns.
        """
        with torch.inference_mode():
            return self._update(states, actions, costs, next_states, terminated, step)

    def _update(self, states, actions, costs, next_states, terminated, step):
        k = self.k
        cache = self._cache
        if cache is None or not (cache["states"] is states or np.array_equal(cache["states"], states)):
            raise RuntimeError("update() must follow act() on the same states")
        x = cache["acts"][0]
        x_next = torch.from_numpy(np.asarray(next_states, dtype=np.float32)).view(k, 1, STATE_DIM)
        u = torch.from_numpy(np.asarray(actions, dtype=np.float32)).view(k, 1, ACTION_DIM)
        scaled_cost = np.asarray(costs, dtype=np.float64) / self.cost_scale

        # 1. TD target from the target critics (rows K..2K-1), in the same pass as J(x, u).
        mean_next, acts_next = self._actor_forward(x_next)
        u_next = mean_next
        if self.tps_sigma.any():
            smooth = self.tps_sigma[:, None] * self.noise.next("tps")
            u_next = (mean_next + torch.from_numpy(smooth.astype(np.float32)).view(k, 1, ACTION_DIM)).clamp_(
                -self.max_torque, self.max_torque
            )
        z = torch.cat([self._critic_input(x, u), self._critic_input(x_next, u_next)])
        values, (z_all, h1_all, h2_all) = self._critic_forward(self._critic_layers, z)
        values_np = values.view(2 * k).numpy()
        value_np, bootstrap = values_np[:k], values_np[k:]
        discount = np.where(np.asarray(terminated, bool), 0.0, self.gamma).astype(np.float32)
        target_np = scaled_cost.astype(np.float32) + discount * bootstrap  # float32, as in torch

        # 2. Critic step: dL/dJ = clamp(J − y, ±κ) (κ = ∞ for ½e²), explicit backward, clip, Adam.
        d_out = torch.from_numpy(np.clip(value_np - target_np, -self._kappa_np, self._kappa_np)).view(k, 1, 1)
        grad = self._param_grad(d_out, z_all[:k], h1_all[:k], h2_all[:k], self._online_layers)
        _clip_rows(grad, self.grad_clip)
        self.critic_opt.step(grad)
        self.target.lerp_(self.critic, self.tau)

        # 3. Actor step for the agents scheduled to update.
        updating = (step >= self._freeze) & (step % self._every == 0)
        if updating.any():
            self._actor_step(cache["acts"], updating)

        # π(x') becomes the next action's mean where this step left the actor unchanged.
        self._cache = (
            None if updating.any() else {"states": next_states, "mean": mean_next, "acts": acts_next}
        )
        value64, target64 = value_np.astype(np.float64), target_np.astype(np.float64)
        return {
            "td_error": target64 - value64,
            "td_target": target64,
            "critic_value": value64,
            "scaled_cost": scaled_cost,
            "actor_updated": updating,
        }

    @staticmethod
    def _param_grad(d_top, inputs, h1, h2, layers: _Layers) -> torch.Tensor:
        """Flat parameter gradient (K, P) of a 3-layer tanh MLP (actor or critic), given the gradient
        ``d_top`` (K, 1, out) at its last layer's pre-activation and the forward activations."""
        w2, w3 = layers.weights[1], layers.weights[2]
        g_w3 = torch.bmm(d_top.transpose(1, 2), h2)
        d_h2 = torch.bmm(d_top, w3)
        d_z2 = torch.addcmul(d_h2, d_h2 * h2, h2, value=-1.0)  # through tanh: × (1 − h²)
        g_w2 = torch.bmm(d_z2.transpose(1, 2), h1)
        d_h1 = torch.bmm(d_z2, w2)
        d_z1 = torch.addcmul(d_h1, d_h1 * h1, h1, value=-1.0)
        g_w1 = torch.bmm(d_z1.transpose(1, 2), inputs)
        k = d_top.shape[0]
        parts = (g_w1, d_z1, g_w2, d_z2, g_w3, d_top)  # weight, bias per layer: torch parameter order
        return torch.cat([p.reshape(k, -1) for p in parts], dim=1)

    def _actor_step(self, acts: list[torch.Tensor], updating: np.ndarray) -> None:
        x, a1, a2, a_out = acts
        action = a_out * self.max_torque
        # Critic (already updated) at (x, π(x)), differentiated with respect to its input.
        _value, (_z, h1, h2) = self._critic_forward(self._online_layers, self._critic_input(x, action))
        (w1c, w2c, w3c) = self._online_layers.weights
        d_h2 = w3c  # dJ/dh2, (K, 1, 64)
        d_z2 = torch.addcmul(d_h2, d_h2 * h2, h2, value=-1.0)
        d_h1 = torch.bmm(d_z2, w2c)
        d_z1 = torch.addcmul(d_h1, d_h1 * h1, h1, value=-1.0)
        d_z = torch.bmm(d_z1, w1c)
        d_out = (
            d_z[:, :, STATE_DIM:] * (1.0 / self.max_torque) * self.max_torque
        )  # through u/u_max, then u_max·tanh
        # Actor backward: through u_max·tanh at the output, then the shared MLP gradient.
        d_z3 = torch.addcmul(d_out, d_out * a_out, a_out, value=-1.0)
        grad = self._param_grad(d_z3, x, a1, a2, self._actor_layers)
        grad.add_(self.actor * self.actor_l2)
        _clip_rows(grad, self.grad_clip)
        if updating.all():
            self.actor_opt.step(grad)
        else:
            self.actor_opt.step(grad, np.flatnonzero(updating))

    # --- parameters ----------------------------------------------------------------------------

    def vectors(self, agent: int) -> dict[str, np.ndarray]:
        """Flat float32 parameter vectors of one agent (fresh copies, torch parameter order)."""
        out = {"actor": self.actor[agent].numpy().copy(), "critic": self.critic[agent].numpy().copy()}
        if self.configs[agent].target_network:
            out["target_critic"] = self.target[agent].numpy().copy()
        return out

    def finite(self) -> np.ndarray:
        """Per agent: are all its weights finite?"""
        return (
            torch.isfinite(self.actor).all(dim=1)
            & torch.isfinite(self.critic).all(dim=1)
            & torch.isfinite(self.target).all(dim=1)
        ).numpy()


def select_agents(learner: StackedADHDP, rows: Sequence[int]) -> StackedADHDP:
    """A learner holding only agents ``rows`` of ``learner`` (their weights, Adam and noise state)."""
    idx = torch.as_tensor(list(rows), dtype=torch.long)
    out = StackedADHDP.__new__(StackedADHDP)
    out.__dict__.update(learner.__dict__)
    k = len(idx)
    out.k = k
    out.configs = [learner.configs[i] for i in rows]
    out.seeds = [learner.seeds[i] for i in rows]
    out.actor = learner.actor[idx].clone()
    out.critics = torch.cat([learner.critic[idx], learner.target[idx]]).clone()
    out.critic, out.target = out.critics[:k], out.critics[k:]
    out._actor_layers = _Layers(out.actor, out.actor_sizes)
    out._critic_layers = _Layers(out.critics, out.critic_sizes)
    out._online_layers = _Layers(out.critic, out.critic_sizes)
    for name, params in (("actor_opt", out.actor), ("critic_opt", out.critic)):
        old: _Adam = getattr(learner, name)
        new = _Adam(params, old.lr)
        new.exp_avg, new.exp_avg_sq = old.exp_avg[idx].clone(), old.exp_avg_sq[idx].clone()
        new.steps = old.steps[list(rows)].copy()
        setattr(out, name, new)
    noise = _StackedNoise.__new__(_StackedNoise)
    noise.streams = [learner.noise.streams[i] for i in rows]
    noise.block = learner.noise.block
    noise._buffers = {name: buf[list(rows)] for name, buf in learner.noise._buffers.items()}
    noise._pos = dict(learner.noise._pos)
    out.noise = noise
    rows_np = np.asarray(list(rows))
    for name in (
        "gamma",
        "cost_scale",
        "_kappa_np",
        "tps_sigma",
        "_sigma_start",
        "_sigma_span",
        "_inv_decay",
        "_freeze",
        "_every",
    ):
        setattr(out, name, getattr(learner, name)[rows_np])
    out.tau, out.actor_l2, out.grad_clip = learner.tau[idx], learner.actor_l2[idx], learner.grad_clip[idx]
    out._cache = None
    return out
