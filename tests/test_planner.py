"""landscape.planner: trials into lockstep groups, for the study and the sweep."""

from __future__ import annotations

import pytest

from agents.config import VARIANTS
from landscape.planner import group_size, lockstep_groups, lockstep_key
from landscape.study import study_groups


def _spread(variants: int, seeds: int) -> list[int]:
    return [i + j for i in range(variants) for j in range(seeds)]


def test_groups_by_workers_hold_every_trial_once_and_spread_each_variants_seeds():
    groups = lockstep_groups([None] * 40, workers=2, spread=_spread(5, 8))
    assert sorted(i for g in groups for i in g) == list(range(40))
    for i in range(5):  # variant i's 8 seeds: 4 in each group
        assert [sum(i * 8 <= r < (i + 1) * 8 for r in g) for g in groups] == [4, 4]
    assert lockstep_groups([None] * 5, workers=2, spread=_spread(5, 1)) == [[0, 2, 4], [1, 3]]
    assert lockstep_groups([None] * 2, workers=8, spread=_spread(2, 1)) == [[0], [1]]  # never empty
    assert lockstep_groups([None] * 6, workers=1, spread=_spread(3, 2)) == [list(range(6))]


def test_each_learner_gets_groups_of_its_own_and_the_spare_workers_go_to_the_most_runs():
    keys = ["adhdp"] * 4 + ["quadratic"]
    assert lockstep_groups(keys, workers=2, spread=_spread(5, 1)) == [[0, 1, 2, 3], [4]]
    keys = ["adhdp"] * 32 + ["quadratic"] * 8
    groups = lockstep_groups(keys, workers=4, spread=_spread(5, 8))  # 32 ADHDP runs: 2 spare workers
    assert [len(g) for g in groups] == [11, 11, 10, 8]
    assert sorted(i for g in groups for i in g) == list(range(40))
    assert groups[-1] == list(range(32, 40))


def test_groups_by_size_split_each_key_evenly_in_order():
    keys = ["a"] * 5 + ["b"] * 5
    assert lockstep_groups(keys, size=4) == [[0, 1], [2, 3, 4], [5, 6], [7, 8, 9]]
    assert lockstep_groups(["a", "b", "a"], size=8) == [[0, 2], [1]]
    assert [group_size(n, 2, 4) for n in (1, 3, 4, 8, 9, 20)] == [1, 2, 2, 4, 3, 4]
    with pytest.raises(ValueError):
        lockstep_groups(keys, size=4, workers=2)


def test_the_lockstep_key_separates_learners_network_sizes_and_torque_limits():
    keys = {v: lockstep_key(c) for v, c in VARIANTS.items()}
    assert len({keys[v] for v in ("basic", "target", "stabilized-tps", "stabilized")}) == 1
    assert keys["remedy"] != keys["basic"]
    assert lockstep_key(VARIANTS["basic"].replace(hidden=32)) != keys["basic"]
    assert lockstep_key(VARIANTS["basic"].replace(max_torque=0.3)) != keys["basic"]


def test_the_study_trains_every_learner_in_one_process_when_workers_are_fewer_than_learners():
    variants = ["basic", "target", "stabilized-tps", "stabilized", "remedy"]
    assert study_groups(variants, [0], 1) == [[0, 1, 2, 3, 4]]
    assert study_groups(variants, [0], 2) == [[0, 1, 2, 3], [4]]
