"""Agents: the paper's ADHDP learner, its four variants and our remedy (torch), and the ways in for other
people's actor-critic agents - :class:`ActorCriticRecorder` for your own training loop, and
``agents.sb3.LandscapeCallback`` for Stable-Baselines3 (optional extra ``rl-landscape[sb3]``)."""

from agents.config import VARIANTS, ADHDPConfig
from agents.recorder import ActorCriticRecorder, RecorderInputError

__all__ = ["VARIANTS", "ADHDPConfig", "ActorCriticRecorder", "RecorderInputError"]
