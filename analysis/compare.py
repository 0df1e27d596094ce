"""Several runs on one plane per network: their surfaces, trajectories and the interpolation
barriers between them (``landscape compare`` writes them as OUT.rrd, OUT.npz and OUT.md).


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
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from analysis import budgets
from analysis.defaults import COMPARE_DIRECTIONS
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
from analysis.run import check_networks, recorded_networks, run_label
from telemetry import Recording

#: How the shared plane's directions are chosen.
CompareDirections = Literal["pca", "hessian"]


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
        max_memory, max_flops: the budgets of :class:`analysis.run.AnalysisOptions`.
    """

    resolution: int = DEFAULT_RESOLUTION
    samples: int = DEFAULT_SAMPLES
    probes: int = DEFAULT_PROBES
    directions: CompareDirections = "pca"
    points: int = DEFAULT_POINTS
    device: str = "cpu"
    progress: bool = True
    max_memory: int | None = None
    max_flops: float = budgets.DEFAULT_FLOPS

    def __post_init__(self) -> None:
        check_resolution(self.resolution)
        self.budget  # noqa: B018 (checks both limits)
        check_device(self.device)
        interpolation_t(self.points)
        if self.directions not in COMPARE_DIRECTIONS:
            raise AnalysisError(f"directions must be 'pca' or 'hessian', got {self.directions!r}")
        for name in ("samples", "probes"):
            if getattr(self, name) < 1:
                raise AnalysisError(f"{name} must be positive, got {getattr(self, name)}")

    @property
    def budget(self) -> budgets.Budget:
        return budgets.Budget.of(self.max_memory, self.max_flops)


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
    from sklearn.decomposition import PCA  # imported where used: it takes seconds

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
    options = options or CompareOptions()
    check_runs(recordings)
    with budgets.applied(options.budget):
        check_compare_budget(recordings, options)
        return _compare(recordings, options)


def compare_work(recordings: Sequence[Recording], options: CompareOptions, networks: Sequence[dict]) -> float:
    """The floating-point operations of :func:`compare`, estimated as :func:`analysis.run.analysis_work`
    estimates an analysis's: every run's loss on the grid, at every run's checkpoints and along the
    interpolations, on its samples (``networks``: each run's :func:`analysis.run.recorded_networks`)."""
    rows, cols = check_resolution(options.resolution)
    pairs = len(recordings) - 1
    work = 0.0
    for rec, nets in zip(recordings, networks):
        critic, actor = nets["critic"], nets["actor"]
        checkpoints = sum(rec.vector_count(n) or 0 for n in NETWORKS) * len(recordings)
        points = rows * cols + options.points * pairs + checkpoints
        work += points * (options.samples * critic.flops_per_sample
                          + options.probes * (actor.flops_per_sample + critic.flops_per_sample))  # fmt: skip
    return work


def check_compare_budget(recordings: Sequence[Recording], options: CompareOptions) -> None:
    """Refuse, before any work, a comparison above the compute or memory budget."""
    networks = []
    for rec in recordings:
        if any(network not in rec.vector_streams for network in NETWORKS):
            return  # the losses refuse it, naming the streams there are
        networks.append(recorded_networks(rec, "critic", 0))
        check_networks(rec, networks[-1], "critic", max(options.samples, options.probes))
    work = compare_work(recordings, options, networks)
    budgets.check_work(work, ", ".join(str(r.path) for r in recordings))


def _compare(recordings: Sequence[Recording], options: CompareOptions) -> Comparison:
    from tqdm import tqdm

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
