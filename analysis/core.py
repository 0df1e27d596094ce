"""Loss landscapes and trajectories from recordings (paper Section 2.2, Table 1).

Everything here reads a :class:`telemetry.Recording`; networks are rebuilt from the parameter layout
recorded beside each vector stream, so analysis needs no live trainer and no import of ``agents``.

Numerics (after Li et al. 2018 and the pitfalls of its reference implementations):
* Trajectory PCA: rows d_i = w_i − w_final for every checkpoint, centred PCA (sklearn), unit
  directions; checkpoint coordinates d_i · δ, d_i · η, so the final checkpoint sits at (0, 0).
* Grids: odd sizes centred on the origin, spans from the projected trajectory times (1 + margin),
  ``values[i, j]`` at ``(alphas[i], betas[j])`` (``indexing='ij'``), every point built fresh as
  origin + α δ + β η, non-finite values kept as NaN with a ``finite`` mask (nothing is "not computed").
* Grid evaluation is batched over grid points and samples in torch, chunked to a memory budget.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import torch
from sklearn.decomposition import PCA

from telemetry import Recording

# Activation bytes per chunk of grid points. With reused buffers (``Workspace``) larger chunks only cut
# per-call overhead until the chunk stops fitting the caches; 32 MB measured best on 2-core machines.
GRID_MEMORY_BUDGET = 32 * 2**20


class AnalysisError(ValueError):
    """A recording or an option that the analysis cannot work with (one clear line)."""


# --- networks rebuilt from recorded layouts --------------------------------------------------------


@dataclass(frozen=True)
class MLPSpec:
    """A tanh MLP as the recorded layout describes it (torch ``nn.Linear`` weight convention)."""

    sizes: list[int]
    output_activation: str
    output_scale: float
    input_scale: np.ndarray  # multiplies the input features

    @classmethod
    def from_layout(cls, layout: dict) -> MLPSpec:
        try:
            mlp = layout["mlp"]
            sizes = [int(s) for s in mlp["sizes"]]
            if mlp.get("activation", "tanh") != "tanh":
                raise AnalysisError(f"unsupported activation {mlp['activation']!r}")
            scale = np.asarray(mlp.get("input_scale", [1.0] * sizes[0]), dtype=np.float32)
            spec = cls(
                sizes, mlp.get("output_activation", "identity"), float(mlp.get("output_scale", 1.0)), scale
            )
        except (KeyError, TypeError) as exc:
            raise AnalysisError(f"vector layout does not describe an MLP ({exc})") from None
        if spec.num_params != int(layout.get("dim", spec.num_params)):
            raise AnalysisError("vector layout sizes do not add up to the vector's dimension")
        return spec

    @property
    def num_params(self) -> int:
        return sum(o * i + o for i, o in zip(self.sizes[:-1], self.sizes[1:]))

    def layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight (G, out, in), bias (G, 1, out)) views of stacked flat vectors (G, P)."""
        out, offset, g = [], 0, flat.shape[0]
        for i, o in zip(self.sizes[:-1], self.sizes[1:]):
            w = flat[:, offset : offset + o * i].view(g, o, i)
            offset += o * i
            out.append((w, flat[:, offset : offset + o].view(g, 1, o)))
            offset += o
        return out

    def forward(
        self, flat: torch.Tensor, inputs: torch.Tensor, workspace: Workspace | None = None
    ) -> torch.Tensor:
        """Outputs (G, S, out) of G networks (rows of ``flat``) on S inputs (S, in) or (G, S, in).

        With a ``workspace`` the hidden activations land in its reused buffers, so the result is
        only valid until the next call with the same workspace."""
        ws = workspace if workspace is not None else Workspace()
        g = flat.shape[0]
        h = inputs * torch.as_tensor(self.input_scale, dtype=inputs.dtype, device=inputs.device)
        layers = self.layers(flat)
        for n, (w, b) in enumerate(layers):
            key, width = (id(self), n), w.shape[1]
            if h.dim() == 2:  # shared inputs: one broadcast matmul over [h, 1] that adds the bias too
                h = torch.cat([h, h.new_ones(len(h), 1)], dim=1)
                h = torch.matmul(
                    h,
                    torch.cat([w, b.transpose(1, 2)], dim=2).transpose(1, 2),
                    out=ws.take(key, (g, len(h), width), h),
                )
            elif width == 1:  # a batched GEMV runs ~2.5x faster as w (1, in) @ hᵀ (in, S)
                s = h.shape[1]
                h = torch.baddbmm(b, w, h.expand(g, s, -1).transpose(1, 2), out=ws.take(key, (g, 1, s), h))
                h = h.transpose(1, 2)
            else:
                s = h.shape[1]
                h = torch.baddbmm(
                    b, h.expand(g, s, -1), w.transpose(1, 2), out=ws.take(key, (g, s, width), h)
                )
            if n < len(layers) - 1:
                h.tanh_()
        if self.output_activation == "tanh":
            h.tanh_()
        return h * self.output_scale if self.output_scale != 1.0 else h


class Workspace:
    """Activation buffers reused from one chunk of grid points to the next: fresh multi-megabyte
    tensors per chunk cost page faults that take about as long as the matmuls themselves."""

    def __init__(self) -> None:
        self._buffers: dict = {}

    def take(self, key, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        n = math.prod(shape)
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < n or buf.dtype != like.dtype or buf.device != like.device:
            buf = self._buffers[key] = torch.empty(n, dtype=like.dtype, device=like.device)
        return buf[:n].view(shape)


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise AnalysisError("--device cuda: no CUDA device is available")
    if name not in ("cpu", "cuda"):
        raise AnalysisError(f"unknown device {name!r} (cpu or cuda)")
    return torch.device(name)


# --- PCA planes --------------------------------------------------------------------------------------


@dataclass
class Plane:
    """A 2-D plane through weight space and the checkpoints projected onto it."""

    origin: np.ndarray  # (D,)
    directions: np.ndarray  # (2, D), unit rows
    explained_variance_ratio: np.ndarray  # (2,)
    coords: np.ndarray  # (N, 2): d_i · direction
    residuals: np.ndarray  # (N,): ‖d − P d‖ / ‖d‖ (0 where d = 0)
    kind: str = "pca"

    def points(self, alphas: np.ndarray, betas: np.ndarray) -> np.ndarray:
        """Weights at (alpha_k, beta_k) pairs, each built fresh: origin + α δ + β η, float64 (K, D)."""
        return self.origin[None] + alphas[:, None] * self.directions[0] + betas[:, None] * self.directions[1]


def _project(d: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    coords = d @ directions.T
    off = d - coords @ directions
    norm = np.linalg.norm(d, axis=1)
    residuals = np.divide(np.linalg.norm(off, axis=1), norm, out=np.zeros(len(d)), where=norm > 0)
    return coords, residuals


def pca_plane(vectors: np.ndarray, origin: str = "final") -> Plane:
    """Trajectory PCA plane of checkpoint rows ``vectors`` (N, D), N >= 3.

    ``origin="final"`` (Li et al.): rows w_i − w_final, origin w_final; ``"mean"``: rows w_i − mean.
    """
    w = np.asarray(vectors, dtype=np.float64)
    if w.ndim != 2 or len(w) < 3:
        raise AnalysisError(f"need at least 3 checkpoints for a PCA plane, got {len(w)}")
    if origin not in ("final", "mean"):
        raise AnalysisError(f"origin must be 'final' or 'mean', got {origin!r}")
    base = w[-1] if origin == "final" else w.mean(axis=0)
    d = w - base
    if not np.any(d - d.mean(axis=0)):
        raise AnalysisError(f"all {len(w)} checkpoints are identical: the network never moved (frozen?)")
    pca = PCA(n_components=2, svd_solver="full").fit(d)
    directions = pca.components_ / np.linalg.norm(pca.components_, axis=1, keepdims=True)
    coords, residuals = _project(d, directions)
    return Plane(base, directions, pca.explained_variance_ratio_.copy(), coords, residuals)


def streaming_pca_plane(batches: Iterator[np.ndarray], final: np.ndarray) -> Plane:
    """The same plane (``origin="final"``) from batches of rows, in O(D²) memory: accumulates the
    mean and scatter matrix of d_i = w_i − w_final, then takes the top two eigenvectors."""
    final = np.asarray(final, dtype=np.float64)
    dim = final.size
    total, scatter, n = np.zeros(dim), np.zeros((dim, dim)), 0
    for batch in batches:
        d = np.asarray(batch, dtype=np.float64) - final
        total += d.sum(axis=0)
        scatter += d.T @ d
        n += len(d)
    if n < 3:
        raise AnalysisError(f"need at least 3 checkpoints for a PCA plane, got {n}")
    mean = total / n
    cov = (scatter - n * np.outer(mean, mean)) / (n - 1)
    from scipy.sparse.linalg import eigsh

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
    matrix scaled to the norm of the same row of ``reference``; biases zeroed."""
    rng = np.random.default_rng(seed)
    ref = torch.as_tensor(np.asarray(reference, dtype=np.float32))[None]
    directions = []
    for _ in range(2):
        d = torch.as_tensor(rng.standard_normal(ref.shape[1]).astype(np.float32))[None]
        for (w_d, b_d), (w_r, _) in zip(spec.layers(d), spec.layers(ref)):
            w_d.mul_(w_r.norm(dim=2, keepdim=True) / (w_d.norm(dim=2, keepdim=True) + 1e-10))
            b_d.zero_()
        directions.append(d[0].double().numpy())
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


# --- grids -------------------------------------------------------------------------------------------


@dataclass
class Landscape:
    """A loss surface on a plane: ``values[i, j]`` is the loss at ``(alphas[i], betas[j])``."""

    name: str
    alphas: np.ndarray
    betas: np.ndarray
    values: np.ndarray  # (A, B) float64; NaN where the loss is not finite
    finite: np.ndarray  # (A, B) bool
    plane: Plane
    checkpoint_steps: np.ndarray
    checkpoint_values: np.ndarray  # the true loss at each recorded checkpoint
    checkpoint_plane_values: np.ndarray  # the loss at each checkpoint's projection onto the plane
    sample_steps: np.ndarray  # recorded steps that supplied the samples / probe states
    info: dict = field(default_factory=dict)


def grid_axes(
    coords: np.ndarray, resolution: int | tuple[int, int], margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Odd-sized axes centred on 0 spanning the projected trajectory times (1 + margin)."""
    res = (resolution, resolution) if isinstance(resolution, int) else tuple(resolution)
    for r in res:
        if r < 3 or r % 2 == 0:
            raise AnalysisError(f"grid size must be odd and >= 3 so the origin is a grid point, got {r}")
    axes = []
    for k, r in enumerate(res):
        span = float(np.max(np.abs(coords[:, k]))) if len(coords) else 0.0
        span = (span if span > 0 else 1.0) * (1.0 + margin)
        axes.append(np.linspace(-span, span, r))
        axes[-1][r // 2] = 0.0  # exactly
    return axes[0], axes[1]


def evaluate_plane(
    plane: Plane,
    alphas: np.ndarray,
    betas: np.ndarray,
    loss_fn,
    *,
    device: torch.device,
    point_bytes: int,
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> np.ndarray:
    """``loss_fn(weights (G, D) float32 tensor) -> (G,)`` on every (α, β) of the grid, in chunks
    sized so that one chunk's activations (``point_bytes`` per grid point) fit ``memory_budget``."""
    aa, bb = np.meshgrid(alphas, betas, indexing="ij")
    coords = torch.as_tensor(np.stack([aa.ravel(), bb.ravel()], axis=1), dtype=torch.float64, device=device)
    origin = torch.as_tensor(plane.origin, dtype=torch.float64, device=device)
    dirs = torch.as_tensor(plane.directions, dtype=torch.float64, device=device)

    def grid_points(start: int, stop: int) -> torch.Tensor:  # origin + α δ + β η, fresh, in float64
        return torch.addmm(origin, coords[start:stop], dirs).float()

    return evaluate_rows(
        grid_points, len(coords), loss_fn, point_bytes=point_bytes, memory_budget=memory_budget
    ).reshape(aa.shape)


def grid_chunk(point_bytes: int, memory_budget: int = GRID_MEMORY_BUDGET) -> int:
    """Rows of weights per batched call so that their activations fit ``memory_budget``."""
    return max(1, memory_budget // max(point_bytes, 1))


def evaluate_rows(
    rows, n: int, loss_fn, *, point_bytes: int, memory_budget: int = GRID_MEMORY_BUDGET
) -> np.ndarray:
    """``loss_fn`` on ``rows(start, stop)`` (a (G, D) float32 weight tensor) for all ``n`` rows, in
    chunks of :func:`grid_chunk` rows."""
    chunk = grid_chunk(point_bytes, memory_budget)
    out = np.empty(n)
    with torch.no_grad():
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            out[start:stop] = loss_fn(rows(start, stop)).double().cpu().numpy()
    return out


@dataclass
class WeightLoss:
    """A loss over rows of a (G, D) float32 weight tensor, returning (G,), and the activation bytes
    one row costs to evaluate (what chunking to a memory budget needs to know)."""

    fn: Callable[[torch.Tensor], torch.Tensor]
    point_bytes: int

    def __call__(self, weights: torch.Tensor) -> torch.Tensor:
        return self.fn(weights)


def critic_match_loss(spec: MLPSpec, inputs: torch.Tensor, targets: torch.Tensor) -> WeightLoss:
    """L(w) = mean_t (J(x_t, u_t; w) − y_t)² for each row w of a (G, D) critic-weight tensor, on the
    (state, action) ``inputs`` (S, 10) and recorded TD ``targets`` (S,)."""
    workspace = Workspace()

    def loss(weights: torch.Tensor) -> torch.Tensor:
        return (spec.forward(weights, inputs, workspace)[..., 0] - targets).square_().mean(dim=1)

    return WeightLoss(loss, 4 * len(inputs) * sum(spec.sizes[1:]))


def actor_loss(spec: MLPSpec, states: torch.Tensor, critic_spec: MLPSpec, critic: torch.Tensor) -> WeightLoss:
    """L(w) = mean_x Ĵ(x, π_w(x)) for each row w of a (G, D) actor-weight tensor, on probe ``states``
    (S, 7), under one frozen ``critic`` weight row (1, D_c)."""
    workspace = Workspace()

    def loss(weights: torch.Tensor) -> torch.Tensor:
        actions = spec.forward(weights, states, workspace)  # (G, S, 3)
        z = torch.cat([states.expand(len(weights), *states.shape), actions], dim=-1)
        g, s = z.shape[:2]
        values = critic_spec.forward(critic, z.reshape(1, g * s, -1), workspace)
        return values[0, :, 0].view(g, s).mean(dim=1)

    return WeightLoss(loss, 4 * len(states) * (sum(spec.sizes[1:]) + sum(critic_spec.sizes)))


def _spread(n_total: int, n: int) -> np.ndarray:
    """``n`` indices spread evenly over ``range(n_total)``, first and last included."""
    if n_total == 0:
        raise AnalysisError("the recording holds no training steps")
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(np.int64))


def _vectors(recording: Recording, name: str) -> tuple[np.ndarray, np.ndarray, MLPSpec]:
    if name not in recording.vector_streams:
        raise AnalysisError(
            f"{recording.path}: the recording has no {name!r} weight vectors "
            f"(vector streams: {sorted(recording.vector_streams) or 'none'})"
        )
    steps, matrix = recording.vectors(name)
    if len(steps) < 3:
        raise AnalysisError(f"{recording.path}: only {len(steps)} {name!r} checkpoints; need at least 3")
    return steps, matrix, MLPSpec.from_layout(recording.layouts[name])


def _train(recording: Recording) -> dict[str, np.ndarray]:
    if "train" not in recording.step_streams:
        raise AnalysisError(f"{recording.path}: no 'train' step stream")
    return recording.scalars("train")


def _moves(vectors: np.ndarray) -> bool:
    return bool(np.any(vectors != vectors[-1]))


def _make_plane(vectors, spec, directions: str, seed: int) -> Plane:
    if directions == "pca":
        if not _moves(vectors):  # e.g. an actor frozen for the whole run: no trajectory to take PCA of
            return random_plane(vectors[-1], spec, seed, vectors)
        return pca_plane(vectors)
    if directions == "random":
        return random_plane(vectors[-1], spec, seed, vectors)
    raise AnalysisError(f"directions must be 'pca' or 'random', got {directions!r}")


def critic_landscape(
    recording: Recording,
    *,
    resolution: int | tuple[int, int] = 51,
    samples: int = 2048,
    margin: float = 0.25,
    directions: str = "pca",
    seed: int = 0,
    device: str = "cpu",
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Landscape:
    """Critic match loss L(α, β) = mean_t (J(x_t, u_t; w_r + αδ + βη) − y_t)² on the plane of the
    recorded critic weights, with ``samples`` recorded (state, action, TD target) triples spread
    evenly over the whole run (default 2048)."""
    dev = _device(device)
    steps, matrix, spec = _vectors(recording, "critic")
    train = _train(recording)
    idx = _spread(len(train["step"]), samples)
    inputs = torch.as_tensor(
        np.concatenate([train["state"][idx], train["action"][idx]], axis=1), dtype=torch.float32, device=dev
    )
    targets = torch.as_tensor(train["td_target"][idx], dtype=torch.float32, device=dev)
    return _landscape(
        "critic_match_loss",
        recording,
        steps,
        matrix,
        spec,
        critic_match_loss(spec, inputs, targets),
        train["step"][idx],
        resolution,
        margin,
        directions,
        seed,
        dev,
        memory_budget,
    )


def actor_landscape(
    recording: Recording,
    *,
    resolution: int | tuple[int, int] = 51,
    probes: int = 512,
    margin: float = 0.25,
    directions: str = "pca",
    seed: int = 0,
    device: str = "cpu",
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Landscape:
    """Actor loss L(w_a) = mean_{x in D} Ĵ(x, π_{w_a}(x)) with the final recorded critic frozen, on the
    plane of the recorded actor weights; D is ``probes`` recorded states spread over the run."""
    dev = _device(device)
    steps, matrix, spec = _vectors(recording, "actor")
    _, critics, critic_spec = _vectors(recording, "critic")
    critic = torch.as_tensor(critics[-1:], device=dev)
    train = _train(recording)
    idx = _spread(len(train["step"]), probes)
    states = torch.as_tensor(train["state"][idx], dtype=torch.float32, device=dev)
    return _landscape(
        "actor_loss",
        recording,
        steps,
        matrix,
        spec,
        actor_loss(spec, states, critic_spec, critic),
        train["step"][idx],
        resolution,
        margin,
        directions,
        seed,
        dev,
        memory_budget,
    )


def _landscape(
    name,
    recording,
    steps,
    matrix,
    spec,
    loss,
    sample_steps,
    resolution,
    margin,
    directions,
    seed,
    dev,
    memory_budget,
) -> Landscape:
    plane = _make_plane(matrix, spec, directions, seed)
    alphas, betas = grid_axes(plane.coords, resolution, margin)
    values = evaluate_plane(
        plane, alphas, betas, loss, device=dev, point_bytes=loss.point_bytes, memory_budget=memory_budget
    )
    chunking = dict(point_bytes=loss.point_bytes, memory_budget=memory_budget)
    true = evaluate_rows(lambda a, b: torch.as_tensor(matrix[a:b], device=dev), len(matrix), loss, **chunking)
    projected = plane.points(plane.coords[:, 0], plane.coords[:, 1])
    on_plane = evaluate_rows(
        lambda a, b: torch.as_tensor(projected[a:b], dtype=torch.float32, device=dev),
        len(projected),
        loss,
        **chunking,
    )
    finite = np.isfinite(values)
    values = np.where(finite, values, np.nan)
    if plane.kind != directions:
        directions = f"{plane.kind} (the {len(matrix)} checkpoints never moved, so PCA has no plane)"
    return Landscape(
        name,
        alphas,
        betas,
        values,
        finite,
        plane,
        steps,
        true,
        on_plane,
        np.asarray(sample_steps),
        info={
            "samples": len(sample_steps),
            "directions": directions,
            "margin": margin,
            "device": str(dev),
            "run_id": recording.run_id,
        },
    )


# --- indices of a landscape ------------------------------------------------------------------------------


def landscape_indices(land: Landscape, *, radius: float = 0.1, basin_level: float = 0.1) -> dict[str, float]:
    """Quantitative indices of a surface around its origin.

    * ``sharpness``: (max of L within ``radius`` × span of the origin − L(0)) / (1 + |L(0)|)
      (Keskar et al.'s ε-sharpness on the plane).
    * ``curvature_alpha``/``_beta``: central second differences of L at the origin along each axis
      (per squared weight unit); ``anisotropy``: their ratio, larger over smaller (by magnitude).
    * ``basin_fraction``: share of the grid with L ≤ L_min + ``basin_level`` (L_max − L_min);
      ``basin_area``: the same in squared weight units.
    """
    a, b, v = land.alphas, land.betas, land.values
    ia, ib = len(a) // 2, len(b) // 2
    centre = v[ia, ib]
    near = (np.abs(a)[:, None] <= radius * a[-1]) & (np.abs(b)[None, :] <= radius * b[-1])
    sharp = (np.nanmax(np.where(near, v, np.nan)) - centre) / (1 + abs(centre))
    ha, hb = a[ia + 1] - a[ia], b[ib + 1] - b[ib]
    ca = (v[ia + 1, ib] - 2 * centre + v[ia - 1, ib]) / ha**2
    cb = (v[ia, ib + 1] - 2 * centre + v[ia, ib - 1]) / hb**2
    small, large = sorted([abs(ca), abs(cb)])
    lo, hi = np.nanmin(v), np.nanmax(v)
    basin = land.finite & (v <= lo + basin_level * (hi - lo))
    cell = (a[-1] - a[0]) * (b[-1] - b[0]) / ((len(a) - 1) * (len(b) - 1))
    return {
        "loss_at_origin": float(centre),
        "min": float(lo),
        "max": float(hi),
        "sharpness": float(sharp),
        "curvature_alpha": float(ca),
        "curvature_beta": float(cb),
        "anisotropy": float(large / small) if small > 0 else math.inf,
        "basin_fraction": float(basin.mean()),
        "basin_area": float(basin.sum() * cell),
        "nonfinite_fraction": float(1 - land.finite.mean()),
    }


# --- trajectories ---------------------------------------------------------------------------------------


@dataclass
class ActorTDTrajectory:
    steps: np.ndarray  # actor checkpoints
    time: np.ndarray  # training time (s of simulated time across episodes) at each checkpoint
    pc1: np.ndarray  # actor weights' first principal coordinate
    td_error: np.ndarray  # mean TD error over the steps since the previous checkpoint
    td_abs: np.ndarray  # mean |TD error| over the same window
    explained_variance: float  # of PC1


def actor_td_trajectory(recording: Recording) -> ActorTDTrajectory:
    """Time – TD – actor-weight PC1 (the paper's third index)."""
    steps, matrix, _ = _vectors(recording, "actor")
    if _moves(matrix):
        plane = pca_plane(matrix)
        pc1, explained = plane.coords[:, 0], float(plane.explained_variance_ratio[0])
    else:  # a frozen actor: no direction of change
        pc1, explained = np.zeros(len(steps)), float("nan")
    train = _train(recording)
    td, rec_steps = train["td_error"], train["step"]
    ends = np.searchsorted(rec_steps, steps, side="right")
    starts = np.concatenate([[0], ends[:-1]])
    cum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(td))])
    cum_abs = np.concatenate([[0.0], np.cumsum(np.abs(np.nan_to_num(td)))])
    n = np.maximum(ends - starts, 1)
    dt = float(recording.config.get("task", {}).get("dt", 0.01))
    return ActorTDTrajectory(
        steps,
        steps * dt,
        pc1,
        (cum[ends] - cum[starts]) / n,
        (cum_abs[ends] - cum_abs[starts]) / n,
        explained,
    )


@dataclass
class StateTD:
    steps: np.ndarray
    pc1: np.ndarray  # first principal coordinate of the recorded states
    td_error: np.ndarray
    explained_variance: float


def state_td(recording: Recording, max_points: int = 20000) -> StateTD:
    """State PC1 against TD error (the paper's fourth index); PCA over every recorded state, the
    returned points thinned evenly to at most ``max_points``."""
    train = _train(recording)
    states = train["state"]
    ok = np.isfinite(states).all(axis=1)
    if ok.sum() < 3:
        raise AnalysisError(f"{recording.path}: fewer than 3 finite states")
    pca = PCA(n_components=1).fit(states[ok])
    idx = _spread(len(states), max_points)
    idx = idx[ok[idx]]
    return StateTD(
        train["step"][idx],
        pca.transform(states[idx])[:, 0],
        train["td_error"][idx],
        float(pca.explained_variance_ratio_[0]),
    )


def td_by_episode(recording: Recording) -> dict[str, np.ndarray]:
    """Per episode: mean, spread (std) and mean |.| of the TD error, and whether it terminated."""
    if "episodes" in recording.step_streams:
        ep = recording.scalars("episodes")
        if len(ep["step"]):
            return {
                "episode": ep["episode"],
                "mean_td": ep["mean_td"],
                "std_td": ep["std_td"],
                "mean_abs_td": ep["mean_abs_td"],
                "terminated": ep["terminated"],
                "saturation_fraction": ep["saturation_fraction"],
                "final_attitude_error": ep["final_attitude_error"],
            }
    train = _train(recording)  # no summaries (e.g. a salvaged run): compute from the steps
    episodes = np.unique(train["episode"])
    rows = [train["td_error"][train["episode"] == e] for e in episodes]
    return {
        "episode": episodes,
        "mean_td": np.array([r.mean() for r in rows]),
        "std_td": np.array([r.std() for r in rows]),
        "mean_abs_td": np.array([np.abs(r).mean() for r in rows]),
        "terminated": np.array([bool(train["terminal"][train["episode"] == e].any()) for e in episodes]),
        "saturation_fraction": np.full(len(episodes), np.nan),
        "final_attitude_error": np.array(
            [train["attitude_error"][train["episode"] == e][-1] for e in episodes]
        ),
    }


def last_episode_traces(recording: Recording) -> dict[str, np.ndarray]:
    """The last episode's quaternion, angular velocity and applied torque against sim time."""
    train = _train(recording)
    last = train["episode"] == train["episode"].max()
    return {
        "episode": int(train["episode"].max()),
        "sim_time": train["sim_time"][last],
        "quaternion": train["state"][last, :4],
        "angular_velocity": train["state"][last, 4:],
        "torque": train["action"][last],
    }
