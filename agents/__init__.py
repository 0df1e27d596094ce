"""ADHDP agents: the paper's learner and its four variants (torch)."""

from agents.config import VARIANTS, ADHDPConfig

__all__ = ["VARIANTS", "ADHDPConfig"]
