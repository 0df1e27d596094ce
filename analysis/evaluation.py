"""Does the final controller regulate from other start states? Greedy episodes of a spacecraft run's
final actor from N random start attitudes (and rates), judged by the run's success criterion.

The starts are :func:`dynamics.random_starts` (uniformly random rotation axes, angles uniform up to a
maximum, optional initial body rates) from a seed of their own; every start flies one whole episode
of the recorded task (its ``max_steps``) in the compiled simulator (:mod:`analysis.rollouts`), with
no exploration noise and no learning, and counts as a success as the run's own greedy evaluation
does (:class:`analysis.trajectories.SuccessCriteria`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from analysis.errors import AnalysisError
from analysis.recorded import STATE_ANGULAR_VELOCITY, checkpoints, is_spacecraft, network_of
from analysis.rollouts import fly_spacecraft, recorded_task
from analysis.trajectories import SuccessCriteria
from dynamics import attitude_error, random_starts
from telemetry import Recording

#: Start states, the largest start angle (degrees) and the largest initial body rate (rad/s) by default.
DEFAULT_STARTS = 64
DEFAULT_MAX_ANGLE_DEG = 60.0
DEFAULT_MAX_RATE = 0.05
#: The starts' own seed by default (not a training seed).
DEFAULT_START_SEED = 12345


@dataclass
class Evaluation:
    """The outcome of one greedy episode per start (every array (N, …), in the start's order)."""

    start_attitude: np.ndarray  # (N, 4) quaternion
    start_rate: np.ndarray  # (N, 3) rad/s
    start_angle_deg: np.ndarray  # (N,)
    final_attitude_error_deg: np.ndarray  # (N,)
    final_angular_rate: np.ndarray  # (N,) rad/s
    terminated: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,)
    saturation_fraction: np.ndarray  # (N,)
    total_cost: np.ndarray  # (N,)
    success: np.ndarray  # (N,) bool
    actor_step: int  # the recorded step of the actor flown
    seed: int
    max_angle_deg: float
    max_rate: float
    criteria: SuccessCriteria

    @property
    def success_rate(self) -> float:
        return float(self.success.mean()) if len(self.success) else float("nan")


def evaluate(
    recording: Recording,
    *,
    starts: int = DEFAULT_STARTS,
    max_angle_deg: float = DEFAULT_MAX_ANGLE_DEG,
    max_rate: float = DEFAULT_MAX_RATE,
    seed: int = DEFAULT_START_SEED,
    attitudes: np.ndarray | None = None,
    rates: np.ndarray | None = None,
    criteria: SuccessCriteria | None = None,
) -> Evaluation:
    """Greedy episodes of the final actor of ``recording`` (a spacecraft run) from ``starts`` random
    start states (or from the given ``attitudes`` (N, 4) and ``rates`` (N, 3))."""
    if not is_spacecraft(recording):
        raise AnalysisError(f"{recording.path}: evaluation from random start states needs a spacecraft run")
    if starts < 1:
        raise AnalysisError(f"starts must be positive, got {starts}")
    if not (0.0 <= max_angle_deg <= 180.0 and 0.0 <= max_rate < np.inf):
        raise AnalysisError(
            f"the start angle must be in [0, 180] degrees and the rate finite and >= 0, got "
            f"{max_angle_deg!r}, {max_rate!r}"
        )
    criteria = criteria or SuccessCriteria()
    task = recorded_task(recording)
    if attitudes is None:
        attitudes, rates, _ = random_starts(
            np.random.default_rng(seed), starts, np.deg2rad(max_angle_deg), max_rate
        )
    attitudes = np.asarray(attitudes, np.float64)
    attitudes = attitudes / np.linalg.norm(attitudes, axis=1, keepdims=True)
    rates = np.zeros((len(attitudes), 3)) if rates is None else np.asarray(rates, np.float64)
    actor = checkpoints(recording, "actor")
    threshold = float((recording.config or {}).get("saturation_threshold", 0.99))
    flights = fly_spacecraft(
        network_of(recording, "actor"), torch.as_tensor(actor.weights[-1:]),
        np.concatenate([attitudes, rates], axis=1), task, gamma=1.0, horizon=task.max_steps,
        saturation_threshold=threshold,
    )  # fmt: skip
    final = flights.final[0]
    error = np.rad2deg(attitude_error(final[:, :4]))
    rate = np.linalg.norm(final[:, STATE_ANGULAR_VELOCITY], axis=1)
    terminated, saturated = flights.terminated[0], flights.saturated[0]
    success = criteria.met(error, rate, terminated, saturated)
    return Evaluation(
        start_attitude=attitudes,
        start_rate=rates,
        start_angle_deg=np.rad2deg(attitude_error(attitudes)),
        final_attitude_error_deg=error,
        final_angular_rate=rate,
        terminated=terminated,
        steps=flights.steps[0],
        saturation_fraction=saturated,
        total_cost=flights.cost[0],
        success=success,
        actor_step=int(actor.steps[-1]),
        seed=seed,
        max_angle_deg=float(max_angle_deg),
        max_rate=float(max_rate),
        criteria=criteria,
    )
