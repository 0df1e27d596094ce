"""Landscapes of a run that is still being recorded (``landscape watch``).

A growing run has no final plane yet, so each live surface is a pure function of what was recorded
up to its checkpoint — the same for a watcher that kept up, one that fell behind and one restarted
later:

* **which checkpoints**: every ``every``-th recorded checkpoint of each network (rows m with
  (m + 1) % every == 0), and the last one when the run ends;
* **which plane**: the trajectory PCA plane (or the random plane of ``directions="random"``) of the
  network's first P checkpoints, P the largest power of two ≤ m + 1 (at least
  :data:`FIRST_PLANE`), origin at checkpoint P − 1. The plane is re-fitted each time the run has
  doubled its checkpoints, so between re-fits the surfaces share one plane and can be compared, and
  a surface names its plane (:attr:`LiveSurface.plane_description`). The grid spans the projections
  of all checkpoints so far;
* **which samples**: the critic's loss on the recorded (state, action, TD target) samples since the
  previous due checkpoint (its window), the actor's loss on probe states of the same window under the
  critic of that moment (the last critic checkpoint at or before its step) frozen — as the offline
  timeline (:mod:`analysis.timeline`) judges each surface by its own part of the run, looking back
  only, since the run's future is not recorded yet.

The offline analysis of the finished file (its own plane over all checkpoints) is the final word;
these surfaces are what could be known at each moment.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from analysis.errors import AnalysisError
from analysis.executor import Executor
from analysis.grids import (
    GridOptions,
    Landscape,
    LossData,
    actor_weight_loss,
    critic_weight_loss,
    landscape_on_plane,
)
from analysis.indices import landscape_indices
from analysis.planes import Plane, projected, trajectory_plane
from analysis.recorded import TRAIN_STREAM, Checkpoints, TrainRows, checkpoints
from analysis.timeline import judged_at_its_moment, rows_between
from telemetry import Recording

#: The fewest checkpoints a live plane is fitted on (and so the first checkpoint with a surface).
FIRST_PLANE = 4


def due_rows(count: int, every: int) -> np.ndarray:
    """The checkpoint rows (from 0) of ``count`` recorded that get a live surface: every
    ``every``-th, from the first with a plane (:data:`FIRST_PLANE`)."""
    if every < 1:
        raise AnalysisError(f"every must be positive, got {every}")
    rows = np.arange(every - 1, count, every, dtype=np.int64)
    return rows[rows >= FIRST_PLANE - 1]


def last_train_step(recording: Recording) -> int:
    """The step of the last ``train`` record (−1 without one), read from its chunk alone."""
    if TRAIN_STREAM not in recording.step_streams:
        return -1
    train = TrainRows(recording)
    n = len(train)
    return int(train.at("step", np.array([n - 1]))[0]) if n else -1


def arrived(recording: Recording, network: str, last_step: int) -> dict[str, np.ndarray]:
    """``step`` and ``wall_time`` (s since the epoch) of the recorded checkpoints of ``network`` whose
    step the ``train`` stream has reached (``last_step``: :func:`last_train_step`): in a file still
    being written, a checkpoint's chunk may be on disk before the chunk of its steps."""
    heads = recording.vector_timelines(network)
    keep = heads["step"] <= last_step
    return {"step": heads["step"][keep], "wall_time": heads["wall_time"][keep]}


def first_row_from(train: TrainRows, step: int) -> int:
    """The first ``train`` row whose step is ``step`` or later (its length if none), by bisection:
    each probe reads one chunk (the steps of a stream never decrease)."""
    lo, hi = 0, len(train)
    while lo < hi:
        mid = (lo + hi) // 2
        if int(train.at("step", np.array([mid]))[0]) < step:
            lo = mid + 1
        else:
            hi = mid
    return lo


def plane_size(row: int) -> int:
    """How many of the first checkpoints the plane of row ``row``'s surface is fitted on: the largest
    power of two ≤ row + 1, at least :data:`FIRST_PLANE`."""
    if row + 1 < FIRST_PLANE:
        raise AnalysisError(f"a live surface needs {FIRST_PLANE} checkpoints, row {row} has {row + 1}")
    return 1 << ((row + 1).bit_length() - 1)


@dataclass
class LiveSurface:
    """One network's surface at one checkpoint of a growing run.

    Attributes:
        network: "critic" or "actor".
        row: the checkpoint's index among the network's recorded checkpoints.
        step: its recorded step.
        landscape: the surface (its ``checkpoint_*`` fields: this checkpoint only; its plane's
            ``coords``: every checkpoint up to it).
        indices: :func:`analysis.indices.landscape_indices` of the surface.
        plane_checkpoints: how many of the first checkpoints the plane was fitted on.
        plane_step: the recorded step of the last of them.
        window: the first and last recorded step whose samples judge the surface.
        judge_step: for the actor, the step of the critic checkpoint that judged it.
    """

    network: str
    row: int
    step: int
    landscape: Landscape
    indices: dict
    plane_checkpoints: int
    plane_step: int
    window: tuple[int, int]
    judge_step: int | None = None

    @property
    def plane_description(self) -> str:
        kind = "PCA" if self.landscape.plane.kind == "pca" else "random"
        return f"{kind} plane of checkpoints 1–{self.plane_checkpoints} (to step {self.plane_step:,})"


def _first(ckpt: Checkpoints, n: int) -> Checkpoints:
    return Checkpoints(ckpt.network, ckpt.steps[:n], ckpt.weights[:n], ckpt.spec)


def live_plane(ckpt: Checkpoints, row: int, grid: GridOptions) -> Plane:
    """The plane of row ``row``'s surface (:func:`plane_size` first checkpoints) with the projections
    of checkpoints 0..row."""
    fitted = trajectory_plane(_first(ckpt, plane_size(row)), directions=grid.directions, seed=grid.seed)
    return projected(fitted, ckpt.weights[: row + 1])


def live_surface(
    recording: Recording,
    network: str,
    row: int,
    every: int,
    grid: GridOptions,
    *,
    samples: int,
    critic: str = "critic",
    critic_output: int = 0,
    executor: Executor | None = None,
) -> LiveSurface:
    """The surface of ``network`` ("critic" or "actor") at its checkpoint ``row`` (see the module's
    docstring), on ``samples`` samples (critic) or probe states (actor) of its window."""
    if network not in ("critic", "actor"):
        raise AnalysisError(f"a live surface is of the 'critic' or the 'actor', not {network!r}")
    stream = critic if network == "critic" else "actor"
    data = LossData.read(
        recording, stream, samples, grid, "paper", critic_output if network == "critic" else 0
    )
    if row >= len(data.ckpt.steps):
        raise AnalysisError(f"{recording.path}: no {stream!r} checkpoint {row} yet")
    ckpt = _first(data.ckpt, row + 1)
    steps = ckpt.steps
    plane = live_plane(ckpt, row, grid)
    since = int(steps[row - every]) + 1 if row >= every else 0
    window = (min(since, int(steps[row])), int(steps[row]))
    lo, hi = first_row_from(data.train, window[0]), first_row_from(data.train, window[1] + 1)
    data = replace(data, ckpt=ckpt, rows=rows_between(lo, hi, samples, window))
    judge_step = None
    if network == "critic":
        loss = critic_weight_loss(data)
    else:
        judge = checkpoints(recording, critic, critic_output)
        j = max(0, int(np.searchsorted(judge.steps, steps[row], side="right")) - 1)
        judge_step = int(judge.steps[j])
        loss = actor_weight_loss(data, judge, j)
    land = landscape_on_plane(
        data, loss, role=network, grid=grid, plane=plane, at=np.array([row]), executor=executor
    )
    if judge_step is not None:
        judged_at_its_moment(land)
    size = plane_size(row)
    land.info.update(live_row=row, plane_checkpoints=size, window=list(window))
    return LiveSurface(
        network, row, int(steps[row]), land, landscape_indices(land), size, int(steps[size - 1]), window,
        judge_step,
    )  # fmt: skip
