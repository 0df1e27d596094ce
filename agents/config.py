"""ADHDP hyperparameters: one frozen dataclass, and the paper's four variants (Table 2).

Where the paper is silent or contradicts itself, the choice is documented on the field.
"""

from __future__ import annotations

import dataclasses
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
    #: L2 regularisation λ of the actor: the actor loss adds ½ λ ‖w_a‖².
    actor_l2: float = 0.0
    #: Actuator limit (N·m); the actor's tanh output is scaled to it and actions clipped to it.
    max_torque: float = 0.5

    def exploration_sigma(self, step: int) -> float:
        """σ of the exploration noise at global step ``step`` (linear decay, then constant)."""
        frac = min(1.0, step / self.exploration_decay_steps) if self.exploration_decay_steps > 0 else 1.0
        return self.exploration_sigma_start + frac * (
            self.exploration_sigma_end - self.exploration_sigma_start
        )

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
        if not 0 < self.tau <= 1:
            raise ValueError("tau must be in (0, 1]")
        if self.actor_every < 1 or self.actor_freeze_steps < 0 or self.hidden < 1:
            raise ValueError("actor_every and hidden must be >= 1, actor_freeze_steps >= 0")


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
}
