"""Command-line helpers every ``landscape`` subcommand shares (standard library only): argument
types, the one usage error and the training length the environment may cap, written once."""

from __future__ import annotations

import argparse
import os
import sys

from agents.budget import EPISODES_VAR, GRID_VAR, STEPS_VAR, capped

__all__ = ["UsageError", "grid_resolution", "parse_seeds", "positive_int", "training_length"]


class UsageError(ValueError):
    """Bad command-line input: printed as one line, exit status 2."""


def parse_seeds(text: str) -> list[int]:
    """``"3"``, ``"0-7"`` or ``"0,2,5"`` → a list of distinct non-negative seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = part.split("-", 1)
                lo_i, hi_i = int(lo), int(hi)
                if hi_i < lo_i:
                    raise ValueError
                seeds.extend(range(lo_i, hi_i + 1))
            else:
                seeds.append(int(part))
        except ValueError:
            raise UsageError(f"bad seed list {text!r}: use e.g. 0, 0-7 or 0,2,5") from None
    if any(s < 0 for s in seeds):
        raise UsageError(f"seeds must be non-negative, got {text!r}")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"seed list {text!r} repeats a seed")
    return seeds


def positive_int(text: str) -> int:
    """argparse type: a positive integer, with a one-line error otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _capped(value: int, var: str) -> int:
    """:func:`agents.budget.capped`, a bad value as the one usage error."""
    try:
        return capped(value, var)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def training_length(episodes: int, steps: int) -> tuple[int, int]:
    """``(episodes, steps per episode)`` as capped by ``LANDSCAPE_EPISODES`` / ``LANDSCAPE_STEPS``
    (:mod:`agents.budget`), saying so on stderr when a cap shortens them."""
    short = _capped(episodes, EPISODES_VAR), _capped(steps, STEPS_VAR)
    if short != (episodes, steps):
        print(
            f"note: {EPISODES_VAR}/{STEPS_VAR} cap the runs at {short[0]} episodes × {short[1]} steps "
            f"(asked: {episodes} × {steps})",
            file=sys.stderr,
        )
    return short


def grid_resolution(resolution: int) -> int:
    """Grid points per axis as capped by ``LANDSCAPE_GRID`` (:mod:`agents.budget`; odd, at least 3)."""
    short = _capped(resolution, GRID_VAR)
    if short != resolution:
        short = max(3, short - (1 - short % 2))  # odd
        print(
            f"note: {GRID_VAR} caps the grids at {short} points per axis (asked: {resolution})",
            file=sys.stderr,
        )
    return short


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS has one, e.g. under taskset)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity else os.cpu_count() or 1


def add_watch_option(p: argparse.ArgumentParser, then: str) -> None:
    p.add_argument(
        "--watch",
        action="store_true",
        help="watch the first run as it trains (`landscape watch`, a separate process at the lowest "
        f"priority; log beside it, RUN.watch.log): live landscapes in RUN.watch.rrd, {then}",
    )
