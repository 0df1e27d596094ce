"""Planes through weight space: trajectory PCA (Li et al. 2018) and filter-normalised random planes.

* Trajectory PCA: rows d_i = w_i − w_final for every checkpoint, centred PCA (sklearn), unit
  directions; checkpoint coordinates d_i · δ, d_i · η, so the final checkpoint sits at (0, 0).
* Random planes: Gaussian directions, each output row of each weight matrix scaled to the norm of the
  same row of the reference weights, biases zeroed; the only plane a network that never moved has.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch

from analysis.errors import AnalysisError
from analysis.networks import MLPSpec
from analysis.recorded import MIN_CHECKPOINTS, Checkpoints

#: How a plane's directions are chosen.
PlaneKind = Literal["pca", "random", "hessian"]  # "hessian": analysis.hessian.hessian_plane
PLANE_KINDS: tuple[str, ...] = ("pca", "random")
#: Guards the filter normalisation of a random direction against an all-zero row.
_NORM_FLOOR = 1e-10


@dataclass
class Plane:
    """A 2-D plane through weight space and the checkpoints projected onto it."""

    origin: np.ndarray  # (D,)
    directions: np.ndarray  # (2, D); unit rows for PCA, filter-normalised rows for random planes
    explained_variance_ratio: np.ndarray  # (2,); NaN for a random plane (it explains nothing)
    coords: np.ndarray  # (N, 2): d_i · direction
    residuals: np.ndarray  # (N,): ‖d − P d‖ / ‖d‖ (0 where d = 0; NaN for a random plane)
    kind: PlaneKind = "pca"

    def points(self, alphas: np.ndarray, betas: np.ndarray) -> np.ndarray:
        """Weights at (alpha_k, beta_k) pairs, each built fresh: origin + α δ + β η, float64 (K, D)."""
        return self.origin[None] + alphas[:, None] * self.directions[0] + betas[:, None] * self.directions[1]


def _project(d: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    coords = d @ directions.T
    off = d - coords @ directions
    norm = np.linalg.norm(d, axis=1)
    residuals = np.divide(np.linalg.norm(off, axis=1), norm, out=np.zeros(len(d)), where=norm > 0)
    return coords, residuals


def projected(plane: Plane, vectors: np.ndarray) -> Plane:
    """``plane`` (its origin and directions) with ``vectors`` (N, D) projected onto it as its checkpoints."""
    d = np.asarray(vectors, np.float64) - plane.origin
    if plane.kind == "random":  # directions neither unit nor orthogonal: as :func:`random_plane`
        coords = d @ plane.directions.T / (plane.directions**2).sum(1)
        residuals = np.full(len(d), np.nan)
    else:
        coords, residuals = _project(d, plane.directions)
    return replace(plane, coords=coords, residuals=residuals)


def _check_count(n: int) -> None:
    if n < MIN_CHECKPOINTS:
        raise AnalysisError(f"need at least {MIN_CHECKPOINTS} checkpoints for a PCA plane, got {n}")


def pca_plane(vectors: np.ndarray, origin: Literal["final", "mean"] = "final") -> Plane:
    """Trajectory PCA plane of checkpoint rows ``vectors`` (N, D), N >= 3.

    ``origin="final"`` (Li et al.): rows w_i − w_final, origin w_final; ``"mean"``: rows w_i − mean.
    """
    w = np.asarray(vectors, dtype=np.float64)
    if w.ndim != 2:
        raise AnalysisError(f"checkpoints must be rows of a matrix, got shape {w.shape}")
    _check_count(len(w))
    if origin not in ("final", "mean"):
        raise AnalysisError(f"origin must be 'final' or 'mean', got {origin!r}")
    base = w[-1] if origin == "final" else w.mean(axis=0)
    d = w - base
    if not np.any(d - d.mean(axis=0)):
        raise AnalysisError(f"all {len(w)} checkpoints are identical: the network never moved (frozen?)")
    from sklearn.decomposition import PCA  # imported where used: it takes seconds

    pca = PCA(n_components=2, svd_solver="full").fit(d)
    directions = pca.components_ / np.linalg.norm(pca.components_, axis=1, keepdims=True)
    coords, residuals = _project(d, directions)
    return Plane(base, directions, pca.explained_variance_ratio_.copy(), coords, residuals)


def streaming_pca_plane(batches: Iterator[np.ndarray], final: np.ndarray) -> Plane:
    """The same plane (``origin="final"``) from batches of rows, in O(D²) memory: accumulates the
    mean and scatter matrix of d_i = w_i − w_final, then takes the top two eigenvectors."""
    from scipy.sparse.linalg import eigsh

    final = np.asarray(final, dtype=np.float64)
    dim = final.size
    total, scatter, n = np.zeros(dim), np.zeros((dim, dim)), 0
    for batch in batches:
        d = np.asarray(batch, dtype=np.float64) - final
        total += d.sum(axis=0)
        scatter += d.T @ d
        n += len(d)
    _check_count(n)
    mean = total / n
    cov = (scatter - n * np.outer(mean, mean)) / (n - 1)
    values, vectors = eigsh(cov, k=2, which="LA")
    order = np.argsort(values)[::-1]
    directions = vectors[:, order].T
    # sklearn's sign convention (svd_flip): the largest-|.| entry of each direction is positive
    signs = np.sign(directions[np.arange(2), np.argmax(np.abs(directions), axis=1)])
    directions *= signs[:, None]
    ratio = values[order] / np.trace(cov)
    return Plane(final, directions, ratio, np.zeros((0, 2)), np.zeros(0))


def random_plane(reference: np.ndarray, spec: MLPSpec, seed: int, vectors: np.ndarray | None = None) -> Plane:
    """Filter-normalised random directions (Li et al.): Gaussian, each output row of each weight
    matrix scaled to the norm of the same row of ``reference``; biases zeroed. Where that leaves a
    direction all zero (a reference whose every weight is 0, e.g. a linear actor that never moved),
    the Gaussian draw itself, scaled to unit norm, is the direction. ``vectors`` (N, D), if given,
    are projected onto the plane."""
    rng = np.random.default_rng(seed)
    ref = torch.as_tensor(np.asarray(reference, dtype=np.float32))[None]
    directions = []
    for _ in range(2):
        d = torch.as_tensor(rng.standard_normal(ref.shape[1]).astype(np.float32))[None]
        raw = d[0].double().numpy().copy()
        for (part_d, weight), (part_r, _) in zip(spec.filters(d), spec.filters(ref)):
            if weight:
                part_d.mul_(
                    part_r.norm(dim=2, keepdim=True) / (part_d.norm(dim=2, keepdim=True) + _NORM_FLOOR)
                )
            else:
                part_d.zero_()
        direction = d[0].double().numpy()
        directions.append(direction if np.any(direction) else raw / np.linalg.norm(raw))
    directions = np.stack(directions)
    if vectors is not None:
        coords = (np.asarray(vectors, np.float64) - reference) @ directions.T / (directions**2).sum(1)
    else:
        coords = np.zeros((0, 2))
    return Plane(
        np.asarray(reference, np.float64),
        directions,
        np.full(2, np.nan),
        coords,
        np.full(len(coords), np.nan),
        kind="random",
    )


def check_plane_kind(directions: str) -> str:
    if directions not in PLANE_KINDS:
        raise AnalysisError(f"directions must be 'pca' or 'random', got {directions!r}")
    return directions


def trajectory_plane(ckpt: Checkpoints, *, directions: PlaneKind, seed: int) -> Plane:
    """The plane of a checkpoint trajectory: PCA (random if the network never moved) or random."""
    if check_plane_kind(directions) == "pca" and ckpt.moved:
        return pca_plane(ckpt.weights)
    # e.g. an actor frozen for the whole run: no trajectory to take PCA of
    return random_plane(ckpt.weights[-1], ckpt.spec, seed, ckpt.weights)
