"""Log analysis results into Rerun: surfaces, trajectories, plots, a report and one blueprint.

Small ``log_*`` functions, one blueprint built in :func:`blueprint`; all arrays handed to Rerun are
fresh copies (Rerun does not copy numpy buffers).
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.core import ActorTDTrajectory, Landscape, StateTD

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


def colormap(t: np.ndarray) -> np.ndarray:
    """RGB uint8 colours of values in [0, 1] (NaN → grey)."""
    t = np.asarray(t, dtype=np.float64)
    x = np.clip(np.nan_to_num(t, nan=0.0), 0, 1) * (len(_VIRIDIS) - 1)
    lo = np.floor(x).astype(int).clip(0, len(_VIRIDIS) - 2)
    frac = (x - lo)[..., None]
    rgb = _VIRIDIS[lo] * (1 - frac) + _VIRIDIS[lo + 1] * frac
    rgb[np.isnan(t)] = 128
    return rgb.round().astype(np.uint8)


def height_transform(values: np.ndarray) -> tuple[np.ndarray, str]:
    """Heights for display: log10 for a positive loss spanning > 100x, sign(z)·log10(1+|z|) for a
    signed one spanning > 100 in magnitude, else linear. Returns the heights and the rule used."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return values, "linear"
    lo, hi = finite.min(), finite.max()
    if lo > 0 and hi / lo > 100:
        return np.log10(values), "log10"
    if lo < 0 and max(abs(lo), abs(hi)) > 100:
        return np.sign(values) * np.log10(1 + np.abs(values)), "signed log10"
    return values, "linear"


def _surface_scale(land: Landscape, heights: np.ndarray) -> tuple[float, float]:
    """Scale heights so the surface is as tall as half its width (weights and losses differ in units)."""
    finite = heights[np.isfinite(heights)]
    lo, hi = (finite.min(), finite.max()) if finite.size else (0.0, 1.0)
    width = max(land.alphas[-1] - land.alphas[0], land.betas[-1] - land.betas[0])
    return lo, (0.5 * width / (hi - lo)) if hi > lo else 1.0


def log_landscape(rec: rr.RecordingStream, path: str, land: Landscape) -> dict:
    """Surface mesh, raw grid tensor, trajectory on the surface and checkpoints of one landscape."""
    heights, rule = height_transform(land.values)
    lo, scale = _surface_scale(land, heights)
    aa, bb = np.meshgrid(land.alphas, land.betas, indexing="ij")
    z = (np.nan_to_num(heights, nan=np.nanmin(heights) if np.isfinite(heights).any() else 0.0) - lo) * scale
    vertices = np.stack([aa.ravel(), bb.ravel(), z.ravel()], axis=1).astype(np.float32)
    na, nb = aa.shape
    idx = np.arange(na * nb).reshape(na, nb)
    quads = np.stack(
        [idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1
    )
    triangles = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).astype(np.uint32)
    span = np.nanmax(heights) - np.nanmin(heights) if np.isfinite(heights).any() else 1.0
    colours = colormap((heights - np.nanmin(heights)) / (span if span > 0 else 1.0)).reshape(-1, 3)
    rec.log(
        f"{path}/surface",
        rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles, vertex_colors=colours),
        static=True,
    )
    rec.log(f"{path}/grid", rr.Tensor(land.values.copy(), dim_names=["alpha", "beta"]), static=True)
    # The trajectory lies on the surface: the plane's loss at each checkpoint's projection.
    coords = land.plane.coords
    zc = (np.nan_to_num(_apply(rule, land.checkpoint_plane_values), nan=lo) - lo) * scale
    points = np.stack([coords[:, 0], coords[:, 1], zc], axis=1).astype(np.float32)
    rec.log(
        f"{path}/trajectory",
        rr.LineStrips3D([points.copy()], colors=[[255, 80, 80]], radii=[0.004 * _w(land)]),
        static=True,
    )
    t = np.linspace(0, 1, len(points))
    rec.log(
        f"{path}/checkpoints",
        rr.Points3D(points.copy(), colors=colormap(t), radii=0.01 * _w(land)),
        static=True,
    )
    return {"height_rule": rule, "height_scale": scale}


def _w(land: Landscape) -> float:
    return float(max(land.alphas[-1] - land.alphas[0], land.betas[-1] - land.betas[0]))


def _apply(rule: str, values: np.ndarray) -> np.ndarray:
    if rule == "log10":
        return np.log10(np.where(values > 0, values, np.nan))
    if rule == "signed log10":
        return np.sign(values) * np.log10(1 + np.abs(values))
    return values


def log_actor_td(rec: rr.RecordingStream, path: str, traj: ActorTDTrajectory) -> None:
    """The time – TD – actor PC1 trajectory as a 3-D line (each axis scaled to [0, 1])."""
    cols = [traj.time, traj.td_error, traj.pc1]
    scaled = [(c - np.nanmin(c)) / (np.ptp(c) if np.ptp(c) > 0 else 1.0) for c in cols]
    points = np.stack(scaled, axis=1).astype(np.float32)
    rec.log(
        f"{path}/trajectory", rr.LineStrips3D([points], colors=[[80, 160, 255]], radii=[0.004]), static=True
    )
    rec.log(
        f"{path}/checkpoints",
        rr.Points3D(points.copy(), colors=colormap(np.linspace(0, 1, len(points))), radii=0.008),
        static=True,
    )


def log_state_td(rec: rr.RecordingStream, path: str, st: StateTD) -> None:
    """State PC1 (x) against TD error (y) as a 2-D scatter, coloured by training time."""
    td = np.nan_to_num(st.td_error)
    scale_y = np.ptp(st.pc1) / np.ptp(td) if np.ptp(td) > 0 else 1.0
    pts = np.stack([st.pc1, -td * scale_y], axis=1).astype(np.float32)  # y down in 2-D views
    rec.log(
        path,
        rr.Points2D(pts, colors=colormap(np.linspace(0, 1, len(pts))), radii=0.002 * np.ptp(st.pc1)),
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


def log_td_by_episode(rec: rr.RecordingStream, path: str, td: dict) -> None:
    episodes = np.asarray(td["episode"], dtype=np.int64)
    mean0, std0 = np.asarray(td["mean_td"], float), np.asarray(td["std_td"], float)
    strips, _ = td_plot_strips(episodes, [mean0, mean0 + std0, mean0 - std0], max(len(episodes), 2) * 0.5)
    rec.log(
        f"{path}/plot",
        rr.LineStrips2D(
            strips,
            colors=[[80, 160, 255], [80, 160, 255, 90], [80, 160, 255, 90]],
            labels=["mean TD", "mean + std", "mean − std"],
        ),
        static=True,
    )
    times = [rr.TimeColumn("episode", sequence=episodes)]
    mean, std = np.asarray(td["mean_td"], float), np.asarray(td["std_td"], float)
    for name, values in (
        ("mean", mean),
        ("mean_plus_std", mean + std),
        ("mean_minus_std", mean - std),
        ("mean_abs", np.asarray(td["mean_abs_td"], float)),
    ):
        rec.send_columns(f"{path}/{name}", indexes=times, columns=rr.Scalars.columns(scalars=values.copy()))


def log_traces(rec: rr.RecordingStream, path: str, traces: dict) -> None:
    """The last episode's q, ω and torque against sim time (timeline ``sim_time``)."""
    times = [rr.TimeColumn("sim_time", duration=np.asarray(traces["sim_time"], dtype=np.float64))]
    for name, labels in (
        ("quaternion", ["q0", "q1", "q2", "q3"]),
        ("angular_velocity", ["w1", "w2", "w3"]),
        ("torque", ["M1", "M2", "M3"]),
    ):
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


def run_views(root: str, name: str) -> list:
    """The paper's figure set for one run, as blueprint tabs under entity ``root``."""
    return [
        rrb.Horizontal(
            rrb.Spatial3DView(origin=f"{root}/critic_landscape", name="Critic match loss landscape"),
            rrb.Spatial3DView(origin=f"{root}/actor_landscape", name="Actor loss landscape"),
            name=f"{name}: loss surfaces",
        ),
        rrb.Horizontal(
            rrb.Spatial2DView(origin=f"{root}/td_by_episode/plot", name="TD by episode (mean ± std)"),
            rrb.Spatial3DView(origin=f"{root}/time_td_actor_pc1", name="Time – TD – actor PC1"),
            rrb.Spatial2DView(origin=f"{root}/state_td", name="State PC1 – TD"),
            name=f"{name}: TD",
        ),
        rrb.Vertical(
            rrb.TimeSeriesView(origin=f"{root}/last_episode/quaternion", name="Quaternion (last episode)"),
            rrb.TimeSeriesView(origin=f"{root}/last_episode/angular_velocity", name="Angular velocity"),
            rrb.TimeSeriesView(origin=f"{root}/last_episode/torque", name="Torque"),
            name=f"{name}: last episode",
        ),
    ]


def blueprint(root: str = "analysis", name: str = "run") -> rrb.Blueprint:
    """The layout of one analysed run: surfaces, TD views, last-episode traces and the report."""
    return rrb.Blueprint(
        rrb.Tabs(*run_views(root, name), rrb.TextDocumentView(origin=f"{root}/report", name="Report")),
        collapse_panels=True,
    )
