"""Landscapes along training (``landscape analyze --timeline K``): how each surface moves while the
critic chases its moving TD target.

K checkpoints are taken evenly among the recorded ones (the first and the last included). Each gets
one surface of each network, on one fixed plane per network — the run's own plane (trajectory PCA),
the same for all K, so that the surfaces are comparable — with the checkpoint's own position marked:

* critic: the critic match loss (or, with ``loss="trained"``, the critic's training loss) on the
  recorded (state, action, TD target) samples of the checkpoint's *window*, the part of the run
  nearer to it than to any other of the K (its Voronoi cell on the step axis), so each surface is
  judged by the targets of its own moment;
* actor: the actor loss on probe states from the same window, under the critic of that moment (the
  last critic checkpoint at or before the step; the first if none) frozen.

Samples are spread evenly over the window's recorded steps (``samples``/``probes`` at most).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from analysis.errors import AnalysisError
from analysis.executor import INLINE, Executor, Pending
from analysis.grids import (
    GridOptions,
    Landscape,
    LossChoice,
    LossData,
    actor_weight_loss,
    critic_weight_loss,
    landscape_on_plane,
)
from analysis.hessian import OneRow, curvature, naming
from analysis.indices import landscape_indices
from analysis.losses import WeightLoss
from analysis.planes import Plane
from analysis.recorded import checkpoints
from telemetry import Recording

#: At least two landscapes make a timeline.
MIN_TIMELINE = 2


#: Curvature along training (``hessian=True``): Hessian samples (or probe states) per window, Lanczos
#: tolerance and Hutchinson probes (where the trace is not exact). Looser and smaller than
#: :func:`analysis.hessian_spectrum`'s defaults, so that K checkpoints of two networks fit in
#: seconds (λ to ~1e-3 relative).
HESSIAN_SAMPLES, HESSIAN_TOL, HESSIAN_TRACE_PROBES, HESSIAN_K = 512, 1e-3, 16, 5


@dataclass
class Timeline:
    """K landscapes of one network along training, on one plane.

    Attributes:
        network: "critic" or "actor".
        steps: (K,) the recorded steps of the K checkpoints.
        windows: (K, 2) the first and last recorded step whose samples judge each surface.
        judge_steps: (K,) for the actor, the step of the critic checkpoint that judged each surface.
        surfaces: the K landscapes (``checkpoint_*`` fields: that checkpoint only).
        indices: :func:`analysis.indices.landscape_indices` of each surface.
        hessian: with ``hessian=True``, (K,) series ``lambda_max``, ``lambda_min`` (the top-k's
            largest and the Hessian's smallest eigenvalue), ``ratio`` (λ_min/λ_max), ``trace`` and
            ``trace_stderr`` (0 where the trace is exact, else Hutchinson's) of the loss at each
            checkpoint (:mod:`analysis.hessian`, float64, on :data:`HESSIAN_SAMPLES` of the window's
            samples); else empty.
    """

    network: str
    steps: np.ndarray
    windows: np.ndarray
    judge_steps: np.ndarray | None
    surfaces: list[Landscape]
    indices: list[dict]
    hessian: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def plane(self) -> Plane:
        return self.surfaces[0].plane

    @property
    def coords(self) -> np.ndarray:
        """(K, 2) each checkpoint's position on the plane."""
        return np.stack([s.plane.coords[i] for s, i in zip(self.surfaces, self._rows)])

    @property
    def _rows(self) -> list[int]:
        return [s.info["timeline_row"] for s in self.surfaces]

    def values(self) -> np.ndarray:
        """(K, A, B) the surfaces stacked."""
        return np.stack([s.values for s in self.surfaces])


def timeline_rows(n_checkpoints: int, count: int) -> np.ndarray:
    """``count`` checkpoint indices spread evenly over ``n_checkpoints``, first and last included."""
    if count < MIN_TIMELINE:
        raise AnalysisError(f"a timeline needs at least {MIN_TIMELINE} landscapes, got {count}")
    return np.unique(np.linspace(0, n_checkpoints - 1, min(count, n_checkpoints)).round().astype(np.int64))


def windows(train_steps: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(K, 2) for each of the sorted ``steps``, the first and last recorded train step nearer to it
    than to its neighbours (ties to the earlier checkpoint)."""
    edges = np.concatenate([[-np.inf], (steps[:-1] + steps[1:]) / 2.0, [np.inf]])
    out = np.zeros((len(steps), 2), np.int64)
    for k in range(len(steps)):
        inside = train_steps[(train_steps > edges[k]) & (train_steps <= edges[k + 1])]
        out[k] = (inside[0], inside[-1]) if len(inside) else (steps[k], steps[k])
    return out


def window_rows(train_steps: np.ndarray, window: np.ndarray, n: int) -> np.ndarray:
    """Up to ``n`` rows of the sorted ``train_steps``, evenly over steps ``window[0]``..``window[1]``."""
    lo, hi = np.searchsorted(train_steps, window[0]), np.searchsorted(train_steps, window[1], side="right")
    return rows_between(int(lo), int(hi), n, window)


def rows_between(lo: int, hi: int, n: int, window) -> np.ndarray:
    """Up to ``n`` of the rows ``lo``..``hi`` − 1 spread evenly, first and last included (those of the
    steps ``window``, named when there are none)."""
    if hi <= lo:
        raise AnalysisError(f"no recorded samples between steps {window[0]} and {window[1]}")
    return lo + np.unique(np.linspace(0, hi - lo - 1, min(n, hi - lo)).round().astype(np.int64))


def judged_at_its_moment(land: Landscape) -> None:
    """Name an actor surface's loss by its judge: the critic of that moment, not the final one."""
    land.loss = land.loss.replace("final critic frozen", "the critic of that moment frozen")


def timeline(
    recording: Recording,
    network: str,
    count: int,
    grid: GridOptions | None = None,
    *,
    plane: Plane,
    samples: int,
    loss: LossChoice = "paper",
    critic: str = "critic",
    critic_output: int = 0,
    progress=None,
    hessian: bool = False,
    executor: Executor | None = None,
) -> Timeline:
    """``count`` landscapes of ``network`` ("critic" or "actor") along the run, on ``plane`` (the
    run's own landscape's plane: pass ``critic_landscape(...).plane``). ``samples``: samples (critic)
    or probe states (actor) per window. ``critic``/``critic_output``: which critic (the critic's own
    surfaces, or the actor's judge). ``progress``: called once per surface (e.g. a tqdm update).
    ``executor`` (:mod:`analysis.executor`; default here): evaluates each surface's grid, and each
    checkpoint's Hessian, begun before its surface and collected at the end."""
    grid = grid or GridOptions()
    if network not in ("critic", "actor"):
        raise AnalysisError(f"a timeline is of the 'critic' or the 'actor', not {network!r}")
    stream = critic if network == "critic" else "actor"
    data = LossData.read(recording, stream, samples, grid, loss, critic_output if network == "critic" else 0)
    ckpt = data.ckpt
    rows = timeline_rows(len(ckpt.steps), count)
    steps = ckpt.steps[rows]
    train = data.train.columns("step")["step"]
    wins = windows(train, steps)
    judge = checkpoints(recording, critic, critic_output) if network == "actor" else None
    surfaces, indices, judged, spectra = [], [], [], []
    for k, row in enumerate(rows):
        window_data = replace(data, rows=window_rows(train, wins[k], samples))
        j = None
        if judge is None:
            weight_loss = critic_weight_loss(window_data)
        else:
            j = max(0, int(np.searchsorted(judge.steps, steps[k], side="right")) - 1)
            judged.append(int(judge.steps[j]))
            weight_loss = actor_weight_loss(window_data, judge, j)
        if hessian:
            window = replace(data, rows=window_rows(train, wins[k], HESSIAN_SAMPLES))
            with naming(recording.path):  # the inline executor computes it at once
                spectra.append(_curvature(window, row, judge, j, seed=grid.seed, executor=executor or INLINE))
        at = np.array([row])
        land = landscape_on_plane(
            window_data, weight_loss, role=network, grid=grid, plane=plane, at=at, executor=executor
        )
        if judge is not None:
            judged_at_its_moment(land)
        land.info.update(timeline_step=int(steps[k]), timeline_row=int(row), window=wins[k].tolist())
        surfaces.append(land)
        indices.append(landscape_indices(land))
        if progress is not None:
            progress()
    with naming(recording.path):
        spectra = [pending.result() for pending in spectra]
    series = {}
    if spectra:
        series = {name: np.array([sp[name] for sp in spectra], dtype=np.float64) for name in spectra[0]}
    return Timeline(
        network, steps, wins, np.array(judged) if judge is not None else None, surfaces, indices, series
    )


def _curvature(
    data: LossData, row: int, judge, judge_row: int | None, *, seed: int, executor: Executor
) -> Pending:
    """The Hessian's extremes and trace of the paper's loss at checkpoint ``row``, on ``data``'s rows,
    in float64 (the surface's own loss, built by the same functions: :func:`critic_weight_loss` or
    :func:`actor_weight_loss`), computed on ``executor``."""
    data = replace(data, dtype=torch.float64, device=torch.device("cpu"))  # where the HVPs run
    loss = critic_weight_loss(data) if judge is None else actor_weight_loss(data, judge, judge_row)
    return executor.submit(_curvature_numbers, loss, data.ckpt.weights[row], seed)


def _curvature_numbers(loss: WeightLoss, weights: np.ndarray, seed: int) -> dict[str, float]:
    c = curvature(
        OneRow(loss),
        weights,
        HESSIAN_K,
        trace_probes=HESSIAN_TRACE_PROBES,
        seed=seed,
        tol=HESSIAN_TOL,
    )
    top = float(c.eigenvalues[0])
    return {
        "lambda_max": top,
        "lambda_min": c.lambda_min,
        "ratio": c.lambda_min / top if top != 0 else np.nan,
        "trace": c.trace,
        "trace_stderr": c.trace_stderr,
    }
