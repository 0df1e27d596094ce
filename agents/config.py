"""ADHDP hyperparameters: one frozen dataclass, the paper's four variants (Table 2) and ``remedy``.

Where the paper is silent or contradicts itself, the choice is documented on the field.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ADHDPConfig:
    """Every hyperparameter of one ADHDP learner (paper Section 2.3 and "Common simulation setup").

    Networks (both read "two-layer MLP with 64 hidden units" as two hidden layers of 64 units):
      actor  π(x):    7 → 64 → 64 → 3, tanh hidden, tanh output scaled to ±max_torque;
      critic J(x, u): [x, u / max_torque] (10) → 64 → 64 → 1, tanh hidden, linear output.
    """

    name: str = "custom"
    #: Discount factor γ of the cost-to-go the critic estimates.
    gamma: float = 0.95
    #: Hidden units of each of the two hidden layers (actor and critic).
    hidden: int = 64
    #: The actor: "mlp", the paper's 7 → H → H → 3; "linear" (with the quadratic critic only), the
    #: linear actor of LQ adaptive critics (Lewis & Vrabie 2009) π(x) = u_max · tanh(W x + b), 7 → 3
    #: (24 weights): the greedy policy of a quadratic critic is linear in the state.
    actor_form: Literal["mlp", "linear"] = "mlp"
    #: Adam learning rate of the actor.
    actor_lr: float = 1e-4
    #: Adam learning rate of the critic.
    critic_lr: float = 1e-3
    #: Global gradient-norm clip applied to each network's gradient before its Adam step.
    grad_clip: float = 1.0
    #: Bootstrap the TD target from a Polyak-averaged target critic (else from the online critic).
    target_network: bool = False
    #: Polyak rate τ: after each critic step, w̄ ← (1 − τ) w̄ + τ w.
    tau: float = 0.005
    #: Numeric cost scaling α_cost: the critic is trained on c' = c / α_cost (1 = off; the paper uses 10).
    cost_scale: float = 1.0
    #: Critic loss on e = J(x, u) − y: "mse" is ½e², "huber" is the paper's Huber loss with κ below.
    critic_loss: Literal["mse", "huber"] = "mse"
    #: Huber threshold κ (in units of the scaled cost). The paper gives no value; 1.0 (smooth ℓ1).
    huber_kappa: float = 1.0
    #: Target-policy smoothing: Gaussian noise on the bootstrap action, then clipped to ±max_torque.
    tps: bool = False
    #: TPS noise σ as a fraction of max_torque (the paper: 5 % of the torque limit).
    tps_sigma_fraction: float = 0.05
    #: Exploration noise σ (N·m) added to the actor's torque: linear decay from start to end.
    exploration_sigma_start: float = 0.02
    exploration_sigma_end: float = 0.005
    exploration_decay_steps: int = 50_000
    #: Actor update period in steps (delayed actor updates). The paper says both 5 and 10 for the
    #: target-network variant; we take 10 (its "after pretrain freeze, every 10 steps" paragraph).
    actor_every: int = 1
    #: Steps at the start during which the actor is frozen and only the critic trains. The paper
    #: says both 30,000 and 10,000; we take 10,000 (its "Pretrain freeze" paragraph).
    actor_freeze_steps: int = 0
    #: L2 regularisation λ of the actor's weights and biases (see ``actor_l2_mode``).
    actor_l2: float = 0.0
    #: How λ acts. "loss": the actor loss adds ½ λ ‖w_a‖², whose gradient goes through the gradient
    #: clip and Adam (= torch ``Adam(weight_decay=λ)``; the paper's "L2 regularization"). "decoupled":
    #: AdamW's weight decay, w_a ← (1 − lr·λ) w_a before each Adam step, outside clip and Adam.
    actor_l2_mode: Literal["loss", "decoupled"] = "loss"
    #: Effort penalty ρ (the paper's "stronger regularisation of control effort"): the
    #: actor's objective adds ½ ρ ‖π(x) / max_torque‖², in units of the scaled cost.
    effort_penalty: float = 0.0
    #: Saturation barrier μ (the paper's "objective that penalises near-saturation actions"): the
    #: actor's objective adds ½ μ Σ_i max(0, |π_i(x)| / max_torque − saturation_margin)², a hinge
    #: that is zero below the margin.
    saturation_penalty: float = 0.0
    #: Where the saturation barrier starts, as a fraction of max_torque.
    saturation_margin: float = 0.8
    #: The actor's last layer at initialisation: PyTorch's default init times this. At 1 the untrained
    #: actor already commands a state-independent torque of ~0.1 N·m (tanh of its output bias and
    #: weights), which spins the spacecraft away during the actor's freeze; DDPG (Lillicrap et al.
    #: 2016) draws its last layer from U(±3e-3) for this reason, about 0.02 here.
    actor_output_init: float = 1.0
    #: The actor's output range as a fraction f of the limit (the paper's "actor output scaling
    #: relative to the torque limit"): π(x) = f · max_torque · tanh(·). Applied torques are still
    #: clipped to ±max_torque (noise can reach it).
    actor_output_fraction: float = 1.0
    #: Actuator limit (N·m); the actor's tanh output is scaled to it and actions clipped to it.
    max_torque: float = 0.5
    #: What the critic is. "q": one MLP J(x, u) trained online on each step's transition (ADHDP, the
    #: paper). "quadratic": J(x, u) = w · φ(x, u), φ the products z_i z_j (i ≤ j) of
    #: z = [sign(q0) q_{1:3}, ω, u / u_max] and 1 (46 weights), fitted each step by recursive
    #: least-squares TD (Bradtke & Barto 1996) with the forgetting factor and prior below; its actor is
    #: trained as ADHDP's (:mod:`agents.quadratic`); ``critic_lr`` and ``tau`` do not apply to it.
    critic_form: Literal["q", "quadratic"] = "q"
    #: Per-feature scale of the state [q0, q1, q2, q3, ω1, ω2, ω3] before the actor sees it (with the
    #: quadratic critic only; 0 hides a feature); None: unscaled.
    state_scale: tuple[float, ...] | None = None
    #: Where each training episode starts. "paper": the paper's start (20° about [1, −0.5, 0.2], at
    #: rest), every episode. "random" (beyond the paper's protocol): a new start each episode from
    #: :func:`dynamics.random_starts`, a uniformly random axis and an angle up to
    #: ``start_max_angle_deg``, body rates up to ``start_max_rate``, drawn from the agent's seed.
    start_states: Literal["paper", "random"] = "paper"
    #: The largest start angle (degrees) of ``start_states="random"``.
    start_max_angle_deg: float = 60.0
    #: The largest initial body rate (rad/s) of ``start_states="random"``.
    start_max_rate: float = 0.05
    # --- the quadratic critic (critic_form "quadratic"; agents.quadratic) ----------------------
    #: RLS forgetting factor λ_f: each step the evidence so far is weighted by λ_f, so the critic
    #: remembers ~1 / (1 − λ_f) steps (10,000 = 2 episodes at 0.9999) and follows the changing actor.
    critic_forgetting: float = 0.9999
    #: The prior's variance δ: P starts as δ·I (weights start at 0), a ridge of 1/δ on the first fits.
    critic_prior: float = 100.0

    @property
    def state_scales(self) -> tuple[float, ...]:
        """The 7 factors the state is multiplied by before the networks see it (1 without a scale)."""
        return self.state_scale or (1.0,) * 7

    @property
    def actor_hidden(self) -> int:
        """The actor's hidden width (0: the linear actor)."""
        return 0 if self.actor_form == "linear" else self.hidden

    @property
    def quadratic(self) -> bool:
        """Is the critic the quadratic one fitted by RLS-TD (:mod:`agents.quadratic`)?"""
        return self.critic_form == "quadratic"

    def exploration_sigma(self, step: int) -> float:
        """σ of the exploration noise at global step ``step`` (linear decay, then constant)."""
        frac = min(1.0, step / self.exploration_decay_steps) if self.exploration_decay_steps > 0 else 1.0
        return self.exploration_sigma_start + frac * (
            self.exploration_sigma_end - self.exploration_sigma_start
        )

    @property
    def actor_scale(self) -> float:
        """The actor's output scale f · max_torque (N·m): π(x) = actor_scale · tanh(·)."""
        return self.actor_output_fraction * self.max_torque

    def actor_updates_at(self, step: int) -> bool:
        """True if the actor takes a gradient step at global step ``step``."""
        return step >= self.actor_freeze_steps and step % self.actor_every == 0

    def replace(self, **changes) -> ADHDPConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __post_init__(self) -> None:
        if self.critic_loss not in ("mse", "huber"):
            raise ValueError(f"critic_loss must be 'mse' or 'huber', got {self.critic_loss!r}")
        for name in (
            "gamma",
            "actor_lr",
            "critic_lr",
            "grad_clip",
            "cost_scale",
            "huber_kappa",
            "max_torque",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.actor_l2_mode not in ("loss", "decoupled"):
            raise ValueError(f"actor_l2_mode must be 'loss' or 'decoupled', got {self.actor_l2_mode!r}")
        for name in ("actor_l2", "effort_penalty", "saturation_penalty"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0")
        if not 0 <= self.saturation_margin < 1:
            raise ValueError("saturation_margin must be in [0, 1)")
        if not self.actor_output_init >= 0:
            raise ValueError("actor_output_init must be >= 0")
        if not 0 < self.actor_output_fraction <= 1:
            raise ValueError("actor_output_fraction must be in (0, 1]")
        if not 0 < self.tau <= 1:
            raise ValueError("tau must be in (0, 1]")
        if self.actor_every < 1 or self.actor_freeze_steps < 0 or self.hidden < 1:
            raise ValueError("actor_every and hidden must be >= 1, actor_freeze_steps >= 0")
        if self.start_states not in ("paper", "random"):
            raise ValueError(f"start_states must be 'paper' or 'random', got {self.start_states!r}")
        if not (0 <= self.start_max_angle_deg <= 180 and 0 <= self.start_max_rate < math.inf):
            raise ValueError("start_max_angle_deg must be in [0, 180], start_max_rate finite and >= 0")
        if self.critic_form not in ("q", "quadratic"):
            raise ValueError(f"critic_form must be 'q' or 'quadratic', got {self.critic_form!r}")
        if not (0 < self.critic_forgetting <= 1 and 0 < self.critic_prior < math.inf):
            raise ValueError("critic_forgetting must be in (0, 1], critic_prior positive and finite")
        if self.state_scale is not None:
            object.__setattr__(self, "state_scale", tuple(float(v) for v in self.state_scale))
            if len(self.state_scale) != 7 or not all(math.isfinite(v) for v in self.state_scale):
                raise ValueError("state_scale must have 7 finite entries (q0, q1, q2, q3, w1, w2, w3)")
        if self.state_scale is not None and not self.quadratic:
            raise ValueError("state_scale needs critic_form 'quadratic'")
        if self.actor_form not in ("mlp", "linear"):
            raise ValueError(f"actor_form must be 'mlp' or 'linear', got {self.actor_form!r}")
        if self.actor_form == "linear" and not self.quadratic:
            raise ValueError("actor_form 'linear' needs critic_form 'quadratic'")
        if self.quadratic:
            unsupported = [name for name in ("tps", "target_network") if getattr(self, name)]
            if unsupported or self.critic_loss != "mse":
                raise ValueError(
                    "critic_form 'quadratic' is fitted by RLS-TD without a target critic, TPS or Huber "
                    f"(set: {unsupported or 'critic_loss'})"
                )


_STABLE = dict(
    target_network=True,
    tau=0.005,
    exploration_sigma_start=0.05,
    exploration_sigma_end=0.02,
    exploration_decay_steps=50_000,
    actor_every=10,
    actor_freeze_steps=10_000,
    actor_l2=0.1,
)

#: ``remedy``: ADHDP with a linear-quadratic critic fitted by recursive least-squares TD and a linear
#: actor (:mod:`agents.quadratic`); everything else is the paper's (γ = 0.95, no cost scaling,
#: Gaussian exploration, one online update per step, Adam on the actor through ∂J/∂u). What each
#: choice was measured to do is in docs/fidelity.md ("remedy").
_REMEDY = dict(
    # The action-value of a linear plant with a quadratic cost is a quadratic form: fit it exactly.
    critic_form="quadratic",
    # The greedy policy of a quadratic critic is linear in the state.
    actor_form="linear",
    # The actor does not see q0 = cos(θ/2) ≈ 1, which would act as a second bias.
    state_scale=(0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
    # Frozen for 4 episodes while the critic fits the zero-torque data.
    actor_freeze_steps=20_000,
    actor_lr=1e-3,
    # Its one layer starts at 0: no torque before it has learned one.
    actor_output_init=0.0,
    # Enough exploration to keep the 46 features excited as the craft settles.
    exploration_sigma_start=0.05,
    exploration_sigma_end=0.01,
    exploration_decay_steps=100_000,
    # No gradient clip to speak of: Adam normalises the step.
    grad_clip=1e6,
)

#: ``remedy-random``: ``remedy`` trained from random start states (beyond the paper's protocol, which
#: starts every episode at 20° about [1, −0.5, 0.2]): each episode starts at a uniformly random axis
#: and angle up to 60°, with body rates up to 0.02 rad/s (the evaluation's go to 0.05). Chosen on
#: seeds 20-43 and checked on unseen seeds (docs/fidelity.md, "Controllers that generalise").
_REMEDY_RANDOM = dict(_REMEDY, start_states="random", start_max_angle_deg=60.0, start_max_rate=0.02)

#: The paper's Table 2. ``basic``: ADHDP as in Si & Wang (online critic bootstraps itself; actor every
#: step; policy noise 0.02 → 0.005 over 50k steps). ``target``: + target critic (τ = 0.005), delayed
#: and frozen actor, actor L2 0.1, exploration 0.05 → 0.02. ``stabilized-tps``: + cost scaling (10),
#: Huber critic loss and target-policy smoothing (σ = 5 % of max torque). ``stabilized``: the same
#: without TPS.
VARIANTS: dict[str, ADHDPConfig] = {
    "basic": ADHDPConfig(name="basic"),
    "target": ADHDPConfig(name="target", **_STABLE),
    "stabilized-tps": ADHDPConfig(
        name="stabilized-tps", cost_scale=10.0, critic_loss="huber", tps=True, **_STABLE
    ),
    "stabilized": ADHDPConfig(name="stabilized", cost_scale=10.0, critic_loss="huber", **_STABLE),
    "remedy": ADHDPConfig(name="remedy", **_REMEDY),
    "remedy-random": ADHDPConfig(name="remedy-random", **_REMEDY_RANDOM),
}

#: What ``all`` trains (``landscape train --variant all``, ``landscape study``): the paper's four,
#: ``remedy`` and ``remedy-random``.
DEFAULT_VARIANTS: tuple[str, ...] = (
    "basic",
    "target",
    "stabilized-tps",
    "stabilized",
    "remedy",
    "remedy-random",
)
