"""Log analysis results into Rerun: surfaces, trajectories, plots, a report, and the run's views.

Small ``log_*`` functions and :func:`log_run` for a whole run; the views of one run are defined
once, in :func:`run_rows`, with the paper's figure captions as titles, and composed into tabs by
:func:`run_views` / :func:`blueprint` (the study composes the same rows into one column per
variant). All arrays handed to Rerun are fresh copies (Rerun does not copy numpy buffers).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.grids import Landscape
from analysis.run import RunAnalysis
from analysis.trajectories import ActorTDTrajectory, StateTD
from landscape.views.plots import (
    Axes2D,
    Line,
    LinePlot,
    data_range,
    log_axes,
    log_legend,
    log_line_plot,
    plot_layout,
    plot_view,
    tab_boxes,
)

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
#: Landscapes along training (``--timeline``): the entity, and (network, view title) of each.
TIMELINE = "timeline"
TIMELINE_NETWORKS = (("critic", "Critic match loss"), ("actor", "Actor loss"))
#: Short titles of the indices along training (:func:`timeline_series`'s keys), and plots per row.
INDEX_TITLES = {
    "sharpness": "sharpness",
    "anisotropy": "anisotropy",
    "basin": "basin share",
    "loss_at_checkpoint": "loss at ckpt",
    "lambda_max": "λ_max",
    "lambda_min": "λ_min",
    "ratio": "λ_min/λ_max",
    "trace": "trace",
}
_INDEX_COLUMNS = 4
#: The first → last checkpoint interpolation of each network.
INTERPOLATION = "interpolation"
#: The true cost beside the critic's view (``--truth``): the entity, and (entity, title) of each surface.
TRUTH = "truth"
TRUTH_SURFACES = (
    ("critic_view", "Actor: the critic's view (one scale with the truth)"),
    ("true_cost", "Actor: the true cost"),
    ("difference", "Critic's view − true cost"),
    ("shapes", "Shapes: critic (surface) and truth (wire), each − its value at the origin"),
)
#: The indices along training (``--truth --timeline``): (key, view title).
TRUTH_ALONG = (
    ("rank_correlation", "Critic vs truth: rank correlation along training"),
    ("cosine", "Critic vs truth: gradient cosine along training"),
)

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
#: Surface height as a fraction of its width (weights and losses differ in units).
SURFACE_ASPECT = 0.5
#: Line and point radii as fractions of the surface width (or of the unit cube / data spread).
_LINE_RADIUS = 0.004
_CHECKPOINT_RADIUS = 0.01
_TD_CHECKPOINT_RADIUS = 0.008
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


def surface_width(land: Landscape) -> float:
    return float(max(land.alphas[-1] - land.alphas[0], land.betas[-1] - land.betas[0]))


def log_landscape(rec: rr.RecordingStream, path: str, land: Landscape) -> None:
    """Surface mesh, raw grid tensor, trajectory on the surface and checkpoints of one landscape."""
    scale = SurfaceScale.of(land.values, surface_width(land))
    rec.log(f"{path}/surface", surface_mesh(land.alphas, land.betas, land.values, scale), static=True)
    rec.log(f"{path}/grid", rr.Tensor(land.values.copy(), dim_names=["alpha", "beta"]), static=True)
    # The trajectory lies on the surface: the plane's loss at each checkpoint's projection.
    coords = land.plane.coords
    points = np.stack([coords[:, 0], coords[:, 1], scale.z(land.checkpoint_plane_values)], axis=1).astype(
        np.float32
    )
    rec.log(
        f"{path}/trajectory",
        rr.LineStrips3D(
            [points.copy()], colors=[_TRAJECTORY_RED], radii=[_LINE_RADIUS * surface_width(land)]
        ),
        static=True,
    )
    rec.log(
        f"{path}/checkpoints",
        rr.Points3D(
            points.copy(),
            colors=colormap(np.linspace(0, 1, len(points))),
            radii=_CHECKPOINT_RADIUS * surface_width(land),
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


# --- 2-D plots (the kit of :mod:`landscape.views.plots`) ---------------------------------------------

#: Where a run's 2-D plots are in the default window: the smallest box they get (a third of a row of
#: the study's variant tabs, three rows to a tab), and the first → last interpolations (half a tab).
RUN_PLOT_BOX = tab_boxes([1, 1, 1], [[1, 1, 1]] * 3)[2][0]
INTERPOLATION_BOX = tab_boxes([1], [[1, 1]])[0][0]
_TD_LEGEND = (("mean TD", _TD_BLUE), ("mean ± std", [120, 150, 190]))
_STATE_TD_LEGEND = ("early in training", "late")
#: Their layouts, the same for their views and their entities (a run's views are built without its data).
TD_LAYOUT = plot_layout(RUN_PLOT_BOX, "TD error", [name for name, _ in _TD_LEGEND])
STATE_TD_LAYOUT = plot_layout(RUN_PLOT_BOX, "TD error", _STATE_TD_LEGEND)
INTERPOLATION_LAYOUT = plot_layout(INTERPOLATION_BOX, "loss")


def log_state_td(rec: rr.RecordingStream, path: str, st: StateTD) -> None:
    """State PC1 (x) against TD error (y) as a 2-D scatter with named axes, coloured by training time."""
    td = np.asarray(st.td_error, float)
    share = st.explained_variance
    x_name = f"state PC1 ({share:.0%} of the state variance)" if np.isfinite(share) else "state PC1"
    axes = Axes2D(data_range(st.pc1), data_range(td), x_name, "TD error", STATE_TD_LAYOUT)
    ok = np.isfinite(td) & np.isfinite(st.pc1)
    time = colormap(np.linspace(0, 1, len(td)))[ok]
    rec.log(
        path,
        rr.Points2D(axes.to_view(st.pc1[ok], td[ok]), colors=time, radii=rr.components.Radius.ui_points(1.5)),
        static=True,
    )
    log_axes(rec, path, axes)
    colours = colormap(np.array([0.55, 1.0]))
    log_legend(rec, path, axes, list(zip(_STATE_TD_LEGEND, colours)))


def log_td_by_episode(rec: rr.RecordingStream, path: str, td: dict) -> None:
    """Mean TD error per episode ± one standard deviation (a band): a static 2-D plot with named axes
    at ``path/plot``, and the same series as scalars on the ``episode`` timeline. The plot is static
    because a viewer shows one timeline at a time and the run's other views use ``sim_time``."""
    episodes = np.asarray(td["episode"], dtype=np.int64)
    mean, std = np.asarray(td["mean_td"], float), np.asarray(td["std_td"], float)
    line = Line("mean TD", _TD_BLUE, episodes, mean, mean - std, mean + std)
    plot = LinePlot(f"{path}/plot", TD_BY_EPISODE[1], "TD error", [line], _TD_LEGEND, log_y=False)
    log_line_plot(rec, plot, TD_LAYOUT)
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
    """The last episode's traces (:func:`trace_views`) against sim time (timeline ``sim_time``), and
    on ``step`` too (where recorded), so that they show whichever of the two the viewer is on."""
    times = [rr.TimeColumn("sim_time", duration=np.asarray(traces["sim_time"], dtype=np.float64))]
    if "step" in traces:
        times.append(rr.TimeColumn("step", sequence=np.asarray(traces["step"], dtype=np.int64)))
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
            plot_view(f"{root}/{TD_BY_EPISODE[0]}/plot", TD_BY_EPISODE[1], TD_LAYOUT),
            rrb.Spatial3DView(origin=f"{root}/{ACTOR_TD[0]}", name=ACTOR_TD[1]),
            plot_view(f"{root}/{STATE_TD[0]}", STATE_TD[1], STATE_TD_LAYOUT),
        ),
    )


def run_views(
    root: str,
    name: str,
    *,
    trained_loss: bool = False,
    traces: dict | None = None,
    timeline: Sequence[str] = (),
    truth: bool = False,
) -> list[rrb.Container]:
    """The rows of :func:`run_rows` as tabs named after the run: surfaces, TD, last episode, with
    ``truth`` the critic's view beside the true cost, and with ``timeline`` (the indices of a
    timeline, :func:`timeline_series`'s keys) the landscapes along training and their indices."""
    rows = run_rows(root, label=name, trained_loss=trained_loss, traces=traces)
    compared = [truth_views(root, name, bool(timeline))] if truth else []
    views = [rows.surfaces, *compared, rows.td, rows.traces, interpolation_views(root, name)]
    return views + (timeline_views(root, name, timeline) if timeline else [])


def interpolation_views(root: str, name: str) -> rrb.Horizontal:
    """The tab of the first → last checkpoint interpolations, one plot per network."""
    views = (
        plot_view(
            f"{root}/{INTERPOLATION}/{network}", f"{title}, first → last checkpoint", INTERPOLATION_LAYOUT
        )
        for network, title in TIMELINE_NETWORKS
    )
    return rrb.Horizontal(*views, name=f"{name}: First → last")


def log_interpolation(rec: rr.RecordingStream, path: str, line) -> None:
    """An :class:`analysis.interpolation.Interpolation` as a static 2-D plot of L(t), t = 0 (the
    first checkpoint) and t = 1 (the last) marked."""
    curve = Line("loss", _TD_BLUE, line.t, line.values)
    plot = LinePlot(
        path, "", "loss", [curve], x_name="t (0: first checkpoint, 1: last)", log_y=False, x_integer=False
    )
    axes = log_line_plot(rec, plot, INTERPOLATION_LAYOUT)
    ends = axes.to_view(np.array([0.0, 1.0]), np.array([line.loss_a, line.loss_b]))
    rec.log(
        f"{path}/ends",
        rr.Points2D(ends, colors=[_TRAJECTORY_RED], radii=rr.components.Radius.ui_points(4.0),
                    labels=[f"step {line.steps[0]}", f"step {line.steps[1]}"]),
        static=True,
    )  # fmt: skip


def truth_views(root: str, name: str, along: bool = False) -> rrb.Container:
    """The tab of the true cost beside the critic's view of the actor's plane, their difference and
    their shapes; with ``along`` (``--timeline``) the indices along training under them."""
    grid = rrb.Grid(
        *(rrb.Spatial3DView(origin=f"{root}/{TRUTH}/{key}", name=title) for key, title in TRUTH_SURFACES),
        grid_columns=2,
    )
    if not along:
        return rrb.Vertical(grid, name=f"{name}: Critic vs truth")
    series = rrb.Horizontal(
        *(rrb.TimeSeriesView(origin=f"{root}/{TRUTH}/along_training/{key}", name=title)
          for key, title in TRUTH_ALONG),
    )  # fmt: skip
    return rrb.Vertical(grid, series, row_shares=[3, 1], name=f"{name}: Critic vs truth")


def log_truth(rec: rr.RecordingStream, path: str, truth, actor: Landscape) -> None:
    """The critic's view and the true cost on one height and colour scale, their difference on its
    own, and both shapes (each minus its value at the plane's origin) on one scale, the truth as a
    wireframe; each surface with the actor's trajectory drawn on it (heights interpolated on the grid)."""
    from scipy.interpolate import RegularGridInterpolator

    width = float(max(truth.alphas[-1] - truth.alphas[0], truth.betas[-1] - truth.betas[0]))
    shared = SurfaceScale.of(np.stack([truth.critic, truth.truth]), width)
    low, high = [truth.alphas[0], truth.betas[0]], [truth.alphas[-1], truth.betas[-1]]
    coords = np.clip(actor.plane.coords, low, high)
    centre = (len(truth.alphas) // 2, len(truth.betas) // 2)
    critic_shape, true_shape = truth.critic - truth.critic[centre], truth.truth - truth.truth[centre]
    shapes = SurfaceScale.of(np.stack([critic_shape, true_shape]), width)
    aa, bb = np.meshgrid(truth.alphas, truth.betas, indexing="ij")
    wire = np.stack([aa, bb, shapes.z(true_shape)], axis=-1).astype(np.float32)
    strips = [*wire.copy(), *wire.transpose(1, 0, 2).copy()]
    along = truth.info.get("along")
    if along is not None:
        steps = rr.TimeColumn("step", sequence=along["steps"])
        for key, _ in TRUTH_ALONG:
            values = np.asarray(along[key], np.float64).copy()
            rec.send_columns(f"{path}/along_training/{key}", indexes=[steps],
                             columns=rr.Scalars.columns(scalars=values))  # fmt: skip
    rec.log(
        f"{path}/shapes/truth",
        rr.LineStrips3D(strips, colors=[[255, 255, 255]], radii=[0.15 * _LINE_RADIUS * width]),
        static=True,
    )
    for (key, _), values, scale in zip(
        TRUTH_SURFACES,
        (truth.critic, truth.truth, truth.difference, critic_shape),
        (shared, shared, SurfaceScale.of(truth.difference, width), shapes),
    ):
        rec.log(f"{path}/{key}/surface", surface_mesh(truth.alphas, truth.betas, values, scale), static=True)
        rec.log(f"{path}/{key}/grid", rr.Tensor(values.copy(), dim_names=["alpha", "beta"]), static=True)
        on = RegularGridInterpolator((truth.alphas, truth.betas), np.nan_to_num(values))(coords)
        points = np.stack([coords[:, 0], coords[:, 1], scale.z(on)], axis=1).astype(np.float32)
        rec.log(
            f"{path}/{key}/trajectory",
            rr.LineStrips3D([points.copy()], colors=[_TRAJECTORY_RED], radii=[_LINE_RADIUS * width]),
            static=True,
        )
        rec.log(
            f"{path}/{key}/checkpoints",
            rr.Points3D(points.copy(), colors=colormap(np.linspace(0, 1, len(points))),
                        radii=_CHECKPOINT_RADIUS * width),
            static=True,
        )  # fmt: skip


def timeline_views(root: str, name: str, indices: Sequence[str]) -> list[rrb.Container]:
    """Two tabs: the critic's and the actor's surface along training (scrub ``step``), and one plot
    per index and network over training."""
    surfaces = rrb.Horizontal(
        *(
            rrb.Spatial3DView(origin=f"{root}/{TIMELINE}/{network}", name=f"{title} along training")
            for network, title in TIMELINE_NETWORKS
        ),
        name=f"{name}: Along training",
    )
    plots = rrb.Grid(
        *(
            rrb.TimeSeriesView(
                origin=f"{root}/{TIMELINE}/{network}/indices/{index}",
                name=f"{network}: {INDEX_TITLES.get(index, index)}",
            )
            for network, _ in TIMELINE_NETWORKS
            for index in indices
        ),
        grid_columns=_INDEX_COLUMNS,
        name=f"{name}: Indices along training",
    )
    return [surfaces, plots]


def blueprint(
    root: str = "analysis",
    name: str = "run",
    *,
    trained_loss: bool = False,
    traces: dict | None = None,
    timeline: Sequence[str] = (),
    truth: bool = False,
) -> rrb.Blueprint:
    """The layout of one analysed run: the tabs of :func:`run_views` and the report. With a timeline
    the viewer opens on the ``step`` timeline, along which its surfaces are logged."""
    return rrb.Blueprint(
        rrb.Tabs(
            *run_views(root, name, trained_loss=trained_loss, traces=traces, timeline=timeline, truth=truth),
            rrb.TextDocumentView(origin=f"{root}/{REPORT}", name="Report"),
        ),
        *([rrb.TimePanel(timeline="step", state="collapsed")] if timeline else []),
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
    for tl in a.timelines():
        log_timeline(rec, f"{root}/{TIMELINE}/{tl.network}", tl)
    for network, line in (a.interpolations or {}).items():
        log_interpolation(rec, f"{root}/{INTERPOLATION}/{network}", line)
    if a.truth is not None:
        log_truth(rec, f"{root}/{TRUTH}", a.truth, a.actor)


# --- landscapes along training (``--timeline``) ---------------------------------------------------------


@dataclass(frozen=True)
class SurfaceScale:
    """How losses become a surface's heights and colours: the height rule of :func:`height_transform`,
    the lowest height, the factor that makes the surface :data:`SURFACE_ASPECT` of its width tall
    (weights and losses differ in units), and the colour range. Made from one surface's values, or
    from several at once (a timeline's K surfaces), so that they share axes and colours."""

    rule: str
    lo: float
    factor: float
    colour_span: float

    @classmethod
    def of(cls, values: np.ndarray, width: float) -> SurfaceScale:
        """The scale of ``values`` (one surface (A, B), or several stacked (K, A, B)) of grid width
        ``width`` (the larger side, in weight units)."""
        heights, rule = height_transform(np.asarray(values, float))
        finite = heights[np.isfinite(heights)]
        lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
        span = hi - lo if hi > lo else 0.0
        return cls(rule, lo, SURFACE_ASPECT * width / span if span else 1.0, span or 1.0)

    def z(self, values: np.ndarray) -> np.ndarray:
        """Display heights of loss values (a non-finite one at the bottom)."""
        heights = apply_height_rule(self.rule, np.asarray(values, float))
        return (np.nan_to_num(heights, nan=self.lo) - self.lo) * self.factor

    def colours(self, values: np.ndarray) -> np.ndarray:
        """Viridis colours of loss values over the scale's range (grey where not finite)."""
        return colormap(
            (apply_height_rule(self.rule, np.asarray(values, float)) - self.lo) / self.colour_span
        )


def surface_mesh(alphas: np.ndarray, betas: np.ndarray, values: np.ndarray, scale: SurfaceScale) -> rr.Mesh3D:
    """The surface ``values[i, j]`` at (``alphas[i]``, ``betas[j]``) as a mesh, in ``scale``'s
    heights and colours."""
    aa, bb = np.meshgrid(alphas, betas, indexing="ij")
    vertices = np.stack([aa.ravel(), bb.ravel(), scale.z(values).ravel()], axis=1).astype(np.float32)
    idx = np.arange(aa.size).reshape(aa.shape)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.uint32)
    colours = scale.colours(values).reshape(-1, 3)
    return rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=colours)


def log_timeline(rec: rr.RecordingStream, path: str, tl) -> SurfaceScale:
    """An :class:`analysis.timeline.Timeline`: each surface and its checkpoint's marker logged at the
    checkpoint's ``step`` (scrub the timeline to animate them), the marker's path through training
    (static), and the surfaces' indices as time series on ``step``."""
    first = tl.surfaces[0]
    scale = SurfaceScale.of(tl.values(), surface_width(first))
    coords = tl.coords
    marks = np.array([land.checkpoint_plane_values[0] for land in tl.surfaces])
    points = np.stack([coords[:, 0], coords[:, 1], scale.z(marks)], axis=1).astype(np.float32)
    width = surface_width(first)
    for k, land in enumerate(tl.surfaces):
        rec.set_time("step", sequence=int(tl.steps[k]))
        log_timeline_surface(rec, path, land, scale, points[k], f"step {int(tl.steps[k])}")
    rec.log(
        f"{path}/path",
        rr.LineStrips3D([points.copy()], colors=[_TRAJECTORY_RED], radii=[_LINE_RADIUS * width]),
        static=True,
    )
    steps = rr.TimeColumn("step", sequence=np.asarray(tl.steps, np.int64))
    for name, series in timeline_series(tl).items():
        rec.send_columns(
            f"{path}/indices/{name}", indexes=[steps], columns=rr.Scalars.columns(scalars=series)
        )
    return scale


def log_timeline_surface(
    rec: rr.RecordingStream, path: str, land: Landscape, scale: SurfaceScale, point: np.ndarray, label: str
) -> None:
    """One surface along training at the stream's current ``step``, with its checkpoint's marker at
    ``point`` (x, y, height) labelled ``label``."""
    rec.log(f"{path}/surface", surface_mesh(land.alphas, land.betas, land.values, scale))
    marker = rr.Points3D(
        np.asarray(point, np.float32).reshape(1, 3).copy(),
        colors=[_TRAJECTORY_RED],
        radii=2 * _CHECKPOINT_RADIUS * surface_width(land),
        labels=[label],
    )
    rec.log(f"{path}/checkpoint", marker)


def surface_index_values(indices: dict, land: Landscape) -> dict[str, float]:
    """The indices of one surface along training as :func:`timeline_series` names them (NaN where
    an index is absent)."""
    out = {key: np.nan if indices[name] is None else float(indices[name]) for key, name in _SERIES_INDICES}
    out["loss_at_checkpoint"] = float(land.checkpoint_values[0])
    return out


#: (series key, key of :func:`analysis.indices.landscape_indices`) of the indices along training.
_SERIES_INDICES = (("sharpness", "sharpness"), ("anisotropy", "anisotropy"), ("basin", "basin_fraction"))


def timeline_series(tl) -> dict[str, np.ndarray]:
    """The time series of a timeline's indices (fresh float64 arrays, NaN where an index is absent)."""
    rows = [surface_index_values(idx, land) for idx, land in zip(tl.indices, tl.surfaces)]
    out = {key: np.array([row[key] for row in rows], dtype=np.float64) for key in rows[0]}
    for name, values in tl.hessian.items():
        if name != "trace_stderr":  # in the report and the .npz; a plot of its own would say little
            out[name] = np.asarray(values, dtype=np.float64).copy()
    return out
