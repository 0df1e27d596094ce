"""Log analysis results into Rerun: surfaces, trajectories, plots, a report, and the run's views.

Small ``log_*`` functions and :func:`log_run` for a whole run; the views of one run are defined
once, in :func:`run_rows`, with the paper's figure captions as titles, and composed into tabs by
:func:`run_views` / :func:`blueprint` (the study composes the same rows into one column per
variant). All arrays handed to Rerun are fresh copies (Rerun does not copy numpy buffers).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.grids import Landscape
from analysis.trajectories import ActorTDTrajectory, StateTD

if TYPE_CHECKING:  # analysis.run imports this module
    from analysis.run import RunAnalysis

# --- entities and titles of one run (under its root) -------------------------------------------------

#: Surface key (as in :meth:`analysis.run.RunAnalysis.surfaces`) → (entity, view title).
SURFACES = {
    "critic": ("critic_landscape", "Critic match loss landscape"),
    "actor": ("actor_landscape", "Actor loss landscape"),
    "critic_trained": ("critic_trained_landscape", "Critic training loss landscape"),
    "actor_trained": ("actor_trained_landscape", "Actor training loss landscape"),
}
#: The surfaces of the paper, and those ``--trained-loss`` adds.
PAPER_SURFACES = ("critic", "actor")
TRAINED_SURFACES = ("critic_trained", "actor_trained")
#: The last episode's traces: (key of :func:`analysis.last_episode_traces`, view title, series names).
LAST_EPISODE = "last_episode"
TRACES = (
    ("quaternion", "Quaternions", ["q0", "q1", "q2", "q3"]),
    ("angular_velocity", "Angular velocity", ["w1", "w2", "w3"]),
    ("torque", "Control torque", ["M1", "M2", "M3"]),
)
#: The TD views: entity and title of each.
TD_BY_EPISODE = ("td_by_episode", "TD by episode")
ACTOR_TD = ("time_td_actor_pc1", "Actor weight with time and TD")
STATE_TD = ("state_td", "State with TD")
#: The report's entity.
REPORT = "report"

# --- colours and sizes -------------------------------------------------------------------------------

# viridis at 9 anchors (matplotlib's values), interpolated linearly
_VIRIDIS = np.array(
    [
        [68, 1, 84],
        [71, 44, 122],
        [59, 81, 139],
        [44, 113, 142],
        [33, 144, 141],
        [39, 173, 129],
        [92, 200, 99],
        [170, 220, 50],
        [253, 231, 37],
    ],
    dtype=np.float64,
)
_NAN_GREY = 128
_TRAJECTORY_RED = [255, 80, 80]
_TD_BLUE = [80, 160, 255]
_FAINT = 90  # alpha of secondary lines
#: Surface height as a fraction of its width (weights and losses differ in units).
_SURFACE_ASPECT = 0.5
#: Line and point radii as fractions of the surface width (or of the unit cube / data spread).
_LINE_RADIUS = 0.004
_CHECKPOINT_RADIUS = 0.01
_TD_CHECKPOINT_RADIUS = 0.008
_STATE_TD_RADIUS = 0.002
#: Height of the static TD-by-episode plot per episode (in episode units, so the plot is 2:1).
_TD_PLOT_HEIGHT_PER_EPISODE = 0.5
#: Heights go logarithmic when the finite values span more than this (ratio, or magnitude if signed).
LOG_SPAN = 100.0


def colormap(t: np.ndarray) -> np.ndarray:
    """RGB uint8 colours of values in [0, 1] (NaN → grey)."""
    t = np.asarray(t, dtype=np.float64)
    x = np.clip(np.nan_to_num(t, nan=0.0), 0, 1) * (len(_VIRIDIS) - 1)
    lo = np.floor(x).astype(int).clip(0, len(_VIRIDIS) - 2)
    frac = (x - lo)[..., None]
    rgb = _VIRIDIS[lo] * (1 - frac) + _VIRIDIS[lo + 1] * frac
    rgb[np.isnan(t)] = _NAN_GREY
    return rgb.round().astype(np.uint8)


def apply_height_rule(rule: str, values: np.ndarray) -> np.ndarray:
    """``values`` under a rule of :func:`height_transform` ("log10", "signed log10" or "linear")."""
    if rule == "log10":
        return np.log10(np.where(values > 0, values, np.nan))
    if rule == "signed log10":
        return np.sign(values) * np.log10(1 + np.abs(values))
    return values


def height_transform(values: np.ndarray) -> tuple[np.ndarray, str]:
    """Heights for display: log10 for a positive loss spanning > :data:`LOG_SPAN` x,
    sign(z)·log10(1+|z|) for a signed one spanning > :data:`LOG_SPAN` in magnitude, else linear.
    Returns the heights and the rule used (a pure function of ``values``)."""
    finite = values[np.isfinite(values)]
    rule = "linear"
    if finite.size:
        lo, hi = finite.min(), finite.max()
        if lo > 0 and hi / lo > LOG_SPAN:
            rule = "log10"
        elif lo < 0 and max(abs(lo), abs(hi)) > LOG_SPAN:
            rule = "signed log10"
    return apply_height_rule(rule, values), rule


def _width(land: Landscape) -> float:
    return float(max(land.alphas[-1] - land.alphas[0], land.betas[-1] - land.betas[0]))


def _surface_scale(land: Landscape, heights: np.ndarray) -> tuple[float, float]:
    """Scale heights so the surface is :data:`_SURFACE_ASPECT` of its width tall."""
    finite = heights[np.isfinite(heights)]
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    return lo, (_SURFACE_ASPECT * _width(land) / (hi - lo)) if hi > lo else 1.0


def log_landscape(rec: rr.RecordingStream, path: str, land: Landscape) -> None:
    """Surface mesh, raw grid tensor, trajectory on the surface and checkpoints of one landscape."""
    heights, rule = height_transform(land.values)
    lo, scale = _surface_scale(land, heights)
    aa, bb = np.meshgrid(land.alphas, land.betas, indexing="ij")
    any_finite = np.isfinite(heights).any()
    z = (np.nan_to_num(heights, nan=np.nanmin(heights) if any_finite else 0.0) - lo) * scale
    vertices = np.stack([aa.ravel(), bb.ravel(), z.ravel()], axis=1).astype(np.float32)
    na, nb = aa.shape
    idx = np.arange(na * nb).reshape(na, nb)
    quads = np.stack(
        [idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1
    )
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.uint32)
    span = np.nanmax(heights) - np.nanmin(heights) if any_finite else 1.0
    colours = colormap((heights - np.nanmin(heights)) / (span if span > 0 else 1.0)).reshape(-1, 3)
    rec.log(
        f"{path}/surface",
        rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=colours),
        static=True,
    )
    rec.log(f"{path}/grid", rr.Tensor(land.values.copy(), dim_names=["alpha", "beta"]), static=True)
    # The trajectory lies on the surface: the plane's loss at each checkpoint's projection.
    coords = land.plane.coords
    zc = (np.nan_to_num(apply_height_rule(rule, land.checkpoint_plane_values), nan=lo) - lo) * scale
    points = np.stack([coords[:, 0], coords[:, 1], zc], axis=1).astype(np.float32)
    rec.log(
        f"{path}/trajectory",
        rr.LineStrips3D([points.copy()], colors=[_TRAJECTORY_RED], radii=[_LINE_RADIUS * _width(land)]),
        static=True,
    )
    rec.log(
        f"{path}/checkpoints",
        rr.Points3D(
            points.copy(),
            colors=colormap(np.linspace(0, 1, len(points))),
            radii=_CHECKPOINT_RADIUS * _width(land),
        ),
        static=True,
    )


def log_actor_td(rec: rr.RecordingStream, path: str, traj: ActorTDTrajectory) -> None:
    """The time – TD – actor PC1 trajectory as a 3-D line (each axis scaled to [0, 1])."""
    cols = [traj.time, traj.td_error, traj.pc1]
    scaled = [(c - np.nanmin(c)) / (np.ptp(c) if np.ptp(c) > 0 else 1.0) for c in cols]
    points = np.stack(scaled, axis=1).astype(np.float32)
    rec.log(
        f"{path}/trajectory", rr.LineStrips3D([points], colors=[_TD_BLUE], radii=[_LINE_RADIUS]), static=True
    )
    rec.log(
        f"{path}/checkpoints",
        rr.Points3D(
            points.copy(), colors=colormap(np.linspace(0, 1, len(points))), radii=_TD_CHECKPOINT_RADIUS
        ),
        static=True,
    )


def log_state_td(rec: rr.RecordingStream, path: str, st: StateTD) -> None:
    """State PC1 (x) against TD error (y) as a 2-D scatter, coloured by training time."""
    td = np.nan_to_num(st.td_error)
    scale_y = np.ptp(st.pc1) / np.ptp(td) if np.ptp(td) > 0 else 1.0
    pts = np.stack([st.pc1, -td * scale_y], axis=1).astype(np.float32)  # y down in 2-D views
    rec.log(
        path,
        rr.Points2D(
            pts, colors=colormap(np.linspace(0, 1, len(pts))), radii=_STATE_TD_RADIUS * np.ptp(st.pc1)
        ),
        static=True,
    )


def td_plot_strips(episodes: np.ndarray, series: list[np.ndarray], height: float) -> tuple[list, float]:
    """2-D polylines (x = episode, y = value scaled to ``height``, y pointing up) and the scale used.

    TD by episode lives on the ``episode`` timeline, but a viewer shows one timeline at a time
    (the traces use ``sim_time``), so the figure is also drawn as static lines that always show.
    """
    finite = np.concatenate([s[np.isfinite(s)] for s in series]) if series else np.zeros(1)
    span = float(np.ptp(finite)) if finite.size else 1.0
    scale = height / span if span > 0 else 1.0
    base = float(finite.min()) if finite.size else 0.0
    strips = [
        np.stack([episodes.astype(np.float32), -(np.nan_to_num(s, nan=base) - base) * scale], 1).astype(
            np.float32
        )
        for s in series
    ]
    return strips, scale


def td_plot_height(n_episodes: int) -> float:
    """Height of a static TD-by-episode plot of ``n_episodes`` (wider than tall)."""
    return max(n_episodes, 2) * _TD_PLOT_HEIGHT_PER_EPISODE


def log_td_by_episode(rec: rr.RecordingStream, path: str, td: dict) -> None:
    episodes = np.asarray(td["episode"], dtype=np.int64)
    mean, std = np.asarray(td["mean_td"], float), np.asarray(td["std_td"], float)
    strips, _ = td_plot_strips(episodes, [mean, mean + std, mean - std], td_plot_height(len(episodes)))
    rec.log(
        f"{path}/plot",
        rr.LineStrips2D(
            strips,
            colors=[_TD_BLUE, [*_TD_BLUE, _FAINT], [*_TD_BLUE, _FAINT]],
            labels=["mean TD", "mean + std", "mean − std"],
        ),
        static=True,
    )
    times = [rr.TimeColumn("episode", sequence=episodes)]
    for name, values in (
        ("mean", mean),
        ("mean_plus_std", mean + std),
        ("mean_minus_std", mean - std),
        ("mean_abs", np.asarray(td["mean_abs_td"], float)),
    ):
        rec.send_columns(f"{path}/{name}", indexes=times, columns=rr.Scalars.columns(scalars=values.copy()))


def trace_views(traces: dict | None = None) -> tuple[tuple[str, str, list[str]], ...]:
    """(key, title, series names) of the last-episode traces: the spacecraft's :data:`TRACES`, or
    a user agent's state and action (see :func:`analysis.last_episode_traces`)."""
    if traces is None or "quaternion" in traces:
        return TRACES
    return tuple(
        (key, title, [f"{key}[{i}]" for i in range(np.shape(traces[key])[1])])
        for key, title in (("state", "State (last episode)"), ("action", "Action"))
    )


def log_traces(rec: rr.RecordingStream, path: str, traces: dict) -> None:
    """The last episode's traces (:func:`trace_views`) against sim time (timeline ``sim_time``)."""
    times = [rr.TimeColumn("sim_time", duration=np.asarray(traces["sim_time"], dtype=np.float64))]
    for name, _title, labels in trace_views(traces):
        values = np.asarray(traces[name], dtype=np.float64)
        rec.log(f"{path}/{name}", rr.SeriesLines(names=labels), static=True)
        rec.send_columns(
            f"{path}/{name}",
            indexes=times,
            columns=rr.Scalars.columns(scalars=values.ravel().copy()).partition(
                np.full(len(values), values.shape[1])
            ),
        )


def log_report(rec: rr.RecordingStream, path: str, markdown: str) -> None:
    rec.log(path, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


# --- views ---------------------------------------------------------------------------------------------


class RunRows(NamedTuple):
    """The paper's figure set for one run, in its three rows (each a blueprint container)."""

    traces: rrb.Horizontal  # Quaternions, Angular velocity, Control torque (last episode)
    surfaces: rrb.Horizontal  # Critic match loss landscape, Actor loss landscape (+ training losses)
    td: rrb.Horizontal  # TD by episode, Actor weight with time and TD, State with TD


def surface_keys(trained_loss: bool = False) -> tuple[str, ...]:
    """The surfaces a run has: the paper's, and with ``trained_loss`` the training-loss ones."""
    return PAPER_SURFACES + (TRAINED_SURFACES if trained_loss else ())


def run_rows(
    root: str, *, label: str | None = None, trained_loss: bool = False, traces: dict | None = None
) -> RunRows:
    """The one definition of a run's views, for the entities :func:`log_run` writes under ``root``;
    titles are the paper's figure captions. ``label`` prefixes the row names (e.g. for tabs);
    ``trained_loss`` adds the training-loss surfaces; ``traces`` (the run's last-episode traces)
    picks their views (:func:`trace_views`; default the spacecraft's). Compose the rows as you like,
    e.g. ``rrb.Vertical(*run_rows(root), name=variant)`` (the paper's layout) or :func:`run_views`."""

    def row(title: str, *views) -> rrb.Horizontal:
        return rrb.Horizontal(*views, name=f"{label}: {title}" if label else title)

    trace_row = (
        rrb.TimeSeriesView(origin=f"{root}/{LAST_EPISODE}/{name}", name=title)
        for name, title, _ in trace_views(traces)
    )
    surfaces = (
        rrb.Spatial3DView(origin=f"{root}/{SURFACES[key][0]}", name=SURFACES[key][1])
        for key in surface_keys(trained_loss)
    )
    return RunRows(
        traces=row("Last episode", *trace_row),
        surfaces=row("Loss surfaces", *surfaces),
        td=row(
            "TD",
            rrb.Spatial2DView(origin=f"{root}/{TD_BY_EPISODE[0]}/plot", name=TD_BY_EPISODE[1]),
            rrb.Spatial3DView(origin=f"{root}/{ACTOR_TD[0]}", name=ACTOR_TD[1]),
            rrb.Spatial2DView(origin=f"{root}/{STATE_TD[0]}", name=STATE_TD[1]),
        ),
    )


def run_views(
    root: str, name: str, *, trained_loss: bool = False, traces: dict | None = None
) -> list[rrb.Horizontal]:
    """The rows of :func:`run_rows` as tabs named after the run: surfaces, TD, last episode."""
    rows = run_rows(root, label=name, trained_loss=trained_loss, traces=traces)
    return [rows.surfaces, rows.td, rows.traces]


def blueprint(
    root: str = "analysis", name: str = "run", *, trained_loss: bool = False, traces: dict | None = None
) -> rrb.Blueprint:
    """The layout of one analysed run: the tabs of :func:`run_views` and the report."""
    return rrb.Blueprint(
        rrb.Tabs(
            *run_views(root, name, trained_loss=trained_loss, traces=traces),
            rrb.TextDocumentView(origin=f"{root}/{REPORT}", name="Report"),
        ),
        collapse_panels=True,
    )


# --- one run, every view ------------------------------------------------------------------------------


def log_run(rec: rr.RecordingStream, root: str, a: RunAnalysis) -> None:
    """Every view of one analysed run under entity ``root`` (what :func:`run_rows` shows)."""
    for key, land, _ in a.surfaces():
        log_landscape(rec, f"{root}/{SURFACES[key][0]}", land)
    log_actor_td(rec, f"{root}/{ACTOR_TD[0]}", a.actor_td)
    log_state_td(rec, f"{root}/{STATE_TD[0]}", a.state_td)
    log_td_by_episode(rec, f"{root}/{TD_BY_EPISODE[0]}", a.td_by_episode)
    log_traces(rec, f"{root}/{LAST_EPISODE}", a.traces)
