"""Agents: the paper's ADHDP learner, its four variants and our remedy (torch), and the ways in for other
people's actor-critic agents - :class:`ActorCriticRecorder` for your own training loop, and
``agents.sb3.LandscapeCallback`` for Stable-Baselines3 (optional extra ``rl-landscape[sb3]``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from telemetry.lazy import lazy_names

#: Each public name and the module that defines it: imported when first used, so that importing
#: the package (or one light module of it) does not load torch.
_PUBLIC = {
    "ADHDPConfig": "agents.config",
    "ActorCriticRecorder": "agents.recorder",
    "RecorderInputError": "agents.recorder",
    "VARIANTS": "agents.config",
}

__all__ = [
    "VARIANTS",
    "ADHDPConfig",
    "ActorCriticRecorder",
    "RecorderInputError",
]


__getattr__, __dir__ = lazy_names(__name__, _PUBLIC)

if TYPE_CHECKING:
    from agents.config import VARIANTS, ADHDPConfig
    from agents.recorder import ActorCriticRecorder, RecorderInputError
