"""`landscape compare`: several runs on one plane per network, their surfaces, trajectories and the
interpolation barriers between them, as OUT.rrd, OUT.npz and OUT.md.

Decisions (each also stated in the report):

* **One plane per network, from every run.** PCA over the union of all runs' checkpoints (Li et al.'s
  trajectory PCA, with rows from every run) with origin = the mean of the runs' final weights. The
  PCA is mean-centred (as :func:`analysis.pca_plane`'s), so its directions do not depend on the
  origin; the origin only fixes where the plane passes. The mean of the final weights treats every
  run alike (the order of the files changes nothing but signs), for one run it is Li et al.'s
  origin (the final weights), and for two runs it is the midpoint of the line between their final
  weights, so the centre of the plot is t = ½ of the interpolation between them. Runs with more
  checkpoints weigh more in the PCA. ``--directions hessian``: the plane of the top two Hessian
  eigenvectors at the first run's final checkpoint (:func:`analysis.hessian.hessian_plane`), origin
  that checkpoint. Every run's checkpoints are projected orthogonally, (w − origin) · directions.
* **One surface per run, on the shared plane.** Each run's critic was fitted to its own TD targets,
  and each actor is judged by its own critic, so a surface made from one run's data would judge the
  others by a loss they never trained on. Run r's surface is therefore run r's own paper loss (its
  samples and TD targets; its probe states under its final critic), as ``landscape analyze`` shows
  it, and every run's trajectory is drawn on every surface (height: that surface's loss at the
  projected checkpoints). Cost: one grid per run and network, as many as analysing each run.
* **Interpolation between runs** (:mod:`analysis.interpolation`): every pair's final weights, judged
  by both runs' data (½ (L_a + L_b), symmetric in a and b); and within each run, first → last
  checkpoint under the run's own loss. The barrier is max_{t∈[0,1]} L(t) − max(L(0), L(1)).

OUT.npz keys (``<n>`` = ``critic`` or ``actor``; R runs, N checkpoints of all runs, run after run):

| key | shape | meaning |
| --- | --- | --- |
| ``runs``, ``labels``, ``run_ids`` | (R,) str | the recordings, their labels and run ids |
| ``<n>_loss`` | () str | the loss of the surfaces, in words |
| ``<n>_plane_kind`` | () str | ``"pca"`` or ``"hessian"`` |
| ``<n>_origin``, ``<n>_directions`` | (D,), (2, D) | the shared plane; orthonormal directions |
| ``<n>_explained_variance_ratio`` | (2,) | share of the union's variance along each direction |
| ``<n>_alphas``, ``<n>_betas`` | (A,), (B,) | the grid's axes (span: every run's trajectory) |
| ``<n>_values`` | (R, A, B) | run r's loss at (``alphas[i]``, ``betas[j]``); NaN where not finite |
| ``<n>_run_index`` | (N,) int | which run each checkpoint row belongs to |
| ``<n>_checkpoint_steps`` | (N,) | its recorded step |
| ``<n>_coords``, ``<n>_residuals`` | (N, 2), (N,) | (w − origin) · directions, and ‖d − P d‖ / ‖d‖ |
| ``<n>_checkpoint_values`` | (N,) | the true loss at each checkpoint, under its own run's loss |
| ``<n>_plane_values`` | (R, N) | run r's loss at each checkpoint's projection (its surface there) |
| ``<n>_final_loss`` | (R,) | each run's loss at its final checkpoint |
| ``<n>_interp_t`` | (T,) | t of every interpolation (0 and 1 included) |
| ``<n>_between_pairs`` | (P, 2) int | (a, b) run indices of each pair, a < b |
| ``<n>_between_values`` | (P, T) | L(t) of each pair (both runs' data) |
| ``<n>_between_barrier``, ``<n>_between_distance`` | (P,), (P,) | its barrier and ‖w_b − w_a‖ |
| ``<n>_within_values``, ``<n>_within_barrier`` | (R, T), (R,) | first → last checkpoint of each run |
"""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Literal

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch
from sklearn.decomposition import PCA

from analysis.errors import AnalysisError
from analysis.grids import (
    DEFAULT_MARGIN,
    DEFAULT_PROBES,
    DEFAULT_RESOLUTION,
    DEFAULT_SAMPLES,
    check_resolution,
    evaluate_plane,
    evaluate_rows,
    grid_axes,
)
from analysis.interpolation import (
    DEFAULT_POINTS,
    NETWORKS,
    Interpolation,
    PaperLoss,
    check_same_network,
    final_to_final,
    first_to_last,
    interpolation_t,
    paper_loss,
)
from analysis.networks import check_device
from analysis.planes import Plane
from analysis.rerun_log import SURFACE_ASPECT, TIMELINE_NETWORKS, SurfaceScale, height_transform, surface_mesh
from analysis.run import fmt, run_label
from telemetry import Recording, open_recording
from telemetry.files import refuse_existing, replaced_whole
from telemetry.format import APPLICATION_ID

#: How the shared plane's directions are chosen.
CompareDirections = Literal["pca", "hessian"]
COMPARE_DIRECTIONS: tuple[str, ...] = ("pca", "hessian")
#: Each network's surface, in words (tab titles and report headings).
TITLES = dict(TIMELINE_NETWORKS)
#: Each network's surface, in words (tab titles and report headings).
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


@dataclass(frozen=True)
class CompareOptions:
    """What ``landscape compare`` computes.

    Attributes:
        resolution: grid points per axis of every surface, odd (:func:`check_resolution`).
        samples: recorded (state, action, TD target) samples of each run's critic loss.
        probes: recorded probe states of each run's actor loss.
        directions: "pca" (the union of all runs' trajectories) or "hessian" (the first run's).
        points: values of t of each interpolation (0 and 1 added if missed).
        device: "cpu" or "cuda", where the losses are evaluated.
        progress: show a progress bar on stderr.
    """

    resolution: int = DEFAULT_RESOLUTION
    samples: int = DEFAULT_SAMPLES
    probes: int = DEFAULT_PROBES
    directions: CompareDirections = "pca"
    points: int = DEFAULT_POINTS
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        check_resolution(self.resolution)
        check_device(self.device)
        interpolation_t(self.points)
        if self.directions not in COMPARE_DIRECTIONS:
            raise AnalysisError(f"directions must be 'pca' or 'hessian', got {self.directions!r}")
        for name in ("samples", "probes"):
            if getattr(self, name) < 1:
                raise AnalysisError(f"{name} must be positive, got {getattr(self, name)}")


@dataclass
class RunSurface:
    """One run's own paper loss on the shared plane.

    Attributes:
        values: (A, B) the loss at (``alphas[i]``, ``betas[j]``) of the plane's grid; NaN where not finite.
        checkpoint_values: (N_r,) the loss at the run's own checkpoints (the true ones, off the plane).
        plane_values: (N,) the loss at the projection of every run's checkpoints (the heights of every
            trajectory drawn on this surface), in the rows of :attr:`NetworkComparison.run_index`.
        loss: which loss, in words.
        sample_steps: recorded steps of the samples (critic) or probe states (actor).
    """

    values: np.ndarray
    checkpoint_values: np.ndarray
    plane_values: np.ndarray
    loss: str
    sample_steps: np.ndarray

    @property
    def final_loss(self) -> float:
        return float(self.checkpoint_values[-1])


@dataclass
class NetworkComparison:
    """One network of every run on the shared plane.

    Attributes:
        network: "critic" or "actor".
        plane: the shared plane; its ``coords`` and ``residuals`` hold every run's checkpoints, run
            after run (``run_index`` says whose).
        run_index: (N,) the run of each checkpoint row.
        checkpoint_steps: (N,) the recorded step of each.
        alphas, betas: the grid's axes, spanning every run's projected trajectory × (1 + margin).
        margin: that margin.
        surfaces: one per run, its own loss on ``plane``.
        between: (a, b, L(t)) for every pair of runs a < b, final weights to final weights.
        within: per run, first → last checkpoint.
    """

    network: str
    plane: Plane
    run_index: np.ndarray
    checkpoint_steps: np.ndarray
    alphas: np.ndarray
    betas: np.ndarray
    margin: float
    surfaces: list[RunSurface]
    between: list[tuple[int, int, Interpolation]]
    within: list[Interpolation]

    def rows(self, run: int) -> np.ndarray:
        """Indices of ``run``'s checkpoints in ``plane.coords``."""
        return np.flatnonzero(self.run_index == run)


@dataclass
class Comparison:
    """Several runs compared: their files, labels and each network's comparison."""

    paths: list[Path]
    labels: list[str]
    run_ids: list[str]
    options: CompareOptions
    networks: dict[str, NetworkComparison]


# --- the shared plane ------------------------------------------------------------------------------------


def plane_through(origin: np.ndarray, directions: np.ndarray, weights: np.ndarray, kind: str) -> Plane:
    """The plane through ``origin`` along orthonormal ``directions`` (2, D) with the checkpoint rows
    ``weights`` (N, D) projected: coords (w − origin) · directions, residuals ‖d − P d‖ / ‖d‖, and
    the share of the rows' variance along each direction (for a PCA plane: sklearn's ratio)."""
    d = np.asarray(weights, np.float64) - origin
    coords = d @ directions.T
    norm = np.linalg.norm(d, axis=1)
    off = np.linalg.norm(d - coords @ directions, axis=1)
    residuals = np.divide(off, norm, out=np.zeros(len(d)), where=norm > 0)
    total = float(np.var(d, axis=0, ddof=1).sum())
    ratio = np.var(coords, axis=0, ddof=1) / total if total > 0 else np.full(2, np.nan)
    return Plane(np.asarray(origin, np.float64), directions, ratio, coords, residuals, kind=kind)


def shared_pca_plane(weights: Sequence[np.ndarray], paths: Sequence[str] = ()) -> Plane:
    """Trajectory PCA over every run's checkpoint rows (``weights``: one (N_r, D) matrix per run),
    origin = the mean of the runs' final weights (see the module docstring)."""
    union = np.concatenate([np.asarray(w, np.float64) for w in weights])
    origin = np.mean([np.asarray(w[-1], np.float64) for w in weights], axis=0)
    if not np.any(union - union.mean(axis=0)):
        raise AnalysisError(
            f"all {len(union)} checkpoints of {', '.join(map(str, paths)) or 'the runs'} are identical: "
            "the networks never moved and start alike, so there is no plane"
        )
    pca = PCA(n_components=2, svd_solver="full").fit(union - origin)
    directions = pca.components_ / np.linalg.norm(pca.components_, axis=1, keepdims=True)
    return plane_through(origin, directions, union, "pca")


def shared_hessian_plane(
    first: Recording, network: str, weights: Sequence[np.ndarray], options: CompareOptions
) -> Plane:
    """The Hessian plane of the first run's final checkpoint, with every run's checkpoints on it."""
    try:
        from analysis.hessian import hessian_plane
    except ImportError:
        raise AnalysisError("--directions hessian needs analysis.hessian, which this install lacks") from None
    plane = hessian_plane(first, network, samples=options.samples, probes=options.probes)
    return plane_through(plane.origin, plane.directions, np.concatenate(weights), "hessian")


# --- the comparison ---------------------------------------------------------------------------------------


def _unique_labels(recordings: Sequence[Recording]) -> list[str]:
    """Run labels, made unique with the file name (and then a number) where runs share one."""
    labels = [run_label(r) for r in recordings]
    if len(set(labels)) < len(labels):
        labels = [f"{label} ({r.path.stem})" for label, r in zip(labels, recordings)]
    if len(set(labels)) < len(labels):
        labels = [f"{label} #{i + 1}" for i, label in enumerate(labels)]
    return labels


def check_runs(recordings: Sequence[Recording]) -> None:
    """Refuse (:class:`AnalysisError`, one line) fewer than two runs and one run given twice."""
    if len(recordings) < 2:
        raise AnalysisError(f"compare needs at least two recordings, got {len(recordings)}")
    seen: dict[str, Path] = {}
    for rec in recordings:
        if rec.run_id in seen:
            raise AnalysisError(f"{seen[rec.run_id]} and {rec.path} are the same run (run id {rec.run_id})")
        seen[rec.run_id] = rec.path


def compare(recordings: Sequence[Recording], options: CompareOptions | None = None) -> Comparison:
    """Everything ``landscape compare`` shows, for open ``recordings`` (no files written)."""
    from tqdm import tqdm

    options = options or CompareOptions()
    check_runs(recordings)
    paths = [str(r.path) for r in recordings]
    kw = dict(samples=options.samples, probes=options.probes, device=options.device)
    # every run's loss (and checkpoints) per network, shapes checked before any long work
    losses = {n: [paper_loss(r, n, **kw) for r in recordings] for n in NETWORKS}
    for network, judges in losses.items():
        check_same_network(network, paths, [j.checkpoints for j in judges])
    n_runs, n_pairs = len(recordings), len(recordings) * (len(recordings) - 1) // 2
    bar = tqdm(
        total=len(NETWORKS) * (1 + 2 * n_runs + n_pairs),
        desc="comparing",
        unit="step",
        disable=not options.progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    with bar:
        networks = {n: _network(recordings, n, losses[n], options, bar) for n in NETWORKS}
    return Comparison(
        paths=[r.path for r in recordings],
        labels=_unique_labels(recordings),
        run_ids=[r.run_id for r in recordings],
        options=options,
        networks=networks,
    )


def run_surface(
    judge: PaperLoss, plane: Plane, alphas: np.ndarray, betas: np.ndarray, projected: np.ndarray
) -> RunSurface:
    """``judge``'s loss on the grid of ``plane``, at its run's checkpoints, and at the ``projected``
    checkpoints (K, D) of every run: evaluated as the landscapes evaluate theirs."""
    dev = judge.device
    values = evaluate_plane(plane, alphas, betas, judge.loss, device=dev)
    weights = judge.checkpoints.weights

    def at(rows: np.ndarray) -> np.ndarray:
        def chunk(a: int, b: int) -> torch.Tensor:
            return torch.as_tensor(rows[a:b], dtype=torch.float32, device=dev)

        return evaluate_rows(chunk, len(rows), judge.loss)

    finite = np.isfinite(values)
    return RunSurface(
        values=np.where(finite, values, np.nan),
        checkpoint_values=at(weights),
        plane_values=at(projected),
        loss=judge.loss.description,
        sample_steps=judge.sample_steps,
    )


def _network(
    recordings: Sequence[Recording], network: str, judges: list[PaperLoss], options: CompareOptions, bar
) -> NetworkComparison:
    weights = [j.checkpoints.weights for j in judges]
    bar.set_description(f"{network}: plane")
    if options.directions == "hessian":
        plane = shared_hessian_plane(recordings[0], network, weights, options)
    else:
        plane = shared_pca_plane(weights, [j.path for j in judges])
    bar.update()
    alphas, betas = grid_axes(plane.coords, options.resolution, DEFAULT_MARGIN)
    projected = plane.points(plane.coords[:, 0], plane.coords[:, 1])
    surfaces = []
    for judge in judges:
        bar.set_description(f"{network}: surface of {Path(judge.path).name}")
        surfaces.append(run_surface(judge, plane, alphas, betas, projected))
        bar.update()
    t = interpolation_t(options.points)
    between = []
    for a, b in combinations(range(len(recordings)), 2):
        bar.set_description(f"{network}: interpolation {a + 1} → {b + 1}")
        between.append((a, b, final_to_final(judges[a], judges[b], t)))
        bar.update()
    bar.set_description(f"{network}: interpolation within runs")
    within = [first_to_last(j, t) for j in judges]
    bar.update(len(judges))
    return NetworkComparison(
        network=network,
        plane=plane,
        run_index=np.concatenate([np.full(len(w), r) for r, w in enumerate(weights)]),
        checkpoint_steps=np.concatenate([j.checkpoints.steps for j in judges]),
        alphas=alphas,
        betas=betas,
        margin=DEFAULT_MARGIN,
        surfaces=surfaces,
        between=between,
        within=within,
    )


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


# --- report and arrays -----------------------------------------------------------------------------------


def _plane_lines(c: Comparison, net: NetworkComparison) -> list[str]:
    p, n = net.plane, len(net.run_index)
    counts = " + ".join(str(len(net.rows(r))) for r in range(len(c.labels)))
    if p.kind == "pca":
        how = (
            f"PCA of the {n} checkpoints of the {len(c.labels)} runs ({counts}), origin = the mean of the "
            "runs' final weights (mean-centred PCA: the directions do not depend on the origin)"
        )
    else:
        how = (
            f"the top two Hessian eigenvectors of {c.labels[0]}'s final checkpoint (its own loss), origin = "
            f"that checkpoint; the {n} checkpoints of the {len(c.labels)} runs ({counts}) projected onto it"
        )
    ratio = p.explained_variance_ratio
    finals = ", ".join(f"{c.labels[r]} {p.residuals[net.rows(r)[-1]]:.3f}" for r in range(len(c.labels)))
    return [
        f"- plane: {how}",
        f"- variance of all checkpoints along the directions: {ratio[0]:.1%}, {ratio[1]:.1%}",
        f"- off-plane residual ‖d − Pd‖/‖d‖ of each run's final checkpoint: {finals}",
        f"- grid {len(net.alphas)}×{len(net.betas)}, α ∈ ±{net.alphas[-1]:.4g}, β ∈ ±{net.betas[-1]:.4g} "
        f"(weight units; every trajectory's span × {1 + net.margin:.2f})",
    ]


def _network_lines(c: Comparison, net: NetworkComparison) -> list[str]:
    lines = [f"## {TITLES[net.network]}", "", f"- loss: {net.surfaces[0].loss}", *_plane_lines(c, net)]
    lines += [
        "",
        "| surface (whose data) | range on the grid | height shown as | final loss | at its projection |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, surface in enumerate(net.surfaces):
        v, last = surface.values, net.rows(r)[-1]
        lines.append(
            f"| {c.labels[r]} | {fmt(np.nanmin(v))} … {fmt(np.nanmax(v))} (spread "
            f"{fmt(np.nanmax(v) - np.nanmin(v))}) | {height_transform(v)[1]} | "
            f"{fmt(surface.final_loss)} | {fmt(surface.plane_values[last])} |"
        )
    lines += [
        "",
        "Interpolation between final weights, L(t) of (1 − t) w_a + t w_b judged by both runs' data "
        "(½ (L_a + L_b), each on its own samples); barrier = max over t ∈ [0, 1] of L(t) − max(L(0), L(1)):",
        "",
        "| a → b | L(0) | L(1) | barrier | ‖w_b − w_a‖ |",
        "| --- | --- | --- | --- | --- |",
    ]
    for a, b, line in net.between:
        lines.append(
            f"| {c.labels[a]} → {c.labels[b]} | {fmt(line.loss_a)} | {fmt(line.loss_b)} | "
            f"{fmt(line.barrier)} | {fmt(line.distance)} |"
        )
    lines += [
        "",
        "Within each run, first → last checkpoint (its own data):",
        "",
        "| run | steps | L(first) | L(last) | barrier |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, line in enumerate(net.within):
        lines.append(
            f"| {c.labels[r]} | {line.steps[0]}–{line.steps[1]} | {fmt(line.loss_a)} | {fmt(line.loss_b)} | "
            f"{fmt(line.barrier)} |"
        )
    return [*lines, ""]


def report_markdown(c: Comparison) -> str:
    """The comparison's report: the runs, then per network its plane, surfaces and barriers."""
    lines = [
        f"# Comparison of {len(c.labels)} runs",
        "",
        "One plane per network, shared by every run; each run's surface is its own loss on it (its own "
        "samples and TD targets; for the actor its probe states under its own final critic), and every "
        "run's trajectory is drawn on every surface.",
        "",
        "| run | recording | run id | critic match loss (final) | actor loss (final) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r, (label, path, run_id) in enumerate(zip(c.labels, c.paths, c.run_ids)):
        finals = [fmt(c.networks[n].surfaces[r].final_loss) for n in NETWORKS]
        lines.append(f"| {label} | `{path}` | `{run_id}` | {finals[0]} | {finals[1]} |")
    lines.append("")
    for network in NETWORKS:
        lines += _network_lines(c, c.networks[network])
    return "\n".join(lines)


def save_arrays(c: Comparison, path: Path) -> None:
    """The comparison as ``.npz``: the keys of the module docstring's table."""
    arrays = {
        "runs": np.asarray([str(p) for p in c.paths]),
        "labels": np.asarray(c.labels),
        "run_ids": np.asarray(c.run_ids),
    }
    for n, net in c.networks.items():
        p, surfaces = net.plane, net.surfaces
        arrays.update(
            {
                f"{n}_loss": np.asarray(surfaces[0].loss),
                f"{n}_plane_kind": np.asarray(p.kind),
                f"{n}_origin": p.origin,
                f"{n}_directions": p.directions,
                f"{n}_explained_variance_ratio": p.explained_variance_ratio,
                f"{n}_alphas": net.alphas,
                f"{n}_betas": net.betas,
                f"{n}_values": np.stack([surface.values for surface in surfaces]),
                f"{n}_run_index": net.run_index,
                f"{n}_checkpoint_steps": net.checkpoint_steps,
                f"{n}_coords": p.coords,
                f"{n}_residuals": p.residuals,
                f"{n}_checkpoint_values": np.concatenate([s.checkpoint_values for s in surfaces]),
                f"{n}_plane_values": np.stack([s.plane_values for s in surfaces]),
                f"{n}_final_loss": np.array([s.final_loss for s in surfaces]),
                f"{n}_interp_t": net.within[0].t,
                f"{n}_between_pairs": np.array([(a, b) for a, b, _ in net.between], dtype=np.int64),
                f"{n}_between_values": np.stack([line.values for _, _, line in net.between]),
                f"{n}_between_barrier": np.array([line.barrier for _, _, line in net.between]),
                f"{n}_between_distance": np.array([line.distance for _, _, line in net.between]),
                f"{n}_within_values": np.stack([line.values for line in net.within]),
                f"{n}_within_barrier": np.array([line.barrier for line in net.within]),
            }
        )
    np.savez_compressed(path, **arrays)


# --- files -----------------------------------------------------------------------------------------------


def output_paths(out: str | Path) -> tuple[Path, Path, Path]:
    """OUT.rrd, OUT.npz, OUT.md."""
    out = Path(out)
    return out, out.with_suffix(".npz"), out.with_suffix(".md")


def compare_files(
    runs: Sequence[str | Path], out: str | Path, options: CompareOptions | None = None, *, force: bool = False
) -> tuple[Comparison, Path]:
    """``landscape compare``: write OUT.rrd, OUT.npz and OUT.md for the recordings ``runs``; returns
    the comparison and the .rrd path. Refuses, before any work, to replace an existing output
    unless ``force``, and ever to write over one of the recordings."""
    options = options or CompareOptions()
    runs = [Path(r) for r in runs]
    outputs = output_paths(out)
    inputs = {r.resolve() for r in runs}
    for path in outputs:
        if path.resolve() in inputs:
            raise AnalysisError(f"{path}: is one of the recordings being compared; choose another -o")
        refuse_existing(path, force)
    with contextlib.ExitStack() as stack:
        recordings = [stack.enter_context(open_recording(r)) for r in runs]
        result = compare(recordings, options)
    rrd, npz, md = outputs
    recording_id = str(uuid.uuid5(uuid.NAMESPACE_URL, "rl-landscape/compare/" + "/".join(result.run_ids)))
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    markdown = report_markdown(result)
    with replaced_whole(rrd) as tmp:  # an interrupted comparison leaves no half file
        rec.save(str(tmp), default_blueprint=compare_blueprint(result))
        for net in result.networks.values():
            log_network(rec, result, net)
        rec.log("report", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)
        rec.flush()
        rec.disconnect()
    save_arrays(result, npz)
    md.write_text(markdown)
    return result, rrd


# --- command line ----------------------------------------------------------------------------------------


def add_compare(sub: argparse._SubParsersAction):
    from analysis.cli import add_grid_options, add_output_options
    from landscape_args import positive_int

    p = sub.add_parser(
        "compare",
        help="several runs on one plane: surfaces, trajectories and interpolation barriers, as an .rrd",
        description="Put the runs RUN.mcap ... on one plane per network (PCA over all their checkpoints, "
        "or the first run's Hessian plane), draw every run's loss surface with every trajectory on it, "
        "and interpolate between the runs' final weights; write OUT.rrd, OUT.npz and OUT.md. The runs' "
        "networks must have the same shapes.",
    )
    p.add_argument("runs", type=Path, nargs="+", metavar="RUN.mcap", help="two or more recordings")
    p.add_argument("-o", "--output", type=Path, required=True, help="output .rrd (.npz and .md beside it)")
    add_grid_options(p, " per run")
    p.add_argument(
        "--directions",
        choices=COMPARE_DIRECTIONS,
        default="pca",
        help="pca: PCA over every run's checkpoints (default); hessian: the first run's top two Hessian "
        "eigenvectors at its final checkpoint",
    )
    p.add_argument(
        "--points",
        type=positive_int,
        default=DEFAULT_POINTS,
        help=f"values of t in [-0.25, 1.25] per interpolation (default {DEFAULT_POINTS})",
    )
    add_output_options(p)
    return run_compare


def run_compare(args: argparse.Namespace) -> int:
    import time

    options = CompareOptions(
        resolution=args.resolution,
        samples=args.samples,
        probes=args.probes,
        directions=args.directions,
        points=args.points,
        device=args.device,
        progress=not args.no_progress,
    )
    t0 = time.perf_counter()
    result, out = compare_files(args.runs, args.output, options, force=args.force)
    print(f"compared {len(result.paths)} runs in {time.perf_counter() - t0:.1f} s")
    for network, net in result.networks.items():
        barriers = ", ".join(
            f"{result.labels[a]} → {result.labels[b]} {fmt(line.barrier)}" for a, b, line in net.between
        )
        print(f"  {TITLES[network].lower():<18} interpolation barrier: {barriers}")
    rrd, npz, md = output_paths(out)
    print(f"wrote {rrd}, {npz}, {md}")
    print(f"open with: rerun {rrd}")
    return 0
