"""Loss grids on a plane (paper Section 2.2): L(α, β) = L(w_r + α δ + β η) for the critic and actor.

Numerics (after Li et al. 2018 and the pitfalls of its reference implementations):
* Odd sizes centred on the origin (:func:`check_resolution`), spans from the projected trajectory
  times (1 + margin), ``values[i, j]`` at ``(alphas[i], betas[j])`` (``indexing='ij'``), every point
  built fresh as origin + α δ + β η, non-finite values kept as NaN with a ``finite`` mask (nothing is
  "not computed").
* Evaluation is batched over grid points and samples in torch, chunked to a memory budget.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from analysis import fastgrid
from analysis.defaults import (
    DEFAULT_MARGIN,
    DEFAULT_PROBES,
    DEFAULT_RESOLUTION,
    DEFAULT_SAMPLES,
    check_resolution,
)
from analysis.errors import AnalysisError
from analysis.executor import INLINE, Executor
from analysis.losses import (
    WeightLoss,
    actor_entropy_loss,
    actor_loss,
    actor_training_loss,
    critic_match_loss,
    critic_training_loss,
)
from analysis.networks import check_device, torch_device
from analysis.planes import Plane, PlaneKind, check_plane_kind, trajectory_plane
from analysis.recorded import (
    Checkpoints,
    PolicyDistribution,
    TrainRows,
    checkpoints,
    objective,
    policy_distribution,
    spread,
    train_steps,
    training_loss,
)
from telemetry import Recording

# Activation bytes per chunk of grid points. With reused buffers (``Workspace``) larger chunks only cut
# per-call overhead until the chunk stops fitting the caches; 32 MB measured best on 2-core machines.
GRID_MEMORY_BUDGET = 32 * 2**20
#: Half-span of an axis along which the trajectory does not extend (e.g. a frozen network): in units
#: of a filter-normalised direction, a step of 1 moves every filter by its own norm (Li et al.).
UNIT_SPAN = 1.0
#: Which loss a landscape shows: the paper's (Section 2.2) or the one the network trains on.
LossChoice = Literal["paper", "trained"]
LOSS_CHOICES: tuple[str, ...] = ("paper", "trained")


@dataclass(frozen=True)
class GridOptions:
    """How a landscape grid is laid out and evaluated.

    Attributes:
        resolution: grid points per axis, odd (one size for both axes, or (alpha, beta) sizes).
        margin: the grid spans the projected trajectory times (1 + margin) along each axis.
        directions: "pca" (trajectory PCA; random if the network never moved) or "random"
            (filter-normalised random directions).
        seed: seed of the random directions.
        device: "cpu" or "cuda", where the grid is evaluated.
        memory_budget: activation bytes per chunk of grid points evaluated in one batched call.
    """

    resolution: int | tuple[int, int] = DEFAULT_RESOLUTION
    margin: float = DEFAULT_MARGIN
    directions: PlaneKind = "pca"
    seed: int = 0
    device: str = "cpu"
    memory_budget: int = GRID_MEMORY_BUDGET

    def __post_init__(self) -> None:
        check_resolution(self.resolution)
        check_plane_kind(self.directions)
        check_device(self.device)
        if not self.margin >= 0:
            raise AnalysisError(f"margin must be >= 0, got {self.margin}")
        if self.memory_budget < 1:
            raise AnalysisError(f"memory_budget must be positive, got {self.memory_budget}")


@dataclass
class Landscape:
    """A loss surface on a plane: ``values[i, j]`` is the loss at ``(alphas[i], betas[j])``."""

    name: str  # e.g. "critic_match_loss"
    loss: str  # which loss the surface shows, in words
    alphas: np.ndarray
    betas: np.ndarray
    values: np.ndarray  # (A, B) float64; NaN where the loss is not finite
    finite: np.ndarray  # (A, B) bool
    plane: Plane
    checkpoint_steps: np.ndarray
    checkpoint_values: np.ndarray  # the true loss at each recorded checkpoint
    checkpoint_plane_values: np.ndarray  # the loss at each checkpoint's projection onto the plane
    sample_steps: np.ndarray  # recorded steps that supplied the samples / probe states
    info: dict = field(default_factory=dict)  # network, moved, samples, margin, device, run_id


def grid_axes(
    coords: np.ndarray, resolution: int | tuple[int, int], margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Odd-sized axes centred on 0 spanning the projected trajectory times (1 + margin)."""
    axes = []
    for k, r in enumerate(check_resolution(resolution)):
        span = float(np.max(np.abs(coords[:, k]))) if len(coords) else 0.0
        span = (span if span > 0 else UNIT_SPAN) * (1.0 + margin)
        axes.append(np.linspace(-span, span, r))
        axes[-1][r // 2] = 0.0  # exactly
    return axes[0], axes[1]


def grid_chunk(point_bytes: int, memory_budget: int = GRID_MEMORY_BUDGET) -> int:
    """Rows of weights per batched call so that their activations fit ``memory_budget``."""
    return max(1, memory_budget // max(point_bytes, 1))


def grid_spans(n: int, chunk: int, parts: int) -> list[tuple[int, int]]:
    """[0, ``n``) cut into at most ``parts`` spans (start, stop) of whole ``chunk``-row chunks (the
    last one may be short), as equal as whole chunks allow: each span is chunked as the whole is."""
    chunks = -(-n // chunk)
    per = -(-chunks // max(1, parts)) * chunk
    return [(start, min(n, start + per)) for start in range(0, n, per)]


def evaluate_span(rows, loss: WeightLoss, chunk: int, start: int, stop: int) -> np.ndarray:
    """``loss`` on ``rows(a, b)`` for the rows [``start``, ``stop``), in chunks of ``chunk`` rows from
    ``start``: the one loop every grid is evaluated by (here, or a span of it in a Ray task)."""
    out = np.empty(stop - start)
    with torch.no_grad():
        for a in range(start, stop, chunk):
            b = min(stop, a + chunk)
            out[a - start : b - start] = loss(rows(a, b)).double().cpu().numpy()
    return out


def evaluate_rows(
    rows,
    n: int,
    loss: WeightLoss,
    *,
    memory_budget: int = GRID_MEMORY_BUDGET,
    executor: Executor | None = None,
) -> np.ndarray:
    """``loss`` on ``rows(start, stop)`` (a (G, D) float32 weight tensor) for all ``n`` rows, in
    chunks of :func:`grid_chunk` rows. ``executor`` (:mod:`analysis.executor`; default here): hands
    out ``executor.parts`` spans of whole chunks (:func:`grid_spans`, ``rows`` and ``loss`` sent once),
    each evaluated by :func:`evaluate_span` with the same chunks, so the values are the same to the bit."""
    chunk = grid_chunk(loss.point_bytes, memory_budget)
    executor = executor or INLINE
    spans = executor.map(evaluate_span, (rows, loss, chunk), grid_spans(n, chunk, executor.parts))
    return np.concatenate([np.empty(0), *spans])


@dataclass
class PlanePoints:
    """Rows of the flattened (α, β) grid as weights: origin + α δ + β η for ``coords`` (N, 2) rows of
    (α, β), built fresh in float64, then float32. A picklable ``rows`` of :func:`evaluate_rows`."""

    coords: torch.Tensor
    origin: torch.Tensor
    directions: torch.Tensor

    def __call__(self, start: int, stop: int) -> torch.Tensor:
        return torch.addmm(self.origin, self.coords[start:stop], self.directions).float()


def evaluate_plane(
    plane: Plane,
    alphas: np.ndarray,
    betas: np.ndarray,
    loss: WeightLoss,
    *,
    device: torch.device,
    memory_budget: int = GRID_MEMORY_BUDGET,
    algebra: bool = False,
    executor: Executor | None = None,
) -> np.ndarray:
    """``loss`` on every (α, β) of the grid, in chunks whose activations fit ``memory_budget``: every
    grid point's weights evaluated as they are; ``executor``: where the chunks are evaluated
    (:func:`evaluate_rows`).

    ``algebra=True``: a critic loss of a tanh MLP on the CPU uses the plane's algebra instead
    (:mod:`analysis.fastgrid`: the first layer from three products per sample). Off by default: on
    the 2-core machines this was built on it measured no faster than the batched grid (0.95x, see
    docs/benchmarks.md), because the 64x64 products and the tanh it leaves dominate either way."""
    aa, bb = np.meshgrid(alphas, betas, indexing="ij")
    if algebra and fastgrid.applies(loss):
        r = loss.residual
        chunk = grid_chunk(loss.point_bytes, memory_budget)
        values = fastgrid.critic_plane_losses(
            r.spec, plane.origin, plane.directions, aa.ravel(), bb.ravel(), r.inputs, r.targets,
            r.training_loss, chunk,
        )  # fmt: skip
        return values.reshape(aa.shape)

    def float64(x) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float64, device=device)

    points = PlanePoints(float64(np.stack([aa.ravel(), bb.ravel()], axis=1)), float64(plane.origin),
                         float64(plane.directions))  # fmt: skip
    values = evaluate_rows(points, aa.size, loss, memory_budget=memory_budget, executor=executor)
    return values.reshape(aa.shape)


#: Each landscape's name, by (network, loss choice).
LANDSCAPE_NAMES = {
    ("critic", "paper"): "critic_match_loss",
    ("critic", "trained"): "critic_training_loss",
    ("actor", "paper"): "actor_loss",
    ("actor", "trained"): "actor_training_loss",
}


@dataclass
class LossData:
    """What one loss reads from a recording: the network's checkpoints, the recorded rows that supply
    its samples (``rows``: replace them for another selection, e.g. a window of the run), (for
    ``loss="trained"``) the training loss its layout states, and the precision its losses evaluate in
    (float32 for grids; float64 for Hessian-vector products)."""

    recording: Recording
    ckpt: Checkpoints
    train: TrainRows
    rows: np.ndarray
    device: torch.device
    loss: LossChoice
    stated_loss: dict | None
    dtype: torch.dtype = torch.float32

    @classmethod
    def read(
        cls, recording: Recording, network: str, n: int, grid: GridOptions, loss: str, output: int = 0
    ) -> LossData:
        if loss not in LOSS_CHOICES:
            raise AnalysisError(f"loss must be 'paper' or 'trained', got {loss!r}")
        device = torch_device(grid.device)
        ckpt = checkpoints(recording, network, output)
        stated = training_loss(recording, network) if loss == "trained" else None
        train = train_steps(recording)
        return cls(recording, ckpt, train, spread(len(train), n), device, loss, stated)

    def tensor(self, *fields: str) -> torch.Tensor:
        """The recorded ``fields`` at the sample rows, side by side, in ``dtype`` on ``device``."""
        columns = [self.train.at(f, self.rows).reshape(len(self.rows), -1) for f in fields]
        return torch.as_tensor(np.concatenate(columns, axis=1), dtype=self.dtype, device=self.device)


def critic_landscape(
    recording: Recording,
    grid: GridOptions | None = None,
    *,
    samples: int = DEFAULT_SAMPLES,
    loss: LossChoice = "paper",
    plane: Plane | None = None,
    critic: str = "critic",
    output: int = 0,
    executor: Executor | None = None,
) -> Landscape:
    """The critic's loss on the plane of its recorded weights, over ``samples`` recorded (state,
    action, TD target) triples spread evenly over the whole run. ``critic``: which recorded critic
    (e.g. ``critic2``, the twin of TD3 and SAC); ``output``: which output of a multi-output critic
    (e.g. SB3's twin Q-heads in one module).

    ``loss="paper"``: the critic match loss L(α, β) = mean_t (J(x_t, u_t; w_r + αδ + βη) − y_t)²;
    ``"trained"``: the critic's training loss as its layout records it (Huber or ½e²). ``plane``:
    evaluate on this plane (e.g. another critic landscape's) instead of the trajectory's.
    ``executor``: where the grid is evaluated (:func:`evaluate_rows`; default here)."""
    grid = grid or GridOptions()
    data = LossData.read(recording, critic, samples, grid, loss, output)
    return landscape_on_plane(
        data, critic_weight_loss(data), role="critic", grid=grid, plane=plane, executor=executor
    )


def critic_weight_loss(data: LossData) -> WeightLoss:
    """The critic loss ``data`` asks for, on its sample rows (state, action → TD target)."""
    spec, inputs, targets = data.ckpt.spec, data.tensor("state", "action"), data.tensor("td_target")[:, 0]
    if data.stated_loss is None:
        return critic_match_loss(spec, inputs, targets)
    return critic_training_loss(spec, inputs, targets, data.stated_loss)


def actor_landscape(
    recording: Recording,
    grid: GridOptions | None = None,
    *,
    probes: int = DEFAULT_PROBES,
    loss: LossChoice = "paper",
    plane: Plane | None = None,
    critic: str = "critic",
    critic_output: int = 0,
    entropy: bool = False,
    executor: Executor | None = None,
) -> Landscape:
    """The actor's loss on the plane of its recorded weights, with the final recorded critic frozen,
    over ``probes`` recorded states D spread evenly over the run (``critic``, ``critic_output``: which
    critic judges, as in :func:`critic_landscape`).

    ``loss="paper"``: L(w_a) = mean_{x in D} Ĵ(x, π_{w_a}(x)); ``"trained"``: the actor's training
    loss as its layout records it (that plus ½ λ ‖w_a‖²). ``plane``: as in :func:`critic_landscape`.
    ``entropy`` (a stochastic actor recorded with its distribution, e.g. SAC): the paper's loss with
    SAC's entropy term, mean α log π(ã|x) − Q(x, ã) (:func:`analysis.losses.actor_entropy_loss`; α
    the last recorded, one fixed noise draw per probe state from ``grid.seed``) on the same plane.
    ``executor``: as in :func:`critic_landscape`."""
    grid = grid or GridOptions()
    if entropy and loss != "paper":
        raise AnalysisError("the entropy term applies to the paper's actor loss only")
    data = LossData.read(recording, "actor", probes, grid, loss)
    judge = checkpoints(recording, critic, critic_output)
    dist = policy_distribution(recording) if entropy else None
    weight_loss = actor_weight_loss(data, judge, len(judge.steps) - 1, distribution=dist, seed=grid.seed)
    land = landscape_on_plane(data, weight_loss, role="actor", grid=grid, plane=plane, executor=executor)
    if dist is not None:
        land.info["entropy_coef"] = dist.alpha
    return land


def actor_weight_loss(
    data: LossData,
    judge: Checkpoints,
    judge_row: int,
    *,
    distribution: PolicyDistribution | None = None,
    seed: int = 0,
) -> WeightLoss:
    """The actor loss ``data`` asks for, on its probe states, under the critic checkpoint
    ``judge.weights[judge_row]`` frozen (with a recorded ``distribution``: SAC's loss with its entropy
    term, noise drawn from ``seed``)."""
    recording = data.recording
    frozen = torch.as_tensor(judge.weights[judge_row : judge_row + 1], dtype=data.dtype, device=data.device)
    states = data.tensor("state")
    if distribution is not None:
        shape = (len(states), len(distribution.squash["action_bias"]))
        noise = torch.as_tensor(np.random.default_rng(seed).standard_normal(shape), dtype=torch.float32,
                                device=data.device)  # fmt: skip
        return actor_entropy_loss(
            distribution.program, states, noise, judge.spec, frozen, distribution.squash, distribution.alpha,
            objective=objective(recording),
        )  # fmt: skip
    value = (data.ckpt.spec, states, judge.spec, frozen)
    if data.stated_loss is None:
        return actor_loss(*value, objective=objective(recording))
    return actor_training_loss(*value, data.stated_loss)


def landscape_on_plane(
    data: LossData,
    loss: WeightLoss,
    *,
    role: str,
    grid: GridOptions,
    plane: Plane | None,
    at: np.ndarray | None = None,
    executor: Executor | None = None,
) -> Landscape:
    """Evaluate ``loss`` on the grid of ``plane`` (default: the trajectory plane of the checkpoints),
    at the checkpoints and at their projections (``at``: only at these checkpoint indices). The grid
    is evaluated on ``executor`` (:func:`evaluate_rows`; default here), the few checkpoints here."""
    dev, ckpt = data.device, data.ckpt
    if plane is None:
        plane = trajectory_plane(ckpt, directions=grid.directions, seed=grid.seed)
    alphas, betas = grid_axes(plane.coords, grid.resolution, grid.margin)
    values = evaluate_plane(
        plane, alphas, betas, loss, device=dev, memory_budget=grid.memory_budget, executor=executor
    )
    at = np.arange(len(ckpt.steps)) if at is None else np.asarray(at)
    matrix, coords = ckpt.weights[at], plane.coords[at]
    true = evaluate_rows(
        lambda a, b: torch.as_tensor(matrix[a:b], device=dev),
        len(matrix),
        loss,
        memory_budget=grid.memory_budget,
    )
    projected = plane.points(coords[:, 0], coords[:, 1])
    on_plane = evaluate_rows(
        lambda a, b: torch.as_tensor(projected[a:b], dtype=torch.float32, device=dev),
        len(projected),
        loss,
        memory_budget=grid.memory_budget,
    )
    finite = np.isfinite(values)
    sample_steps = data.train.at("step", data.rows)
    return Landscape(
        name=LANDSCAPE_NAMES[role, data.loss],
        loss=loss.description,
        alphas=alphas,
        betas=betas,
        values=np.where(finite, values, np.nan),
        finite=finite,
        plane=plane,
        checkpoint_steps=ckpt.steps[at],
        checkpoint_values=true,
        checkpoint_plane_values=on_plane,
        sample_steps=sample_steps,
        info={
            "network": role,
            "stream": ckpt.network,
            "output": getattr(ckpt.spec, "output", 0),
            "moved": ckpt.moved,
            "samples": len(sample_steps),
            "margin": grid.margin,
            "device": str(dev),
            "run_id": data.recording.run_id,
        },
    )
