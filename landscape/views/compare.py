"""``landscape compare``'s Rerun views: one tab per network, each run's surface with every trajectory.

Its interpolation curves are Rerun's stock time series (on their own ``t_percent`` timeline, which
the whole recording opens on), not plots of :mod:`landscape.views.plots`: they need no log axis,
band or bars, and a stock view adds hovering and a legend of its own."""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.compare import Comparison, NetworkComparison
from analysis.interpolation import (
    NETWORKS,
    Interpolation,
)
from landscape.views.analysis import (
    SURFACE_ASPECT,
    TIMELINE_NETWORKS,
    SurfaceScale,
    surface_mesh,
)

#: Each network's surface, in words (tab titles and report headings).
TITLES = dict(TIMELINE_NETWORKS)
#: Runs' colours (trajectories, curves): saturated hues that stand out on viridis and a dark viewer.
_RUN_COLOURS = np.array(
    [[255, 64, 64], [255, 255, 255], [255, 150, 0], [255, 0, 220], [0, 220, 255], [150, 255, 120]],
    dtype=np.uint8,
)
#: Colours of the curves between two runs: bright, unlike the runs' (and visible on a dark plot).
_PAIR_COLOURS = np.array(
    [[255, 220, 0], [0, 220, 255], [150, 255, 120], [255, 120, 180], [180, 160, 255], [255, 180, 90]],
    dtype=np.uint8,
)
#: Line and final-point radii, as fractions of the grid width.
_LINE_RADIUS = 0.005
_FINAL_RADIUS = 0.015
#: Trajectories are drawn this fraction of the grid width above their surface, so the mesh does not
#: hide them where it bends between grid points.
_LIFT = 0.01
#: The camera of every surface view, in grid widths from the grid's centre: from the front left and
#: above, far enough to hold the whole width, so that the trajectories on it are seen, not its side.
_EYE = (-0.25, -0.85, 0.65)
#: More runs than this are laid out in a grid of views rather than a row.
_ROW_OF_VIEWS = 3


# --- Rerun ----------------------------------------------------------------------------------------------


def entity_keys(labels: Sequence[str]) -> list[str]:
    """Entity-path names of the runs: their labels with anything but letters, digits, ``-`` and ``_``
    replaced, numbered where that makes two alike."""
    keys = [re.sub(r"[^A-Za-z0-9_-]+", "_", label).strip("_") or "run" for label in labels]
    return keys if len(set(keys)) == len(keys) else [f"{k}_{i + 1}" for i, k in enumerate(keys)]


def run_colour(run: int) -> list[int]:
    return _RUN_COLOURS[run % len(_RUN_COLOURS)].tolist()


def grid_width(net: NetworkComparison) -> float:
    """The larger side of the grid (weight units): sizes and heights scale with it."""
    return float(max(np.ptp(net.alphas), np.ptp(net.betas)))


def log_surface(
    rec: rr.RecordingStream, path: str, values: np.ndarray, alphas: np.ndarray, betas: np.ndarray
) -> SurfaceScale:
    """A surface ``values[i, j]`` at (``alphas[i]``, ``betas[j]``) as a viridis mesh (grey where not
    finite); returns its height scale."""
    scale = SurfaceScale.of(values, float(max(np.ptp(alphas), np.ptp(betas))))
    rec.log(f"{path}/surface", surface_mesh(alphas, betas, values, scale), static=True)
    return scale


def log_trajectory(
    rec: rr.RecordingStream, path: str, points: np.ndarray, label: str, colour: list[int], width: float
) -> None:
    """A run's projected trajectory on a surface, labelled, and its final checkpoint as a dot."""
    points = np.array(points, dtype=np.float32)  # a fresh copy: Rerun does not copy numpy buffers
    rec.log(
        path,
        rr.LineStrips3D([points], colors=[colour], radii=[_LINE_RADIUS * width], labels=[label]),
        static=True,
    )
    rec.log(
        f"{path}/final",
        rr.Points3D(points[-1:].copy(), colors=[colour], radii=[_FINAL_RADIUS * width]),
        static=True,
    )


#: The timeline of the interpolation curves: t in percent from w_a (0) to w_b (100).
T_TIMELINE = "t_percent"


def log_curve(rec: rr.RecordingStream, path: str, line: Interpolation, name: str, colour: list[int]) -> None:
    """L(t) as one series on the :data:`T_TIMELINE` timeline."""
    rec.log(path, rr.SeriesLines(names=[name], colors=[colour]), static=True)
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn(T_TIMELINE, sequence=np.round(100 * line.t).astype(np.int64))],
        columns=rr.Scalars.columns(scalars=np.array(line.values, dtype=np.float64)),
    )


def log_network(rec: rr.RecordingStream, c: Comparison, net: NetworkComparison) -> None:
    """Every run's surface with every run's trajectory on it, and the interpolation curves."""
    keys, coords = entity_keys(c.labels), net.plane.coords
    width = grid_width(net)
    for r, surface in enumerate(net.surfaces):
        root = f"{net.network}/{keys[r]}"
        scale = log_surface(rec, root, surface.values, net.alphas, net.betas)
        for q in range(len(c.labels)):
            rows = net.rows(q)
            z = scale.z(surface.plane_values[rows]) + _LIFT * width
            points = np.column_stack([coords[rows, 0], coords[rows, 1], z])
            log_trajectory(rec, f"{root}/runs/{keys[q]}", points, c.labels[q], run_colour(q), width)
    for k, (a, b, line) in enumerate(net.between):
        name = f"{c.labels[a]} → {c.labels[b]}"
        colour = _PAIR_COLOURS[k % len(_PAIR_COLOURS)].tolist()
        log_curve(rec, f"interpolation/{net.network}/between/{keys[a]}__{keys[b]}", line, name, colour)
    for r, line in enumerate(net.within):
        name = f"{c.labels[r]}: first → last"
        log_curve(rec, f"interpolation/{net.network}/within/{keys[r]}", line, name, run_colour(r))


def compare_blueprint(c: Comparison) -> rrb.Blueprint:
    """The one layout of a comparison: per network a tab with every run's surface (a row, or a grid
    for many runs) above the interpolation curves; then the report."""
    keys, tabs = entity_keys(c.labels), []
    for network in NETWORKS:
        width = grid_width(c.networks[network])
        eye = rrb.EyeControls3D(
            position=[k * width for k in _EYE],
            look_target=[0.0, 0.0, 0.25 * SURFACE_ASPECT * width],
            eye_up=[0.0, 0.0, 1.0],
        )
        views = [
            rrb.Spatial3DView(
                origin=f"{network}/{key}", name=f"{TITLES[network]}: {label}'s data", eye_controls=eye
            )
            for key, label in zip(keys, c.labels)
        ]
        surfaces = rrb.Horizontal(*views) if len(views) <= _ROW_OF_VIEWS else rrb.Grid(*views)
        curves = rrb.Horizontal(
            rrb.TimeSeriesView(
                origin=f"interpolation/{network}/between",
                name=f"{TITLES[network]} between final weights (t in %, both runs' data)",
            ),
            rrb.TimeSeriesView(
                origin=f"interpolation/{network}/within",
                name=f"{TITLES[network]} within each run, first → last checkpoint (t in %)",
            ),
        )
        tabs.append(rrb.Vertical(surfaces, curves, row_shares=[2, 1], name=TITLES[network]))
    tabs.append(rrb.TextDocumentView(origin="report", name="Report"))
    return rrb.Blueprint(
        rrb.Tabs(*tabs), rrb.TimePanel(timeline=T_TIMELINE, state="collapsed"), collapse_panels=True
    )
