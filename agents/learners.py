"""The learners behind one protocol, and the registry that picks one for a configuration.

The training loop (:mod:`agents.train`) and the application see a learner only through these two
protocols; each learner's own module (:mod:`agents.stacked` for ADHDP's MLP critic,
:mod:`agents.quadratic` for the quadratic critic) defines its :class:`LearnerKind`, registered here by
``ADHDPConfig.critic_form`` and imported when first asked for.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Protocol

import numpy as np

from agents.config import ADHDPConfig

__all__ = ["KINDS", "Learner", "LearnerKind", "learner_kind"]


class Learner(Protocol):
    """K agents trained in one lockstep, row k the same agent in every array."""

    def act(self, states: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Torques (K, 3) to apply at ``states`` (K, 7) at global step ``step``, and the noise added."""

    def update(self, states, actions, costs, next_states, terminals, step: int) -> dict[str, np.ndarray]:
        """One update of every agent on its transition; the per-agent TD error, TD target, critic
        value, scaled cost and whether the actor stepped, as (K,) arrays."""

    def vectors(self, agent: int) -> dict[str, np.ndarray]:
        """Agent ``agent``'s recorded weight vectors (float32), by network name."""

    def actor_vector(self, agent: int) -> np.ndarray:
        """Agent ``agent``'s actor weights, as the greedy evaluation runs them."""

    def finite(self) -> np.ndarray:
        """(K,) bool: the agent's weights and optimiser state are all finite."""

    def select(self, rows: Sequence[int]) -> Learner:
        """The agents ``rows`` only, each as it is."""


class LearnerKind(Protocol):
    """One learner: how it trains (its lockstep), and what its recordings say of its critic."""

    #: In the report's words, e.g. "an MLP critic trained online".
    description: str

    def key(self, config: ADHDPConfig) -> tuple:
        """Configurations with equal keys train in one lockstep of this learner; it holds the torque
        limit, which the lockstep's spacecraft share."""

    def make(self, configs: Sequence[ADHDPConfig], seeds: Sequence[int]) -> Learner:
        """The lockstep of these agents, each with its own seed's initial weights and noise."""

    def critic_training_loss(self, config: ADHDPConfig) -> dict:
        """What the critic is trained to minimise, as recorded in its layout."""

    def critic_layout(self, config: ADHDPConfig, name: str) -> tuple[dict, dict[str, bytes]]:
        """The layout of critic ``name`` ("critic", "target_critic") and the attachments it names."""


#: ``ADHDPConfig.critic_form`` → "module:attribute" of its learner kind.
KINDS: dict[str, str] = {
    "q": "agents.stacked:ADHDP",
    "quadratic": "agents.quadratic:QUADRATIC",
}


def learner_kind(config: ADHDPConfig) -> LearnerKind:
    """The learner that trains ``config``."""
    module, name = KINDS[config.critic_form].split(":")
    return getattr(importlib.import_module(module), name)
