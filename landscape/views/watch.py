"""The views of ``landscape watch``: live surfaces on the ``step`` timeline under the entities of the
offline ``--timeline`` analysis (:mod:`landscape.views.analysis`), the indices so far, the run's TD
and cost (or reward) per episode, and how far behind the newest checkpoint the surfaces run."""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.live import LiveSurface
from landscape.views.analysis import (
    INDEX_TITLES,
    TIMELINE,
    TIMELINE_NETWORKS,
    SurfaceScale,
    log_timeline_surface,
    surface_index_values,
    surface_width,
    timeline_views,
)

#: The watcher's own entities (under the run's root): its status, the run's curves, its lag.
WATCH = "watch"
#: The indices a live surface has (no Hessians while watching), in the views' order.
LIVE_INDICES = ("sharpness", "anisotropy", "basin", "loss_at_checkpoint")
#: (entity under ``WATCH``, view title) of the run's curves and of the lag.
CURVES = (
    ("td", "TD error per episode"),
    ("episode_total", "Episode total"),
    ("lag", "Surfaces behind the newest checkpoint"),
)


def _whole_run() -> rrb.TimeAxis:
    """A time axis over the whole run so far (the viewer's default follows the newest step)."""
    whole = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeAxis(view_range=whole)


def watch_blueprint(root: str, name: str) -> rrb.Blueprint:
    """One tab to watch the run at a glance — the current surfaces, the indices so far, TD and
    episode totals, the status — then the offline timeline's two tabs on the same entities."""
    surfaces = rrb.Horizontal(
        *(
            rrb.Spatial3DView(origin=f"{root}/{TIMELINE}/{network}", name=f"{title} (live)")
            for network, title in TIMELINE_NETWORKS
        ),
        rrb.TextDocumentView(origin=f"{root}/{WATCH}/status", name="Watch status"),
        column_shares=[2, 2, 1],
    )
    indices = rrb.Horizontal(
        *(
            rrb.TimeSeriesView(
                origin=f"{root}/{TIMELINE}/{network}/indices/{index}",
                name=f"{network}: {INDEX_TITLES[index]}",
                axis_x=_whole_run(),
            )
            for index in ("sharpness", "loss_at_checkpoint")
            for network, _ in TIMELINE_NETWORKS
        )
    )
    curves = rrb.Horizontal(
        *(
            rrb.TimeSeriesView(origin=f"{root}/{WATCH}/{key}", name=title, axis_x=_whole_run())
            for key, title in CURVES
        )
    )
    watch = rrb.Vertical(surfaces, indices, curves, row_shares=[3, 1, 1], name=f"{name}: Watch")
    return rrb.Blueprint(
        rrb.Tabs(watch, *timeline_views(root, name, LIVE_INDICES)),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


def log_live_surface(rec: rr.RecordingStream, path: str, live: LiveSurface) -> None:
    """A live surface at its checkpoint's ``step``: the surface on its own scale, the checkpoint's
    marker (labelled with its plane), the path of every checkpoint so far on the surface, the plane
    in words, and the indices as scalars."""
    from scipy.interpolate import RegularGridInterpolator

    land = live.landscape
    rec.set_time("step", sequence=live.step)
    scale = SurfaceScale.of(land.values, surface_width(land))
    coords = land.plane.coords
    mark = np.array([*coords[-1], scale.z(land.checkpoint_plane_values)[0]])
    log_timeline_surface(rec, path, land, scale, mark, f"step {live.step:,} · {live.plane_description}")
    low, high = [land.alphas[0], land.betas[0]], [land.alphas[-1], land.betas[-1]]
    inside = np.clip(coords, low, high)
    heights = RegularGridInterpolator((land.alphas, land.betas), np.nan_to_num(land.values))(inside)
    points = np.stack([inside[:, 0], inside[:, 1], scale.z(heights)], axis=1).astype(np.float32)
    rec.log(
        f"{path}/path",
        rr.LineStrips3D([points.copy()], colors=[[255, 80, 80]], radii=[0.004 * surface_width(land)]),
    )
    rec.log(f"{path}/plane", rr.TextDocument(live.plane_description))
    for key, value in surface_index_values(live.indices, land).items():
        rec.log(f"{path}/indices/{key}", rr.Scalars(value))


def log_live(rec: rr.RecordingStream, root: str, surfaces: list[LiveSurface]) -> None:
    for live in surfaces:
        log_live_surface(rec, f"{root}/{TIMELINE}/{live.network}", live)


def log_episode_curves(
    rec: rr.RecordingStream, root: str, episodes: dict[str, np.ndarray], total: str
) -> None:
    """The run's episodes (``step`` at each end, ``mean_abs_td``, ``mean_td`` and the ``total``
    field, e.g. ``total_cost``) as series on ``step``."""
    steps = [rr.TimeColumn("step", sequence=np.asarray(episodes["step"], np.int64))]
    for entity, field in (
        ("td/mean_abs", "mean_abs_td"),
        ("td/mean", "mean_td"),
        (f"episode_total/{total}", total),
    ):
        if field in episodes:
            values = np.asarray(episodes[field], np.float64).copy()
            rec.send_columns(
                f"{root}/{WATCH}/{entity}", indexes=steps, columns=rr.Scalars.columns(scalars=values)
            )


def log_lag(rec: rr.RecordingStream, root: str, step: int, checkpoints: int, seconds: float) -> None:
    """How far behind the newest recorded checkpoint the surfaces of checkpoint ``step`` were logged."""
    rec.set_time("step", sequence=step)
    rec.log(f"{root}/{WATCH}/lag/checkpoints", rr.Scalars(float(checkpoints)))
    rec.log(f"{root}/{WATCH}/lag/seconds", rr.Scalars(float(seconds)))


def log_status(rec: rr.RecordingStream, root: str, step: int, markdown: str) -> None:
    rec.set_time("step", sequence=step)
    rec.log(f"{root}/{WATCH}/status", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))
