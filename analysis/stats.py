"""Rank statistics the reports need, without importing ``scipy.stats`` (a second of start-up)."""

from __future__ import annotations

import numpy as np
from scipy.special import betainc


def average_ranks(x) -> np.ndarray:
    """Ranks 1..n of ``x``, tied values sharing the mean of their ranks."""
    x = np.asarray(x, dtype=np.float64)
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="mergesort")] = np.arange(1, len(x) + 1)
    _, tie, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(tie, weights=ranks) / counts)[tie]


def spearman(x, y) -> tuple[float, float]:
    """Spearman's ρ of two equally long samples (Pearson's r of their average ranks) and its two-sided
    p-value from Student's t with n − 2 degrees of freedom, t = ρ √((n − 2) / (1 − ρ²)): what
    ``scipy.stats.spearmanr`` returns by default. NaN for a constant sample or fewer than 3 pairs."""
    a, b = average_ranks(x), average_ranks(y)
    if len(a) != len(b):
        raise ValueError(f"spearman needs samples of one length, got {len(a)} and {len(b)}")
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan"), float("nan")
    rho = float(np.clip(np.corrcoef(a, b)[0, 1], -1.0, 1.0))
    dof = len(a) - 2
    if abs(rho) == 1.0:
        return rho, 0.0
    t2 = rho * rho * dof / (1.0 - rho * rho)
    return rho, float(betainc(0.5 * dof, 0.5, dof / (dof + t2)))
