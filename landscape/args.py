"""Command-line helpers every ``landscape`` subcommand shares (standard library only).

Each package keeps its own subcommand (``dynamics/cli.py``, ``agents/cli.py``, ...); they all take
their argument types and their one usage error from here, so the rules are written once.
"""

from __future__ import annotations

import argparse

__all__ = ["UsageError", "parse_seeds", "positive_int"]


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
