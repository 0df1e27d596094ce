"""The advantage-replay learner (issue #15; not ``remedy``): K agents in lockstep, batched in torch.

Why not ADHDP's critic: at dt = 0.01 s one action moves the next state by dt·J⁻¹·u, so
Q(x, u) − V(x) is O(dt) and an MLP's ∂Q/∂u is mostly its own fitting error; one transition per
step (consecutive states almost equal) does not teach V its ω-gradient either. Advantage updating
(Tallec, Blier & Ollivier, ICML 2019) writes J(x, u) = V(x) + dt·A(x, u), so the action's effect is
an O(1) function A, and trains on the TD residual in rate form; a replay buffer decorrelates the
samples. A(x, u) = Â(x, u) − Â(x, 0) makes J a function of its own weights (V(x) is the value of
zero torque for one step): the recordings store J as a network program, and the analyzers evaluate
it unchanged (:class:`agents.networks.AdvantageCritic` is the same function as a torch module).

Per step, for each agent k (the order of :class:`agents.reference.ReferenceAdvantageReplay`):
  0. store (x, u, c' = c / α_cost, x', terminal) in its buffer; draw B indices uniformly from what
     it holds (its own generator, :func:`agents.noise.replay_generator`);
  1. y = c' + γ (1 − terminal) J̄(x', π(x')) on the minibatch and on this step's own transition;
  2. critic: ½ mean_b δ_b², δ = (y − J(x, u)) / dt; clip to ``grad_clip``; Adam; J̄ ← lerp(J̄, J, τ);
  3. actor (when its schedule says so): mean_b Â(x_b, π(x_b)) through the updated critic (the
     rate-form cost of its action: (J(x, π(x)) − J(x, 0)) / dt); clip; Adam.
The recorded ``critic_value``, ``td_target`` and ``td_error`` are those of the step's own
transition with the critic before the update, as for ADHDP.

Agents are rows of stacked float32 arrays (numpy, shared with the torch views the math runs on), so
one step of K agents is a few batched matmuls: per-op overhead is paid once for all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from agents.config import ADHDPConfig
from agents.networks import initial_parameters, layer_sizes, num_params
from agents.noise import StackedNoise, agent_generator, replay_generator
from agents.stacked import AgentRows, ExplorationSchedule
from dynamics import ACTION_DIM, STATE_DIM

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8  # torch.optim.Adam defaults


def lockstep_key(config: ADHDPConfig) -> tuple:
    """What agents trained in one lockstep of this learner must share (their buffers and batches are
    stacked arrays)."""
    return (config.hidden, config.max_torque, config.replay_size, config.batch_size, config.control_period)


def initial_critic(hidden: int, generator: torch.Generator) -> torch.Tensor:
    """The advantage-form critic's flat initial vector, [V, Â], each PyTorch's default init."""
    return torch.cat(
        [initial_parameters("value", hidden, generator), initial_parameters("critic", hidden, generator)]
    )


@dataclass
class AdvantageState:
    """Weights (K, P) float32, their Adam moments, Adam step counts (K,) and the replay buffers
    (K, N, ·) float32 (``terminal`` 0/1), one row per agent; ``stored`` transitions so far (the same
    for every agent: they step in lockstep)."""

    actor: np.ndarray
    critic: np.ndarray
    target: np.ndarray
    actor_m: np.ndarray
    actor_v: np.ndarray
    critic_m: np.ndarray
    critic_v: np.ndarray
    actor_steps: np.ndarray
    critic_steps: np.ndarray
    buffer_x: np.ndarray
    buffer_u: np.ndarray
    buffer_cost: np.ndarray
    buffer_next: np.ndarray
    buffer_terminal: np.ndarray
    noise: np.ndarray  # the exploration noise's current value (OU state), (K, 3) float64
    stored: int = 0

    @classmethod
    def initial(cls, configs: Sequence[ADHDPConfig], seeds: Sequence[int], hidden: int) -> AdvantageState:
        actors, critics = [], []
        for c, seed in zip(configs, seeds):
            gen = agent_generator(seed)
            actors.append(initial_parameters("actor", hidden, gen, c.actor_output_init).numpy())
            critics.append(initial_critic(hidden, gen).numpy())
        actor, critic = np.stack(actors), np.stack(critics)
        k, n = len(seeds), configs[0].replay_size
        zeros = np.zeros_like
        return cls(
            actor, critic, critic.copy(), zeros(actor), zeros(actor), zeros(critic), zeros(critic),
            np.zeros(k, np.int64), np.zeros(k, np.int64),
            np.zeros((k, n, STATE_DIM), np.float32), np.zeros((k, n, ACTION_DIM), np.float32),
            np.zeros((k, n), np.float32), np.zeros((k, n, STATE_DIM), np.float32),
            np.zeros((k, n), np.float32), np.zeros((k, ACTION_DIM)),
        )  # fmt: skip

    def select(self, rows: Sequence[int]) -> AdvantageState:
        rows = list(rows)
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "stored"}
        return AdvantageState(
            **{k: np.ascontiguousarray(a[rows]) for k, a in arrays.items()}, stored=self.stored
        )


def _mlp(flat: torch.Tensor, sizes: list[int], z: torch.Tensor) -> torch.Tensor:
    """K tanh MLPs (rows of ``flat``, torch ``parameters_to_vector`` order) on inputs (K, B, in)."""
    k, offset, h = flat.shape[0], 0, z
    for n, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = flat[:, offset : offset + o * i].view(k, o, i)
        b = flat[:, offset + o * i : offset + o * i + o].view(k, 1, o)
        offset += o * i + o
        h = torch.baddbmm(b, h, w.transpose(1, 2))
        if n < len(sizes) - 2:
            h = torch.tanh(h)
    return h


class StackedAdvantageReplay(AgentRows):
    """K advantage-replay agents trained in lockstep (the interface of
    :class:`agents.stacked.StackedADHDP`)."""

    def __init__(
        self,
        configs: Sequence[ADHDPConfig],
        seeds: Sequence[int],
        *,
        state: AdvantageState | None = None,
        noise: StackedNoise | None = None,
        replay: list[np.random.Generator] | None = None,
    ) -> None:
        if len(configs) != len(seeds) or not configs:
            raise ValueError("need one config per seed")
        if not all(c.advantage for c in configs):
            raise ValueError("every config must have critic_form 'advantage'")
        shared = {lockstep_key(c) for c in configs}
        if len(shared) != 1:
            raise ValueError(
                "agents trained in lockstep must share hidden size, max_torque, replay_size, batch_size "
                "and control_period"
            )
        self.configs, self.seeds, self.k = list(configs), list(seeds), len(configs)
        c0 = configs[0]
        self.hidden, self.max_torque, self.batch, self.dt = (
            c0.hidden,
            c0.max_torque,
            c0.batch_size,
            c0.control_period,
        )
        self.capacity = c0.replay_size
        self.state = state if state is not None else AdvantageState.initial(configs, seeds, self.hidden)
        self.noise = noise if noise is not None else StackedNoise.from_seeds(seeds)
        self.replay = replay if replay is not None else [replay_generator(s) for s in seeds]
        self._actor_sizes = layer_sizes("actor", self.hidden)
        self._value_sizes = layer_sizes("value", self.hidden)
        self._advantage_sizes = layer_sizes("critic", self.hidden)
        self._value_params = num_params("value", self.hidden)

        def column(values):
            return torch.tensor(values, dtype=torch.float32)

        self._state_scale = column([c.state_scales for c in configs]).view(self.k, 1, STATE_DIM)
        self._actor_scale = column([c.actor_scale for c in configs]).view(self.k, 1, 1)
        self._gamma = column([c.gamma for c in configs]).view(self.k, 1)
        self._cost_scale = np.array([c.cost_scale for c in configs])
        self._tau = column([c.tau if c.target_network else 1.0 for c in configs]).view(self.k, 1)
        self._clip = column([c.grad_clip for c in configs])
        self._critic_lr = np.array([c.critic_lr for c in configs])
        self._actor_lr = np.array([c.actor_lr for c in configs])
        self.exploration = ExplorationSchedule(configs)
        corr = np.array([c.exploration_correlation_time for c in configs])
        self._ou_keep = np.where(corr > 0, np.exp(-self.dt / np.where(corr > 0, corr, 1.0)), 0.0)
        self._ou_fresh = np.sqrt(1.0 - self._ou_keep**2)
        self._rows = torch.arange(self.k)[:, None]
        self._inv_max_torque = torch.tensor(1.0 / self.max_torque, dtype=torch.float32)

    def select(self, rows: Sequence[int]) -> StackedAdvantageReplay:
        """A learner of agents ``rows`` only, each with its weights, Adam state, buffer and draws as
        they are."""
        rows = list(rows)
        return StackedAdvantageReplay(
            [self.configs[i] for i in rows],
            [self.seeds[i] for i in rows],
            state=self.state.select(rows),
            noise=self.noise.select(rows),
            replay=[self.replay[i] for i in rows],
        )

    # --- the networks, on torch views of the rows ---------------------------------------------

    def _policy(self, actor: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """π(x) (K, B, 3) for states x (K, B, 7)."""
        return self._actor_scale * torch.tanh(_mlp(actor, self._actor_sizes, x * self._state_scale))

    def _advantage(self, critic: torch.Tensor, xs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Â([s ⊙ x, u / u_max]) (K, B) for scaled states xs (K, B, 7)."""
        z = torch.cat([xs, u * self._inv_max_torque], dim=2)  # as the recorded program rounds it
        return _mlp(critic[:, self._value_params :], self._advantage_sizes, z)[..., 0]

    def _critic(self, critic: torch.Tensor, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """J(x, u) = V(s ⊙ x) + dt (Â(s ⊙ x, u) − Â(s ⊙ x, 0)), (K, B)."""
        xs = x * self._state_scale
        b = x.shape[1]
        both = self._advantage(critic, torch.cat([xs, xs], dim=1), torch.cat([u, torch.zeros_like(u)], dim=1))
        value = _mlp(critic[:, : self._value_params], self._value_sizes, xs)[..., 0]
        return value + self.dt * (both[:, :b] - both[:, b:])

    # --- acting --------------------------------------------------------------------------------

    def _means(self, states: np.ndarray) -> np.ndarray:
        """π(x_k) (K, 3) float32 with the current actors."""
        x = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32).reshape(self.k, 1, STATE_DIM))
        with torch.no_grad():
            return self._policy(torch.from_numpy(self.state.actor), x)[:, 0].numpy()

    def greedy_actions(self, states: np.ndarray) -> np.ndarray:
        """π(x_k) (K, 3) float64, clipped to the limit: the actors' own torques, no noise."""
        return np.clip(self._means(states).astype(np.float64), -self.max_torque, self.max_torque)

    def act(self, states: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torques (K, 3) to apply at ``states`` (actor + exploration noise, clipped), and the noise."""
        sigma = self.exploration.sigma(step)
        noise = self.state.noise
        noise *= self._ou_keep[:, None]
        noise += (self._ou_fresh * sigma)[:, None] * self.noise.next("explore")
        actions = self._means(states) + noise  # float32 mean, float64 sum
        np.clip(actions, -self.max_torque, self.max_torque, out=actions)
        return actions, noise.copy()

    # --- learning ------------------------------------------------------------------------------

    def _store(self, states, actions, scaled_costs, next_states, terminated) -> int:
        """Store each agent's transition; return how many its buffer holds."""
        s = self.state
        pos = s.stored % self.capacity
        s.buffer_x[:, pos], s.buffer_u[:, pos] = states, actions
        s.buffer_cost[:, pos], s.buffer_next[:, pos] = scaled_costs, next_states
        s.buffer_terminal[:, pos] = terminated
        s.stored += 1
        return min(s.stored, self.capacity)

    def update(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        costs: np.ndarray,
        next_states: np.ndarray,
        terminated: np.ndarray,
        step: int,
    ) -> dict[str, np.ndarray]:
        """One step of every agent on a minibatch of its buffer (this transition stored first)."""
        k, b, s = self.k, self.batch, self.state
        scaled_cost = np.asarray(costs, np.float64).reshape(k) / self._cost_scale
        held = self._store(
            np.asarray(states).reshape(k, STATE_DIM), np.asarray(actions).reshape(k, ACTION_DIM),
            scaled_cost, np.asarray(next_states).reshape(k, STATE_DIM), np.asarray(terminated).reshape(k),
        )  # fmt: skip
        index = torch.from_numpy(np.stack([rng.integers(0, held, b) for rng in self.replay]))
        last = (s.stored - 1) % self.capacity  # the step's own transition, as the batch's last column
        index = torch.cat([index, torch.full((k, 1), last, dtype=index.dtype)], dim=1)

        def batch(buffer: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(buffer)[self._rows, index]

        x, u, cost = batch(s.buffer_x), batch(s.buffer_u), batch(s.buffer_cost)
        x_next, terminal = batch(s.buffer_next), batch(s.buffer_terminal)
        actor, critic, target = (torch.from_numpy(a) for a in (s.actor, s.critic, s.target))

        # 1. TD targets y = c' + γ (1 − terminal) J̄(x', π(x')).
        with torch.no_grad():
            y = cost + self._gamma * (1.0 - terminal) * self._critic(
                target, x_next, self._policy(actor, x_next)
            )
        # 2. Critic on the rate-form residual δ = (y − J) / dt, the own transition (column b) left out.
        critic.requires_grad_(True)
        value = self._critic(critic, x, u)
        delta = (y - value) / self.dt
        loss = 0.5 * delta[:, :b].square().mean(dim=1).sum()
        (grad,) = torch.autograd.grad(loss, critic)
        critic.requires_grad_(False)
        # Â's output bias cancels in J: its gradient is rounding noise, which Adam would amplify.
        grad[:, -1] = 0.0
        s.critic_steps += 1
        with torch.no_grad():
            _clip_rows(grad, self._clip)
            _adam(critic, torch.from_numpy(s.critic_m), torch.from_numpy(s.critic_v), grad,
                  s.critic_steps, self._critic_lr)  # fmt: skip
            target.lerp_(critic, self._tau)  # as torch computes it: an exact copy at τ = 1

        # 3. Actor: mean_b Â(x_b, π(x_b)) under the updated critic (frozen).
        updated = np.array([c.actor_updates_at(step) for c in self.configs])
        if updated.any():
            actor.requires_grad_(True)
            states = x[:, :b]
            policy = self._policy(actor, states)
            cost_of_action = self._advantage(critic, states * self._state_scale, policy).mean(dim=1).sum()
            (grad,) = torch.autograd.grad(cost_of_action, actor)
            actor.requires_grad_(False)
            with torch.no_grad():
                _clip_rows(grad, self._clip)
                rows = np.flatnonzero(updated)
                s.actor_steps[rows] += 1
                if len(rows) == k:
                    _adam(actor, torch.from_numpy(s.actor_m), torch.from_numpy(s.actor_v), grad,
                          s.actor_steps, self._actor_lr)  # fmt: skip
                else:  # some agents' actors are frozen: step the others' rows only
                    sub = torch.from_numpy(rows)
                    p, m, v = actor[sub], torch.from_numpy(s.actor_m[rows]), torch.from_numpy(s.actor_v[rows])
                    _adam(p, m, v, grad[sub], s.actor_steps[rows], self._actor_lr[rows])
                    actor[sub], s.actor_m[rows], s.actor_v[rows] = p, m.numpy(), v.numpy()
        own = value[:, b].detach().double().numpy(), y[:, b].double().numpy()
        return {
            "critic_value": own[0],
            "td_target": own[1],
            "td_error": own[1] - own[0],
            "scaled_cost": scaled_cost,
            "actor_updated": updated,
        }

    def action_gradient(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """∂J/∂u (K, 3) of each agent's critic at (x_k, u_k), in scaled cost per N·m: what its actor
        follows (the diagnostic of docs/fidelity.md)."""
        x = torch.as_tensor(np.asarray(states, np.float32).reshape(self.k, 1, STATE_DIM))
        u = torch.as_tensor(np.asarray(actions, np.float32).reshape(self.k, 1, ACTION_DIM)).requires_grad_(
            True
        )
        (grad,) = torch.autograd.grad(self._critic(torch.from_numpy(self.state.critic), x, u).sum(), u)
        return grad[:, 0].double().numpy()


def _clip_rows(grad: torch.Tensor, max_norm: torch.Tensor) -> None:
    """``clip_grad_norm_`` row by row: each agent's gradient times min(1, max_norm / (‖g‖ + 1e-6))."""
    coef = (max_norm / (torch.linalg.vector_norm(grad, dim=1) + 1e-6)).clamp(max=1.0)
    grad *= coef[:, None]


def _adam(
    p: torch.Tensor, m: torch.Tensor, v: torch.Tensor, g: torch.Tensor, steps: np.ndarray, lr: np.ndarray
) -> None:
    """One ``torch.optim.Adam`` step (defaults) per row: row k at Adam step ``steps[k]``, rate ``lr[k]``."""
    m.lerp_(g, 1 - BETA1)
    v.mul_(BETA2).addcmul_(g, g, value=1 - BETA2)
    steps = steps.astype(np.float64)
    step_size = torch.from_numpy(lr / (1 - BETA1**steps)).float()[:, None]
    bias2_sqrt = torch.from_numpy(np.sqrt(1 - BETA2**steps)).float()[:, None]
    p.addcdiv_(m * step_size, (v.sqrt() / bias2_sqrt).add_(EPS), value=-1.0)
