"""Trajectories through training: time – TD – actor PC1, state PC1 – TD, TD by episode, last episode.

The paper's third and fourth indices (Table 1) and the supporting per-episode views.

Units: recorded fields are SI (attitude errors in radians, angular rates in rad/s); what this module
derives from them carries attitude errors in degrees, suffixed ``_deg`` (e.g.
``final_attitude_error_deg``), converted here, once, where the recorded radians are read. Angular
rates stay rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analysis.errors import AnalysisError
from analysis.planes import pca_plane
from analysis.recorded import (
    EPISODE_STREAM,
    STATE_ANGULAR_VELOCITY,
    STATE_QUATERNION,
    RecordedTask,
    checkpoints,
    is_spacecraft,
    spread,
    train_steps,
)
from telemetry import Recording

#: State–TD points returned at most (evenly thinned; the PCA sees every state).
STATE_TD_MAX_POINTS = 20_000
#: A state PCA needs at least this many finite states.
_MIN_STATES = 3
#: Fields of the trainer's per-episode summaries that :func:`td_by_episode` returns (under their
#: own names, but for :data:`_EPISODE_DEGREES`).
_EPISODE_FIELDS = (
    "mean_td",
    "std_td",
    "mean_abs_td",
    "terminated",
    "saturation_fraction",
    "final_attitude_error",
)
#: The recorded per-episode angles (rad) that :func:`td_by_episode` returns in degrees, and as what.
_EPISODE_DEGREES = {"final_attitude_error": "final_attitude_error_deg"}
#: What a user agent's episode summaries add (agents.recorder).
_USER_EPISODE_FIELDS = ("total_reward", "env")


@dataclass
class ActorTDTrajectory:
    steps: np.ndarray  # actor checkpoints
    time: np.ndarray  # training time (s of simulated time across episodes) at each checkpoint
    pc1: np.ndarray  # actor weights' first principal coordinate (0 for a frozen actor)
    td_error: np.ndarray  # mean TD error over the steps since the previous checkpoint
    td_abs: np.ndarray  # mean |TD error| over the same window
    explained_variance: float  # of PC1; NaN if the actor never moved (there is no PC1)
    frozen: bool  # the actor never moved: every checkpoint is the same


def actor_td_trajectory(recording: Recording) -> ActorTDTrajectory:
    """Time – TD – actor-weight PC1 (the paper's third index)."""
    ckpt = checkpoints(recording, "actor")
    steps = ckpt.steps
    if ckpt.moved:
        plane = pca_plane(ckpt.weights)
        pc1, explained = plane.coords[:, 0], float(plane.explained_variance_ratio[0])
    else:  # a frozen actor: no direction of change
        pc1, explained = np.zeros(len(steps)), float("nan")
    train = train_steps(recording)
    td, rec_steps = train["td_error"], train["step"]
    ends = np.searchsorted(rec_steps, steps, side="right")
    starts = np.concatenate([[0], ends[:-1]])
    cum = np.concatenate([[0.0], np.cumsum(np.nan_to_num(td))])
    cum_abs = np.concatenate([[0.0], np.cumsum(np.abs(np.nan_to_num(td)))])
    n = np.maximum(ends - starts, 1)
    dt = RecordedTask.from_recording(recording).require_dt(recording)
    return ActorTDTrajectory(
        steps=steps,
        time=steps * dt,
        pc1=pc1,
        td_error=(cum[ends] - cum[starts]) / n,
        td_abs=(cum_abs[ends] - cum_abs[starts]) / n,
        explained_variance=explained,
        frozen=not ckpt.moved,
    )


@dataclass
class StateTD:
    steps: np.ndarray
    pc1: np.ndarray  # first principal coordinate of the recorded states
    td_error: np.ndarray
    explained_variance: float


def state_td(recording: Recording, max_points: int = STATE_TD_MAX_POINTS) -> StateTD:
    """State PC1 against TD error (the paper's fourth index); PCA over every recorded state, the
    returned points thinned evenly to at most ``max_points``."""
    train = train_steps(recording)
    states = train["state"]
    ok = np.isfinite(states).all(axis=1)
    if ok.sum() < _MIN_STATES:
        raise AnalysisError(f"{recording.path}: fewer than {_MIN_STATES} finite states")
    from sklearn.decomposition import PCA  # imported where used: it takes seconds

    pca = PCA(n_components=1).fit(states[ok])
    idx = spread(len(states), max_points)
    idx = idx[ok[idx]]
    return StateTD(
        steps=train["step"][idx],
        pc1=pca.transform(states[idx])[:, 0],
        td_error=train["td_error"][idx],
        explained_variance=float(pca.explained_variance_ratio_[0]),
    )


def td_by_episode(recording: Recording) -> dict[str, np.ndarray]:
    """Per ended episode, in order: mean, spread (std) and mean |.| of the TD error and whether it
    terminated; for the spacecraft also its torque saturation and final attitude error in degrees
    (``final_attitude_error_deg``; NaN where not recorded), for a user's agent its total reward (from
    the episode summaries, else from the steps). ``episode`` numbers the episodes in the order they
    ended (several environments of a vector env each count their own: ``env`` then says whose)."""
    if EPISODE_STREAM in recording.step_streams:
        ep = recording.scalars(EPISODE_STREAM)
        if len(ep["step"]):
            n = len(ep["step"])
            out = {"episode": ep["episode"] if "env" not in ep else np.arange(n)}
            for name in _EPISODE_FIELDS + _USER_EPISODE_FIELDS:
                if name in ep:
                    value = ep[name]
                elif name in _EPISODE_FIELDS:
                    value = np.full(n, np.nan)
                else:
                    continue
                if name in _EPISODE_DEGREES:
                    name, value = _EPISODE_DEGREES[name], np.rad2deg(value)
                out[name] = value
            return out
    train = train_steps(recording)  # no summaries (e.g. a salvaged run): compute from the steps
    episodes = np.unique(train["episode"])
    rows = [train["episode"] == e for e in episodes]
    td = [train["td_error"][r] for r in rows]
    final_error_deg = (
        np.rad2deg(np.array([train["attitude_error"][r][-1] for r in rows]))
        if "attitude_error" in train
        else np.full(len(episodes), np.nan)
    )
    totals = {"total_reward": np.array([train["reward"][r].sum() for r in rows])} if "reward" in train else {}
    return {
        **totals,
        "episode": episodes,
        "mean_td": np.array([t.mean() for t in td]),
        "std_td": np.array([t.std() for t in td]),
        "mean_abs_td": np.array([np.abs(t).mean() for t in td]),
        "terminated": np.array([bool(train["terminal"][r].any()) for r in rows]),
        "saturation_fraction": np.full(len(episodes), np.nan),  # not recorded per step
        "final_attitude_error_deg": final_error_deg,
    }


def last_episode_traces(recording: Recording) -> dict[str, np.ndarray]:
    """The last episode's states and actions against sim time (and their ``step``): for the
    spacecraft its quaternion, angular velocity and applied torque; for a user's agent ``state`` and
    ``action`` (of the first environment, where a vector env recorded several)."""
    train = train_steps(recording)
    rows = train["env"] == 0 if "env" in train else np.ones(len(train["step"]), bool)
    last = rows & (train["episode"] == train["episode"][rows].max())
    out = {
        "episode": int(train["episode"][rows].max()),
        "sim_time": train["sim_time"][last],
        "step": train["step"][last],
    }
    if is_spacecraft(recording):
        out.update(
            quaternion=train["state"][last, STATE_QUATERNION],
            angular_velocity=train["state"][last, STATE_ANGULAR_VELOCITY],
            torque=train["action"][last],
        )
    else:
        out.update(state=train["state"][last], action=train["action"][last])
    return out


#: The stream of the greedy evaluation episode a training run records after training (agents.train).
EVALUATION_STREAM = "evaluation"


@dataclass(frozen=True)
class SuccessCriteria:
    """When a greedy evaluation episode counts as a success: at its end the attitude error
    and ‖ω‖ are below these, it did not terminate, and fewer than this fraction of its torque
    components were at the limit (|u| ≥ the recorded saturation threshold × the limit)."""

    attitude_error_deg: float = 1.0
    angular_rate: float = 0.01  # rad/s
    saturation_fraction: float = 0.05


def evaluation_outcome(recording: Recording, criteria: SuccessCriteria = SuccessCriteria()) -> dict | None:
    """The recorded greedy evaluation episode's outcome (None when the run recorded none): its steps,
    final attitude error in degrees (``final_attitude_error_deg``, from the recorded radians) and final
    ‖ω‖ (``final_angular_rate``, rad/s), whether it terminated, its saturation fraction, total cost,
    and ``success`` against ``criteria``."""
    if EVALUATION_STREAM not in recording.step_streams:
        return None
    ev = recording.scalars(EVALUATION_STREAM)
    if len(ev["step"]) == 0:
        return None
    task = RecordedTask.from_recording(recording)
    if task.max_torque is None or task.saturation_threshold is None:
        raise AnalysisError(
            f"{recording.path}: an evaluation stream but no task.max_torque and "
            "saturation_threshold in its config"
        )
    saturated = np.abs(ev["action"]) >= task.max_torque * task.saturation_threshold
    out = dict(
        steps=len(ev["step"]),
        final_attitude_error_deg=float(np.rad2deg(ev["attitude_error"][-1])),
        final_angular_rate=float(ev["angular_rate"][-1]),
        terminated=bool(ev["terminal"][-1]),
        saturation_fraction=float(saturated.mean()),
        total_cost=float(ev["cost"].sum()),
    )
    out["success"] = bool(
        out["final_attitude_error_deg"] < criteria.attitude_error_deg
        and out["final_angular_rate"] < criteria.angular_rate
        and not out["terminated"]
        and out["saturation_fraction"] < criteria.saturation_fraction
    )
    return out
