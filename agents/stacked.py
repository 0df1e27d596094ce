"""The fast ADHDP learner: K agents in lockstep, one compiled update pass per step.

Each of the K agents (any mix of seeds and of the paper's variants) has its own actor, critic,
target critic and Adam state, stored as rows of stacked flat float32 arrays; one environment step of
all K agents is one call of :func:`agents.kernels.adhdp_update`. The math is the plain learner's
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

from agents import kernels
from agents.config import ADHDPConfig
from agents.networks import ACTION_DIM, STATE_DIM, NoiseStream, agent_generator, initial_parameters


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
        self.k = len(configs)
        self.hidden, self.max_torque = hidden.pop(), torque.pop()
        actors, critics = [], []
        for seed in seeds:
            gen = agent_generator(seed)
            actors.append(initial_parameters("actor", self.hidden, gen).numpy())
            critics.append(initial_parameters("critic", self.hidden, gen).numpy())
        self.actor = np.stack(actors)
        self.critic = np.stack(critics)
        self.target = self.critic.copy()  # target critics start as copies
        # Adam state (torch.optim.Adam defaults); each agent keeps its own step counts.
        self.actor_m, self.actor_v = np.zeros_like(self.actor), np.zeros_like(self.actor)
        self.critic_m, self.critic_v = np.zeros_like(self.critic), np.zeros_like(self.critic)
        self.actor_steps = np.zeros(self.k, np.int64)
        self.critic_steps = np.zeros(self.k, np.int64)
        self.noise = _StackedNoise(seeds)
        # Per-agent constants.
        self.hyper = np.zeros((self.k, kernels.N_HYPER))
        for row, c in zip(self.hyper, configs):
            row[kernels.GAMMA], row[kernels.COST_SCALE] = c.gamma, c.cost_scale
            row[kernels.ACTOR_FREEZE], row[kernels.ACTOR_EVERY] = c.actor_freeze_steps, c.actor_every
            row[kernels.KAPPA] = c.huber_kappa if c.critic_loss == "huber" else np.inf
            row[kernels.TAU] = c.tau if c.target_network else 1.0
            row[kernels.ACTOR_L2] = c.actor_l2
            row[kernels.GRAD_CLIP] = c.grad_clip
            row[kernels.CRITIC_LR], row[kernels.ACTOR_LR] = c.critic_lr, c.actor_lr
            row[kernels.MAX_TORQUE] = c.max_torque
        self.tps_sigma = np.array([c.tps_sigma_fraction * c.max_torque if c.tps else 0.0 for c in configs])
        self._sigma_start = np.array([c.exploration_sigma_start for c in configs])
        self._sigma_span = np.array([c.exploration_sigma_end for c in configs]) - self._sigma_start
        self._inv_decay = np.array(
            [1.0 / c.exploration_decay_steps if c.exploration_decay_steps > 0 else np.inf for c in configs]
        )
        self._alloc_outputs()
        self._mean_at: np.ndarray | None = None  # the states self._mean is π of

    def _alloc_outputs(self) -> None:
        k = self.k
        self._mean = np.empty((k, ACTION_DIM), np.float32)
        self._no_smoothing = np.zeros((k, ACTION_DIM))
        self._tps = bool(self.tps_sigma.any())

    # --- acting --------------------------------------------------------------------------------

    def _means(self, states: np.ndarray) -> np.ndarray:
        """π(states) (K, 3) float32, reusing the π(x') of the last update when ``states`` is x'."""
        if not (
            self._mean_at is states or (self._mean_at is not None and np.array_equal(self._mean_at, states))
        ):
            x = np.ascontiguousarray(states, dtype=np.float32).reshape(self.k, STATE_DIM)
            kernels.actor_means(self.hidden, self.actor, self.max_torque, x, self._mean)
            self._mean_at = states
        return self._mean

    def act(self, states: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torques (K, 3) to apply at ``states`` (actor + exploration noise, clipped), and the noise.

        ``step`` is the global step (the same for all agents in lockstep) that sets the noise σ.
        """
        sigma = self._sigma_start + np.minimum(1.0, step * self._inv_decay) * self._sigma_span
        noise = sigma[:, None] * self.noise.next("explore")
        actions = self._means(states) + noise  # float32 mean, float64 sum
        np.minimum(actions, self.max_torque, out=actions)
        np.maximum(actions, -self.max_torque, out=actions)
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
        k, f64 = self.k, np.float64
        # C-contiguous float64/bool inputs, always: the compiled kernel is specialised on them.
        contiguous = np.ascontiguousarray
        smoothing = self._no_smoothing
        if self._tps:
            smoothing = self.tps_sigma[:, None] * self.noise.next("tps")
        out = {  # in the kernel's order of outputs
            "critic_value": np.empty(k),
            "td_target": np.empty(k),
            "td_error": np.empty(k),
            "scaled_cost": np.empty(k),
            "actor_updated": np.empty(k, bool),
        }
        kernels.adhdp_update(
            self.hidden,
            (
                self.actor,
                self.critic,
                self.target,
                self.actor_m,
                self.actor_v,
                self.critic_m,
                self.critic_v,
                self.actor_steps,
                self.critic_steps,
            ),
            int(step),
            (
                contiguous(states, f64).reshape(k, STATE_DIM),
                contiguous(actions, f64).reshape(k, ACTION_DIM),
                contiguous(next_states, f64).reshape(k, STATE_DIM),
                contiguous(costs, f64).reshape(k),
                contiguous(terminated, bool).reshape(k),
                smoothing,
            ),
            self.hyper,
            (*out.values(), self._mean),
        )
        self._mean_at = next_states  # π(x') with the updated actor: the next action's mean
        return out

    # --- parameters ----------------------------------------------------------------------------

    def vectors(self, agent: int) -> dict[str, np.ndarray]:
        """Flat float32 parameter vectors of one agent (fresh copies, torch parameter order)."""
        out = {"actor": self.actor[agent].copy(), "critic": self.critic[agent].copy()}
        if self.configs[agent].target_network:
            out["target_critic"] = self.target[agent].copy()
        return out

    def finite(self) -> np.ndarray:
        """Per agent: are all its weights finite?"""
        return (
            np.isfinite(self.actor).all(axis=1)
            & np.isfinite(self.critic).all(axis=1)
            & np.isfinite(self.target).all(axis=1)
        )


_PER_AGENT = (
    "actor",
    "critic",
    "target",
    "actor_m",
    "actor_v",
    "critic_m",
    "critic_v",
    "actor_steps",
    "critic_steps",
    "hyper",
    "tps_sigma",
    "_sigma_start",
    "_sigma_span",
    "_inv_decay",
)


def compile_kernels(config: ADHDPConfig) -> None:
    """Compile the kernels a learner with ``config``'s network size runs (or load them from numba's
    cache) by acting and updating once on a dummy transition: the same argument types as training."""
    learner = StackedADHDP([config], [0])
    state = np.zeros((1, STATE_DIM))
    state[0, 0] = 1.0
    actions, _ = learner.act(state, 0)
    learner.update(state, actions, np.zeros(1), state, np.zeros(1, bool), 0)


def select_agents(learner: StackedADHDP, rows: Sequence[int]) -> StackedADHDP:
    """A learner holding only agents ``rows`` of ``learner`` (their weights, Adam and noise state)."""
    rows = list(rows)
    out = StackedADHDP.__new__(StackedADHDP)
    out.__dict__.update(learner.__dict__)
    out.k = len(rows)
    out.configs = [learner.configs[i] for i in rows]
    out.seeds = [learner.seeds[i] for i in rows]
    for name in _PER_AGENT:
        setattr(out, name, np.ascontiguousarray(getattr(learner, name)[rows]))
    noise = _StackedNoise.__new__(_StackedNoise)
    noise.streams = [learner.noise.streams[i] for i in rows]
    noise.block = learner.noise.block
    noise._buffers = {name: buf[rows] for name, buf in learner.noise._buffers.items()}
    noise._pos = dict(learner.noise._pos)
    out.noise = noise
    out._alloc_outputs()
    out._mean_at = None
    return out
