"""Trials into lockstep groups: the one planner of ``landscape study`` and ``landscape sweep``.

A trial is a (configuration, seed); trials whose configurations have the same :func:`lockstep_key`
can train in one lockstep (one call of :func:`agents.train.train_agents`, one learner). The study
and the sweep then hand the groups to an executor (a local process pool, Ray) and keep their own
manifest; what is planned here is which trials train together.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence

from agents.config import ADHDPConfig
from agents.learners import learner_kind

__all__ = [
    "CHECKPOINTS_PER_RUN",
    "MAX_WEIGHTS_EVERY",
    "checkpoint_stride",
    "group_size",
    "lockstep_groups",
    "lockstep_key",
]

#: Strided weight checkpoints a run records by default (besides one at every episode end), at most
#: :data:`MAX_WEIGHTS_EVERY` steps apart: a paper-length run (100 × 5000 steps) keeps one every 500.
CHECKPOINTS_PER_RUN, MAX_WEIGHTS_EVERY = 250, 500


def checkpoint_stride(episodes: int, steps: int) -> int:
    """The default weight-vector stride of a run of ``episodes`` × ``steps`` (study and sweep)."""
    return max(1, min(MAX_WEIGHTS_EVERY, episodes * steps // CHECKPOINTS_PER_RUN))


def lockstep_key(config: ADHDPConfig) -> tuple:
    """Trials with equal keys can share a lockstep: the learner's own key
    (:meth:`agents.learners.LearnerKind.key`), which holds the torque limit (one simulator)."""
    return learner_kind(config).key(config)


def group_size(trials: int, slots: int, most: int) -> int:
    """How many trials one group holds: at most ``most``, and as many groups as fill every one of
    ``slots`` workers in every round (a multiple of ``slots``), so that no worker idles while another
    trains: on 2 workers, 8 trials are 2 groups of 4, and 20 are 4 groups of 5 (not 8 + 8 + 4)."""
    slots = max(slots, 1)
    groups = slots * math.ceil(trials / (slots * most))
    return max(1, math.ceil(trials / max(groups, 1)))


def lockstep_groups(
    keys: Sequence[Hashable],
    *,
    size: int | None = None,
    workers: int | None = None,
    spread: Sequence[int] | None = None,
) -> list[list[int]]:
    """The trials' indices (``keys[i]``: trial i's :func:`lockstep_key`) in lockstep groups, each
    group one key's trials; never two keys in one group.

    ``size``: each key's trials in as few groups of at most ``size`` as can be, split as evenly as
    can be and in order (5 at size 4: 2 + 3, not 4 + 1). ``workers``: at most that many groups in
    all, at least one a key; the spare ones go, one at a time, to the key with the most trials per
    group (with fewer workers than keys: one group a key). ``spread`` (with ``workers``; one number a
    trial): trial i goes to its key's group ``spread[i] mod groups`` (the study spreads variant i,
    seed j by i + j, so each group mixes variants and seeds and the long runs spread evenly); without
    it, the even split in order."""
    if (size is None) == (workers is None):
        raise ValueError("give one of size and workers")
    by_key: dict[Hashable, list[int]] = {}
    for i, key in enumerate(keys):
        by_key.setdefault(key, []).append(i)
    if size is not None:
        counts = {k: math.ceil(len(members) / size) for k, members in by_key.items()}
    else:
        counts = dict.fromkeys(by_key, 1)
        for _ in range(max(0, min(workers, len(keys)) - len(by_key))):
            busiest = max(by_key, key=lambda k: len(by_key[k]) / counts[k])
            counts[busiest] += 1
    groups = []
    for key, members in by_key.items():
        n = counts[key]
        if spread is None:
            groups += [members[g * len(members) // n : (g + 1) * len(members) // n] for g in range(n)]
        else:
            own: list[list[int]] = [[] for _ in range(n)]
            for i in members:
                own[spread[i] % n].append(i)
            groups += [g for g in own if g]
    return groups
