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
  3. actor (agents whose schedule says so): gradient of J(x, π(x)) + ½ λ ‖w_a‖² (+ the effort and
     saturation penalties of :class:`ADHDPConfig`) through the updated critic, clip, Adam (AdamW's
     decoupled decay instead of the ½ λ ‖w_a‖² term with ``actor_l2_mode="decoupled"``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agents import block, kernels
from agents.config import ADHDPConfig
from agents.networks import initial_parameters, layout
from agents.noise import StackedNoise, agent_generator
from dynamics import ACTION_DIM, STATE_DIM


@dataclass
class LearnerState:
    """Everything the learner updates, one row per agent: flat float32 weights (K, P) and their Adam
    moments, and int64 Adam step counts (K,). Fields are in the order the kernel takes them."""

    actor: np.ndarray
    critic: np.ndarray
    target: np.ndarray  # the target critic
    actor_m: np.ndarray
    actor_v: np.ndarray
    critic_m: np.ndarray
    critic_v: np.ndarray
    actor_steps: np.ndarray
    critic_steps: np.ndarray

    @classmethod
    def initial(
        cls, seeds: Sequence[int], hidden: int, actor_output_init: Sequence[float] | None = None
    ) -> LearnerState:
        """Fresh agents: PyTorch's default init from each agent's seed (the actor's last layer times
        ``actor_output_init``, per agent), target = critic, Adam at 0."""
        actors, critics = [], []
        for k, seed in enumerate(seeds):
            gen = agent_generator(seed)
            scale = 1.0 if actor_output_init is None else actor_output_init[k]
            actors.append(initial_parameters("actor", hidden, gen, scale).numpy())
            critics.append(initial_parameters("critic", hidden, gen).numpy())
        actor, critic = np.stack(actors), np.stack(critics)
        zeros = np.zeros_like
        return cls(
            actor, critic, critic.copy(), zeros(actor), zeros(actor), zeros(critic), zeros(critic),
            np.zeros(len(seeds), np.int64), np.zeros(len(seeds), np.int64),
        )  # fmt: skip

    def arrays(self) -> tuple[np.ndarray, ...]:
        """The fields as the kernel's ``learner`` tuple (no copies)."""
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def select(self, rows: Sequence[int]) -> LearnerState:
        """Agents ``rows`` only (contiguous copies: the kernel is compiled for C order)."""
        return LearnerState(*(np.ascontiguousarray(a[list(rows)]) for a in self.arrays()))


def _hyperparameters(configs: Sequence[ADHDPConfig]) -> np.ndarray:
    """The kernel's per-agent constants ``hyper`` (K, N_HYPER), with the two identities that make
    every variant one program: τ = 1 without a target network, κ = ∞ for ½e²."""
    hyper = np.zeros((len(configs), kernels.N_HYPER))
    for row, c in zip(hyper, configs):
        row[kernels.GAMMA], row[kernels.COST_SCALE] = c.gamma, c.cost_scale
        row[kernels.ACTOR_FREEZE], row[kernels.ACTOR_EVERY] = c.actor_freeze_steps, c.actor_every
        row[kernels.KAPPA] = c.huber_kappa if c.critic_loss == "huber" else np.inf
        row[kernels.TAU] = c.tau if c.target_network else 1.0
        row[kernels.ACTOR_L2] = c.actor_l2
        row[kernels.GRAD_CLIP] = c.grad_clip
        row[kernels.CRITIC_LR], row[kernels.ACTOR_LR] = c.critic_lr, c.actor_lr
        row[kernels.MAX_TORQUE] = c.max_torque
        row[kernels.ACTOR_SCALE] = c.actor_scale
        row[kernels.EFFORT], row[kernels.SATURATION] = c.effort_penalty, c.saturation_penalty
        row[kernels.SATURATION_MARGIN] = c.saturation_margin
        row[kernels.DECOUPLED_L2] = c.actor_l2_mode == "decoupled"
    return hyper


class ExplorationSchedule:
    """Each agent's exploration σ (N·m) at a global step: linear from start to end over its decay."""

    def __init__(self, configs: Sequence[ADHDPConfig]) -> None:
        self.start = np.array([c.exploration_sigma_start for c in configs])
        self.span = np.array([c.exploration_sigma_end for c in configs]) - self.start
        self.inv_decay = np.array(
            [1.0 / c.exploration_decay_steps if c.exploration_decay_steps > 0 else np.inf for c in configs]
        )

    def sigma(self, step: int) -> np.ndarray:
        frac = np.minimum(1.0, step * self.inv_decay) if step else (self.inv_decay == np.inf).astype(float)
        return self.start + frac * self.span  # no decay (inv_decay ∞): σ_end from step 0


class AgentRows:
    """What every lockstep learner's agents share: one row per agent of ``state.actor``,
    ``state.critic`` and ``state.target`` (flat float32 vectors, torch parameter order)."""

    configs: list[ADHDPConfig]
    state: object

    def vectors(self, agent: int) -> dict[str, np.ndarray]:
        """Flat float32 parameter vectors of one agent (fresh copies, torch parameter order)."""
        s = self.state
        out = {"actor": s.actor[agent].copy(), "critic": s.critic[agent].copy()}
        if self.configs[agent].target_network:
            out["target_critic"] = s.target[agent].copy()
        return out

    def actor_vector(self, agent: int) -> np.ndarray:
        """One agent's actor weights (a fresh copy): what its greedy evaluation runs."""
        return self.state.actor[agent].copy()

    def finite(self) -> np.ndarray:
        """Per agent: are all its weights finite?"""
        s = self.state
        return (
            np.isfinite(s.actor).all(axis=1)
            & np.isfinite(s.critic).all(axis=1)
            & np.isfinite(s.target).all(axis=1)
        )


class StackedADHDP(AgentRows):
    """K ADHDP agents trained in lockstep. Agent k has ``configs[k]`` and ``seeds[k]``; ``state`` and
    ``noise`` continue agents already trained (see :meth:`select`), else they start fresh."""

    #: The compiled update of every agent's step (a subclass with another critic brings its own).
    kernel = staticmethod(kernels.adhdp_update)
    #: The compiled pass over a block of steps (:mod:`agents.block`) with this learner's update.
    block = staticmethod(block.adhdp_block)

    def __init__(
        self,
        configs: Sequence[ADHDPConfig],
        seeds: Sequence[int],
        *,
        state: LearnerState | None = None,
        noise: StackedNoise | None = None,
    ) -> None:
        if len(configs) != len(seeds) or not configs:
            raise ValueError("need one config per seed")
        hidden = {c.hidden for c in configs}
        torque = {c.max_torque for c in configs}
        if len(hidden) != 1 or len(torque) != 1:
            raise ValueError("agents trained in lockstep must share hidden size and max_torque")
        self.configs, self.seeds = list(configs), list(seeds)
        self.k = len(configs)
        self.hidden, self.max_torque = hidden.pop(), torque.pop()
        self.state = (
            state
            if state is not None
            else LearnerState.initial(seeds, self.hidden, [c.actor_output_init for c in configs])
        )
        self.noise = noise if noise is not None else StackedNoise.from_seeds(seeds)
        # Per-agent constants, derived from the configs.
        self.hyper = _hyperparameters(configs)
        # contiguous, as the greedy evaluation passes it: one compiled specialisation serves both
        self._actor_scale = np.ascontiguousarray(self.hyper[:, kernels.ACTOR_SCALE])
        self.tps_sigma = np.array([c.tps_sigma_fraction * c.max_torque if c.tps else 0.0 for c in configs])
        self._tps = bool(self.tps_sigma.any())
        self.exploration = ExplorationSchedule(configs)
        self._no_smoothing = np.zeros((self.k, ACTION_DIM))
        self._mean = np.empty((self.k, ACTION_DIM), np.float32)
        self._mean_at: np.ndarray | None = None  # the states self._mean is π of
        self._input_scale: np.ndarray | None = None  # the actor's input scale (K, 7) float32, if any

    def select(self, rows: Sequence[int]) -> StackedADHDP:
        """A learner of agents ``rows`` only, each with its weights, Adam state and noise as they are."""
        rows = list(rows)
        return type(self)(  # a subclass (another critic) continues as itself
            [self.configs[i] for i in rows],
            [self.seeds[i] for i in rows],
            state=self.state.select(rows),
            noise=self.noise.select(rows),
        )

    # --- acting --------------------------------------------------------------------------------

    def _means(self, states: np.ndarray) -> np.ndarray:
        """π(states) (K, 3) float32, reusing the π(x') of the last update when ``states`` is x'."""
        if not self._holds_mean(states):
            x = np.ascontiguousarray(states, dtype=np.float32).reshape(self.k, STATE_DIM)
            if self._input_scale is not None:
                x = x * self._input_scale
            kernels.actor_means(self.hidden, self.state.actor, self._actor_scale, x, self._mean)
            self._mean_at = states
        return self._mean

    def act(self, states: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torques (K, 3) to apply at ``states`` (actor + exploration noise, clipped), and the noise.

        ``step`` is the global step (the same for all agents in lockstep) that sets the noise σ.
        """
        noise = self.exploration.sigma(step)[:, None] * self.noise.next("explore")
        actions = self._means(states) + noise  # float32 mean, float64 sum
        np.minimum(actions, self.max_torque, out=actions)
        np.maximum(actions, -self.max_torque, out=actions)
        return actions, noise

    @property
    def uses_tps(self) -> bool:
        """Does any agent draw target-policy smoothing noise?"""
        return self._tps

    def acting(self, states: np.ndarray) -> tuple:
        """What the compiled pass (:mod:`agents.block`) acts with from ``states``: the actor's mean
        buffer, whether it holds π(states) already (as :meth:`_means` reuses it), the actor's input
        scale, and the exploration schedule."""
        scaled = self._input_scale is not None
        scale = self._input_scale if scaled else np.ones((self.k, STATE_DIM), np.float32)
        e = self.exploration
        return (self._mean, self._holds_mean(states), scale, scaled, e.start, e.span, e.inv_decay)

    def _holds_mean(self, states: np.ndarray) -> bool:
        """Is the mean buffer π(``states``) already (left by the last update)?"""
        at = self._mean_at
        return at is states or (at is not None and bool(np.array_equal(at, states)))

    def acted(self, states: np.ndarray) -> None:
        """The compiled pass left π(``states``), with the actor after its last update, in the mean
        buffer (as :meth:`update` does)."""
        self._mean_at = states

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
        self.kernel(
            self.hidden,
            self.state.arrays(),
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


def compile_kernels(config: ADHDPConfig, learner_class: type | None = None) -> None:
    """Compile the kernels a learner with ``config``'s network size runs (or load them from numba's
    cache) by acting and updating once on a dummy transition: the same argument types as training.
    ``learner_class``: the lockstep learner (default :class:`StackedADHDP`)."""
    learner = (learner_class or StackedADHDP)([config], [0])
    state = np.zeros((1, STATE_DIM))
    state[0, 0] = 1.0
    actions, _ = learner.act(state, 0)
    learner.update(state, actions, np.zeros(1), state, np.zeros(1, bool), 0)


class ADHDPLearner:
    """ADHDP's learner (``critic_form`` "q"): the paper's MLP critic trained online, one compiled pass
    per agent and step (:class:`StackedADHDP`)."""

    description = "an MLP critic trained online"

    def key(self, config: ADHDPConfig) -> tuple:
        return ("q", config.hidden, config.max_torque)

    def make(self, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> StackedADHDP:
        return StackedADHDP(configs, seeds)

    def compile(self, config: ADHDPConfig) -> None:
        compile_kernels(config)

    def critic_training_loss(self, config: ADHDPConfig) -> dict:
        if config.critic_loss == "huber":
            return {"kind": "huber", "kappa": config.huber_kappa}
        return {"kind": "half_squared"}

    def critic_layout(self, config: ADHDPConfig, name: str) -> tuple[dict, dict[str, bytes]]:
        return layout(name, config.hidden, config.max_torque), {}


ADHDP = ADHDPLearner()
