"""Agents: the paper's ADHDP learner, its four variants and our remedy (torch), and the ways in for other
people's actor-critic agents - :class:`ActorCriticRecorder` for your own training loop, and
``agents.sb3.LandscapeCallback`` for Stable-Baselines3 (optional extra ``rl-landscape[sb3]``)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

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


def __getattr__(name: str):
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
    else:
        try:
            value = importlib.import_module(f"{__name__}.{name}")  # a submodule, e.g. analysis.trajectories
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


if TYPE_CHECKING:
    from agents.config import VARIANTS, ADHDPConfig
    from agents.recorder import ActorCriticRecorder, RecorderInputError
