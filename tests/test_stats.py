"""analysis.stats against scipy.stats, the reference it stands in for."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from analysis.stats import average_ranks, spearman


def test_average_ranks_are_scipys_rankdata_with_ties():
    x = np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0, 5.0, 3.0, 5.0])
    np.testing.assert_array_equal(average_ranks(x), stats.rankdata(x))


@pytest.mark.parametrize("n", [4, 7, 30, 200])
def test_spearman_is_scipys_rho_and_p_value(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        x = rng.normal(size=n)
        y = 0.4 * x + rng.normal(size=n)
        y[: n // 4] = np.round(y[: n // 4])  # some ties
        expected = stats.spearmanr(x, y)
        rho, p = spearman(x, y)
        assert rho == pytest.approx(expected.statistic, abs=1e-12)
        assert p == pytest.approx(expected.pvalue, rel=1e-9, abs=1e-15)


def test_spearman_of_perfect_constant_and_short_samples():
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == (1.0, 0.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == (-1.0, 0.0)
    assert all(np.isnan(spearman([1, 2, 3], [5, 5, 5])))
    assert all(np.isnan(spearman([1, 2], [3, 4])))
    with pytest.raises(ValueError, match="one length"):
        spearman([1, 2, 3], [1, 2])
