"""1-D linear interpolation of the paper's losses (Goodfellow, Vinyals & Saxe 2015):
L(t) = L((1 − t) w_a + t w_b) for t on a grid that reaches past both ends (0 and 1 exactly included).

The losses are the landscapes' own (:mod:`analysis.grids`): the critic match loss over the recorded
(state, action, TD target) samples, and the actor loss over the recorded probe states under the final
recorded critic, frozen; samples and probes are chosen by the same rule (:func:`analysis.recorded.
spread`), and every point w(t) is built fresh in float64 and evaluated in float32 like a grid point.

* :func:`interpolate_checkpoints`: within one run, first checkpoint → last, under that run's loss.
* :func:`interpolate_runs`: between two runs' final weights (networks of one shape only). Judged by
  both runs' data by default (``judge="both"``): L = ½ (L_a + L_b), L_a the loss on run a's samples
  (its TD targets; for the actor its probe states under its final critic). This is symmetric in a and
  b, so the barrier does not depend on the order of the runs, and with equally many samples per run
  it is the loss over the union of both runs' samples. ``judge="a"`` uses run a's data alone (then
  L(0) is run a's final loss as its landscapes show it, and L(1) how run b's weights do on a's data).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from analysis.defaults import DEFAULT_POINTS
from analysis.errors import AnalysisError
from analysis.grids import (
    DEFAULT_PROBES,
    DEFAULT_SAMPLES,
    GRID_MEMORY_BUDGET,
    GridOptions,
    LossData,
    actor_weight_loss,
    critic_weight_loss,
    evaluate_rows,
)
from analysis.losses import WeightLoss
from analysis.networks import MLPSpec
from analysis.recorded import Checkpoints, checkpoints
from telemetry import Recording

#: The networks whose losses are interpolated.
NETWORKS = ("critic", "actor")
#: The range the points of t span by default (Goodfellow et al. go a little past both ends).
DEFAULT_START, DEFAULT_STOP = -0.25, 1.25
#: Whose data judge an interpolation between two runs (see the module docstring).
Judge = Literal["both", "a"]
JUDGES: tuple[str, ...] = ("both", "a")


def interpolation_t(
    points: int = DEFAULT_POINTS, start: float = DEFAULT_START, stop: float = DEFAULT_STOP
) -> np.ndarray:
    """``points`` evenly spaced values of t from ``start`` (≤ 0) to ``stop`` (≥ 1), with 0 and 1
    exactly (added if the spacing misses them), ascending."""
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
        raise AnalysisError(f"interpolation points must be an integer >= 2, got {points!r}")
    if not (start <= 0 and stop >= 1):
        raise AnalysisError(f"the interpolation range must contain [0, 1], got [{start:g}, {stop:g}]")
    t = np.linspace(start, stop, int(points))
    for end in (0.0, 1.0):  # linspace lands next to 0 and 1, e.g. at 2.8e-17: snap them exactly
        t[np.isclose(t, end, rtol=0, atol=1e-9 * (stop - start))] = end
    return np.union1d(t, [0.0, 1.0])


# --- the paper's losses, as the landscapes build them --------------------------------------------------


@dataclass
class PaperLoss:
    """One run's paper loss for one network, ready to evaluate on rows of weights.

    Attributes:
        path: the recording.
        network: "critic" or "actor".
        loss: the loss over (G, D) float32 weight rows (:mod:`analysis.losses`).
        checkpoints: the network's recorded checkpoints in that run.
        sample_steps: recorded steps of the samples (critic) or probe states (actor).
        device: where ``loss`` evaluates.
    """

    path: str
    network: str
    loss: WeightLoss
    checkpoints: Checkpoints
    sample_steps: np.ndarray
    device: torch.device


def paper_loss(
    recording: Recording,
    network: str,
    *,
    samples: int = DEFAULT_SAMPLES,
    probes: int = DEFAULT_PROBES,
    critic: str = "critic",
    critic_output: int = 0,
    device: str = "cpu",
) -> PaperLoss:
    """The loss :func:`analysis.critic_landscape` (``network="critic"``) or
    :func:`analysis.actor_landscape` (``"actor"``) evaluates with ``loss="paper"``: the same samples,
    probe states and frozen final critic, built from the same functions."""
    if network not in NETWORKS:
        raise AnalysisError(f"network must be 'critic' or 'actor', got {network!r}")
    for name, n in (("samples", samples), ("probes", probes)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise AnalysisError(f"{name} must be a positive integer, got {n!r}")
    grid = GridOptions(device=device)
    if network == "critic":
        data = LossData.read(recording, critic, samples, grid, "paper", critic_output)
        loss = critic_weight_loss(data)
    else:
        data = LossData.read(recording, "actor", probes, grid, "paper")
        judge = checkpoints(recording, critic, critic_output)
        loss = actor_weight_loss(data, judge, len(judge.steps) - 1)
    return PaperLoss(
        str(recording.path), network, loss, data.ckpt, data.train.at("step", data.rows), data.device
    )


# --- which networks share a weight space ----------------------------------------------------------------


def network_signature(ckpt: Checkpoints) -> tuple:
    """What must agree for two recorded networks to share a weight space: the MLP's layer sizes,
    output activation and scales, or a program's parameter tensors (names and shapes) and its input
    and output shapes."""
    spec = ckpt.spec
    if isinstance(spec, MLPSpec):
        scales = tuple(np.asarray(spec.input_scale).tolist())
        return ("mlp", tuple(spec.sizes), spec.output_activation, spec.output_scale, scales)
    program = spec.program
    tensors = tuple((t["name"], tuple(t["shape"])) for t in program.tensors)
    return ("program", tensors, tuple(program.input_shapes), tuple(program.output_shapes), spec.output)


def network_text(ckpt: Checkpoints) -> str:
    """A network's shape in a few words, e.g. ``MLP 10→64→64→1 (4929 weights)``."""
    spec, dim = ckpt.spec, ckpt.weights.shape[1]
    if isinstance(spec, MLPSpec):
        return f"MLP {'→'.join(map(str, spec.sizes))} ({dim} weights)"
    shapes = ", ".join("×".join(map(str, t["shape"])) or "scalar" for t in spec.program.tensors)
    return f"program of {len(spec.program.tensors)} tensors [{shapes}] ({dim} weights)"


def check_same_network(network: str, paths: Sequence[str], ckpts: Sequence[Checkpoints]) -> None:
    """An :class:`AnalysisError` naming both files and shapes unless every run's ``network`` has the
    shape of the first run's."""
    first = network_signature(ckpts[0])
    for path, ckpt in zip(paths[1:], ckpts[1:]):
        if network_signature(ckpt) != first:
            raise AnalysisError(
                f"the {network} networks differ: {paths[0]} has {network_text(ckpts[0])}, {path} has "
                f"{network_text(ckpt)}; runs can only be compared in one weight space"
            )


# --- interpolation -----------------------------------------------------------------------------------------


@dataclass
class Interpolation:
    """L(t) along w(t) = (1 − t) w_a + t w_b.

    Attributes:
        network: "critic" or "actor".
        t: (T,) ascending, 0 and 1 included exactly.
        values: (T,) L(w(t)), float64; NaN where not finite.
        sources: the recordings of w_a and w_b (the same file within one run).
        steps: the recorded steps of w_a and w_b.
        loss_a, loss_b: L(w_a) and L(w_b) (the values at t = 0 and t = 1).
        distance: ‖w_b − w_a‖ (weight units).
        loss: which loss, and whose data judge it, in words.
    """

    network: str
    t: np.ndarray
    values: np.ndarray
    sources: tuple[str, str]
    steps: tuple[int, int]
    loss_a: float
    loss_b: float
    distance: float
    loss: str

    @property
    def barrier(self) -> float:
        """max over t in [0, 1] of L(t) − max(L(0), L(1)): ≥ 0, and 0 when the loss never rises above
        the worse end between them (a monotone path); inf if it is not finite somewhere in between."""
        inside = self.values[(self.t >= 0) & (self.t <= 1)]
        if not np.all(np.isfinite(inside)):
            return float("inf")
        return float(inside.max() - max(self.loss_a, self.loss_b))


def line_values(
    losses: Sequence[PaperLoss],
    w_a: np.ndarray,
    w_b: np.ndarray,
    t: np.ndarray,
    *,
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> np.ndarray:
    """The mean of ``losses`` at every w(t) = (1 − t) w_a + t w_b, each point built fresh in float64
    and evaluated in float32 (as a grid point is); NaN where not finite."""
    total = np.zeros(len(t))
    for judge in losses:
        dev = judge.device
        a = torch.as_tensor(np.asarray(w_a, np.float64), device=dev)
        b = torch.as_tensor(np.asarray(w_b, np.float64), device=dev)
        tt = torch.as_tensor(np.asarray(t, np.float64), device=dev)[:, None]

        def rows(start: int, stop: int, a=a, b=b, tt=tt) -> torch.Tensor:
            s = tt[start:stop]
            return ((1 - s) * a + s * b).float()

        total += evaluate_rows(rows, len(t), judge.loss, memory_budget=memory_budget)
    values = total / len(losses)
    return np.where(np.isfinite(values), values, np.nan)


def interpolate(
    losses: Sequence[PaperLoss],
    w_a: np.ndarray,
    w_b: np.ndarray,
    t: np.ndarray,
    *,
    network: str,
    sources: tuple[str, str],
    steps: tuple[int, int],
    loss: str,
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Interpolation:
    """:func:`line_values` as an :class:`Interpolation` (``t`` must hold 0 and 1)."""
    values = line_values(losses, w_a, w_b, t, memory_budget=memory_budget)
    at = {end: float(values[np.flatnonzero(t == end)[0]]) for end in (0.0, 1.0)}
    distance = float(np.linalg.norm(np.asarray(w_b, np.float64) - np.asarray(w_a, np.float64)))
    return Interpolation(
        network, np.asarray(t, np.float64), values, sources, steps, at[0.0], at[1.0], distance, loss
    )


def first_to_last(
    judge: PaperLoss, t: np.ndarray, *, memory_budget: int = GRID_MEMORY_BUDGET
) -> Interpolation:
    """Within one run: its first checkpoint (t = 0) → its last (t = 1), under its own ``judge``."""
    ckpt = judge.checkpoints
    return interpolate(
        [judge],
        ckpt.weights[0],
        ckpt.weights[-1],
        t,
        network=judge.network,
        sources=(judge.path, judge.path),
        steps=(int(ckpt.steps[0]), int(ckpt.steps[-1])),
        loss=judge.loss.description,
        memory_budget=memory_budget,
    )


def judge_text(description: str, judge: Judge) -> str:
    """The loss of an interpolation between two runs, and whose data judge it."""
    if judge == "a":
        return f"{description}; run a's data"
    return f"{description}; the mean of both runs' (each on its own data, equally weighted)"


def final_to_final(
    a: PaperLoss,
    b: PaperLoss,
    t: np.ndarray,
    *,
    judge: Judge = "both",
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Interpolation:
    """Between two runs: run a's final weights (t = 0) → run b's (t = 1), judged by ``judge`` (see the
    module docstring); networks of different shapes are refused, naming both files and shapes."""
    if judge not in JUDGES:
        raise AnalysisError(f"judge must be 'both' or 'a', got {judge!r}")
    check_same_network(a.network, [a.path, b.path], [a.checkpoints, b.checkpoints])
    return interpolate(
        [a, b] if judge == "both" else [a],
        a.checkpoints.weights[-1],
        b.checkpoints.weights[-1],
        t,
        network=a.network,
        sources=(a.path, b.path),
        steps=(int(a.checkpoints.steps[-1]), int(b.checkpoints.steps[-1])),
        loss=judge_text(a.loss.description, judge),
        memory_budget=memory_budget,
    )


def interpolate_checkpoints(
    recording: Recording,
    network: str = "critic",
    *,
    points: int = DEFAULT_POINTS,
    start: float = DEFAULT_START,
    stop: float = DEFAULT_STOP,
    samples: int = DEFAULT_SAMPLES,
    probes: int = DEFAULT_PROBES,
    critic: str = "critic",
    critic_output: int = 0,
    device: str = "cpu",
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Interpolation:
    """Within one run: first recorded checkpoint (t = 0) → last (t = 1) of ``network``, under the
    run's paper loss as its landscape shows it (so ``loss_a`` / ``loss_b`` are the landscape's
    ``checkpoint_values[0]`` / ``[-1]``)."""
    t = interpolation_t(points, start, stop)
    options = dict(samples=samples, probes=probes, critic=critic, critic_output=critic_output, device=device)
    return first_to_last(paper_loss(recording, network, **options), t, memory_budget=memory_budget)


def interpolate_runs(
    recording_a: Recording,
    recording_b: Recording,
    network: str = "critic",
    *,
    judge: Judge = "both",
    points: int = DEFAULT_POINTS,
    start: float = DEFAULT_START,
    stop: float = DEFAULT_STOP,
    samples: int = DEFAULT_SAMPLES,
    probes: int = DEFAULT_PROBES,
    critic: str = "critic",
    critic_output: int = 0,
    device: str = "cpu",
    memory_budget: int = GRID_MEMORY_BUDGET,
) -> Interpolation:
    """Between two runs: run a's final ``network`` weights (t = 0) → run b's (t = 1), judged by
    ``judge`` (see the module docstring). Networks of different shapes are refused with an
    :class:`AnalysisError` naming both files and shapes."""
    t = interpolation_t(points, start, stop)
    options = dict(samples=samples, probes=probes, critic=critic, critic_output=critic_output, device=device)
    a, b = paper_loss(recording_a, network, **options), paper_loss(recording_b, network, **options)
    return final_to_final(a, b, t, judge=judge, memory_budget=memory_budget)
