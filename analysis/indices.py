"""Quantitative indices of a loss surface around its origin (sharpness, curvature, basin).

Sharpness is Keskar et al.'s ε-sharpness restricted to the plane: the largest rise of the loss within
a box around the origin whose size is a fixed fraction of the grid's span, relative to 1 + |L(0)|.
The box is a property of the plane, not of the grid, so the index must not depend on the resolution:
it is read off a cubic interpolating spline of the grid values (scipy ``RectBivariateSpline``, s = 0;
quadratic on a 3-point grid), sampled at :data:`SHARPNESS_SAMPLES` × :data:`SHARPNESS_SAMPLES` points
of the box. On a smooth surface the grid then only adds the spline's discretisation error
(O(h⁴) for spacing h), where taking the grid points inside the box gave 0 whenever the box held
only the centre (resolution < 21).
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import RectBivariateSpline

from analysis.grids import Landscape

#: Half-size of the sharpness box, as a fraction of each axis' half-span.
SHARPNESS_RADIUS = 0.1
#: Points per axis at which the spline is sampled in the sharpness box (odd: the origin is one).
SHARPNESS_SAMPLES = 41
#: Grid points the spline takes beyond the box on each side, so its pieces there see data both ways.
_SPLINE_REACH = 2
_SPLINE_DEGREE = 3
#: Share of the loss range above the minimum that counts as the basin.
BASIN_LEVEL = 0.1
#: A second difference within this many float32 roundings of the values is rounding, not curvature
#: (grids are evaluated in float32): that direction is flat.
FLAT_ULPS = 16
_FLAT_RELATIVE = FLAT_ULPS * float(np.finfo(np.float32).eps)


def _window(axis: np.ndarray, half: float) -> np.ndarray:
    """Indices of the grid points within ``half`` of 0, extended by :data:`_SPLINE_REACH` points."""
    inside = np.flatnonzero(np.abs(axis) <= half)
    return np.arange(max(inside[0] - _SPLINE_REACH, 0), min(inside[-1] + _SPLINE_REACH, len(axis) - 1) + 1)


def sharpness(
    alphas: np.ndarray, betas: np.ndarray, values: np.ndarray, radius: float = SHARPNESS_RADIUS
) -> float:
    """(max of L over |α| ≤ radius·α_max, |β| ≤ radius·β_max − L(0)) / (1 + |L(0)|), L the
    interpolating spline of the grid (see the module docstring). NaN if the grid is not finite
    around the box."""
    ia, ib = len(alphas) // 2, len(betas) // 2
    centre = values[ia, ib]
    ra, rb = radius * alphas[-1], radius * betas[-1]
    wa, wb = _window(alphas, ra), _window(betas, rb)
    local = values[np.ix_(wa, wb)]
    if not np.isfinite(local).all():
        return float("nan")
    spline = RectBivariateSpline(
        alphas[wa],
        betas[wb],
        local,
        kx=min(_SPLINE_DEGREE, len(wa) - 1),
        ky=min(_SPLINE_DEGREE, len(wb) - 1),
        s=0,
    )
    box = spline(np.linspace(-ra, ra, SHARPNESS_SAMPLES), np.linspace(-rb, rb, SHARPNESS_SAMPLES))
    return float((max(box.max(), centre) - centre) / (1 + abs(centre)))


def _flat(second_difference: float, values: np.ndarray) -> bool:
    return bool(abs(second_difference) <= _FLAT_RELATIVE * np.max(np.abs(values)))


def landscape_indices(
    land: Landscape, *, radius: float = SHARPNESS_RADIUS, basin_level: float = BASIN_LEVEL
) -> dict[str, float | int | str | None]:
    """Quantitative indices of a surface around its origin.

    * ``sharpness``: :func:`sharpness` within ``radius`` × the half-span of the origin.
    * ``curvature_alpha``/``_beta``: central second differences of L at the origin along each axis
      (per squared weight unit). A direction is flat when its second difference is within
      :data:`FLAT_ULPS` float32 roundings of the values; ``flat_direction`` is then 1 (α), 2 (β) or
      "both" (else None), and ``anisotropy`` — the ratio of the curvatures, larger over smaller by
      magnitude — is None, as a ratio to a flat direction has no value.
    * ``basin_fraction``: share of the grid with L ≤ L_min + ``basin_level`` (L_max − L_min);
      ``basin_area``: the same in squared weight units.
    """
    a, b, v = land.alphas, land.betas, land.values
    ia, ib = len(a) // 2, len(b) // 2
    centre = v[ia, ib]
    ha, hb = a[ia + 1] - a[ia], b[ib + 1] - b[ib]
    along_a, along_b = v[ia - 1 : ia + 2, ib], v[ia, ib - 1 : ib + 2]
    da, db = along_a[0] - 2 * centre + along_a[2], along_b[0] - 2 * centre + along_b[2]
    flat = [k for k, (d, line) in enumerate(((da, along_a), (db, along_b)), start=1) if _flat(d, line)]
    ca, cb = da / ha**2, db / hb**2
    small, large = sorted([abs(ca), abs(cb)])
    lo, hi = np.nanmin(v), np.nanmax(v)
    basin = land.finite & (v <= lo + basin_level * (hi - lo))
    cell = (a[-1] - a[0]) * (b[-1] - b[0]) / ((len(a) - 1) * (len(b) - 1))
    return {
        "loss_at_origin": float(centre),
        "min": float(lo),
        "max": float(hi),
        "sharpness": sharpness(a, b, v, radius),
        "curvature_alpha": float(ca),
        "curvature_beta": float(cb),
        "anisotropy": None if flat else float(large / small) if np.isfinite([ca, cb]).all() else np.nan,
        "flat_direction": None if not flat else (flat[0] if len(flat) == 1 else "both"),
        "basin_fraction": float(basin.mean()),
        "basin_area": float(basin.sum() * cell),
        "nonfinite_fraction": float(1 - land.finite.mean()),
    }
