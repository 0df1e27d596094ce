"""Shortened runs for smoke tests: environment variables cap how long anything trains and how fine
the landscapes are.

``LANDSCAPE_EPISODES=E`` caps the episodes of every ADHDP run (``landscape train``, ``study``,
``sweep``) at E; ``LANDSCAPE_STEPS=S`` caps their steps per episode at S, and the total steps of the
examples (``examples/td3_pendulum.py``) and of a Stable-Baselines3 run recorded by
:class:`agents.sb3.LandscapeCallback` at S; ``LANDSCAPE_GRID=G`` caps the landscapes' grid points
per axis at G (odd, ≥ 3) in ``analyze``, ``compare``, ``study`` and ``sweep``. The README's test runs
every command of the README with them set, so a broken command fails in minutes rather than hours.
Unset (the default), nothing is capped; the recorded config and the analysis files say what ran.
"""

from __future__ import annotations

import os

EPISODES_VAR = "LANDSCAPE_EPISODES"
STEPS_VAR = "LANDSCAPE_STEPS"
GRID_VAR = "LANDSCAPE_GRID"

__all__ = ["EPISODES_VAR", "GRID_VAR", "STEPS_VAR", "capped"]


def capped(value: int, var: str) -> int:
    """``value``, or the positive integer in the environment variable ``var`` if that is smaller.
    A value that is not a positive integer raises :class:`ValueError` naming the variable."""
    raw = os.environ.get(var, "").strip()
    if not raw:
        return value
    try:
        cap = int(raw)
    except ValueError:
        cap = 0
    if cap < 1:
        raise ValueError(f"{var}={raw!r}: expected a positive integer (or leave it unset)")
    return min(value, cap)
