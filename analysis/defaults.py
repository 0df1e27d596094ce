"""The analyzers' defaults and the one rule for grid sizes: what the command line needs before any
analysis runs (no torch, no numba here, so that ``landscape --help`` starts at once)."""

from __future__ import annotations

import numpy as np

from analysis.errors import AnalysisError

#: Grid points per axis by default.
DEFAULT_RESOLUTION = 51
#: The grid spans the projected trajectory times (1 + margin) by default.
DEFAULT_MARGIN = 0.25
#: Recorded (state, action, TD target) samples of the critic landscapes by default.
DEFAULT_SAMPLES = 2048
#: Recorded probe states of the actor landscapes by default.
DEFAULT_PROBES = 512
#: The smallest grid: the origin and one point either side.
MIN_RESOLUTION = 3

#: The devices grids can be evaluated on.
DEVICES = ("cpu", "cuda")
#: Points of t of an interpolation by default.
DEFAULT_POINTS = 31
#: How the shared plane of ``landscape compare`` is chosen.
COMPARE_DIRECTIONS: tuple[str, ...] = ("pca", "hessian")


def check_resolution(resolution: int | tuple[int, int]) -> tuple[int, int]:
    """The one rule for grid sizes: odd and >= 3 per axis, so the origin is a grid point. Returns
    the (alpha, beta) sizes; raises :class:`AnalysisError` otherwise."""
    sizes = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
    if len(sizes) != 2:
        raise AnalysisError(f"a grid has two axes, got resolution {resolution!r}")
    for r in sizes:
        if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or r < MIN_RESOLUTION or r % 2 == 0:
            raise AnalysisError(
                f"grid size must be odd and >= {MIN_RESOLUTION} so the origin is a grid point, got {r}"
            )
    return int(sizes[0]), int(sizes[1])
