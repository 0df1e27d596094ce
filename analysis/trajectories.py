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

from analysis import budgets
from analysis.errors import AnalysisError
from analysis.planes import pca_plane
from analysis.recorded import (
    EPISODE_STREAM,
    STATE_ANGULAR_VELOCITY,
    STATE_QUATERNION,
    TRAIN_STREAM,
    RecordedTask,
    checkpoints,
    is_spacecraft,
    spread,
    train_steps,
)
from telemetry import Recording

#: State–TD points returned at most (evenly thinned; the PCA sees every state).
STATE_TD_MAX_POINTS = 20_000
#: States wider than this have their PCA fitted on the thinned points (a scatter matrix of every
#: state would cost width² per state).
MAX_MOMENT_WIDTH = 256
#: The most records of the last episode returned (an episode that never ends: its latest ones).
MAX_LAST_EPISODE = 200_000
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


def actor_td_trajectory(recording: Recording, sums: TrainSums | None = None) -> ActorTDTrajectory:
    """Time – TD – actor-weight PC1 (the paper's third index). ``sums``: the train stream's pass
    (:func:`train_sums`), if it was already made."""
    ckpt = checkpoints(recording, "actor")
    steps = ckpt.steps
    if ckpt.moved:
        plane = pca_plane(ckpt.weights)
        pc1, explained = plane.coords[:, 0], float(plane.explained_variance_ratio[0])
    else:  # a frozen actor: no direction of change
        pc1, explained = np.zeros(len(steps)), float("nan")
    windows = (sums or train_sums(recording, steps)).td_windows
    if not np.array_equal(windows.steps, steps):
        windows = train_sums(recording, steps).td_windows
    ends, cum, cum_abs = windows.ends, windows.td, windows.td_abs
    starts = np.concatenate([[0], ends[:-1]])
    n = np.maximum(ends - starts, 1)
    dt = RecordedTask.from_recording(recording).require_dt(recording)
    return ActorTDTrajectory(
        steps=steps,
        time=steps * dt,
        pc1=pc1,
        td_error=(cum - np.concatenate([[0.0], cum[:-1]])) / n,
        td_abs=(cum_abs - np.concatenate([[0.0], cum_abs[:-1]])) / n,
        explained_variance=explained,
        frozen=not ckpt.moved,
    )


@dataclass
class StateTD:
    steps: np.ndarray
    pc1: np.ndarray  # first principal coordinate of the recorded states
    td_error: np.ndarray
    explained_variance: float


def state_td(
    recording: Recording, max_points: int = STATE_TD_MAX_POINTS, sums: TrainSums | None = None
) -> StateTD:
    """State PC1 against TD error (the paper's fourth index); PCA over every recorded finite state
    (from their running mean and scatter, :func:`train_sums`), the returned points thinned evenly to
    at most ``max_points``."""
    train = train_steps(recording)
    moments = (sums or train_sums(recording)).states
    idx = spread(len(train), max_points)
    if moments.wide:  # fitted on the thinned points, within the memory budget
        nbytes = 3 * 8 * len(idx) * moments.width
        budgets.check_memory(nbytes, f"{recording.path}: the state PCA", f"{len(idx):,} states")
    states = train.at("state", idx).reshape(len(idx), -1)
    ok = np.isfinite(states).all(axis=1)
    if moments.wide:
        from sklearn.decomposition import PCA  # imported where used: it takes seconds

        if ok.sum() < _MIN_STATES:
            raise AnalysisError(f"{recording.path}: fewer than {_MIN_STATES} finite states")
        pca = PCA(n_components=1).fit(states[ok])
        mean, component, explained = pca.mean_, pca.components_[0], float(pca.explained_variance_ratio_[0])
    else:
        if moments.n < _MIN_STATES:
            raise AnalysisError(f"{recording.path}: fewer than {_MIN_STATES} finite states")
        values, vectors = np.linalg.eigh(moments.scatter / (moments.n - 1))
        component = vectors[:, -1]
        component = component * np.sign(component[np.argmax(np.abs(component))])  # sklearn's sign
        mean = moments.mean
        explained = float(values[-1] / values.sum()) if values.sum() > 0 else float("nan")
    return StateTD(
        steps=train.at("step", idx)[ok],
        pc1=(states[ok] - mean) @ component,
        td_error=train.at("td_error", idx)[ok],
        explained_variance=explained,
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
    # no summaries (e.g. a salvaged run): per-episode sums from the steps, one chunk at a time
    train = train_steps(recording)
    wanted = [f for f in ("episode", "td_error", "terminal", "attitude_error", "reward") if f in train]
    sums: dict[str, dict[int, float]] = {
        k: {} for k in ("n", "td", "td2", "abs", "terminal", "error", "reward")
    }
    for chunk in train.chunks(*wanted):
        episodes, inverse = np.unique(chunk["episode"], return_inverse=True)
        td = chunk["td_error"]
        last = len(inverse) - 1 - np.unique(inverse[::-1], return_index=True)[1]
        per = {
            "n": np.bincount(inverse).astype(np.float64),
            "td": np.bincount(inverse, td),
            "td2": np.bincount(inverse, td * td),
            "abs": np.bincount(inverse, np.abs(td)),
            "terminal": np.bincount(inverse, chunk["terminal"].astype(np.float64))
            if "terminal" in chunk
            else None,
            "reward": np.bincount(inverse, chunk["reward"]) if "reward" in chunk else None,
        }
        for i, e in enumerate(episodes.tolist()):
            for key, values in per.items():
                if values is not None:
                    sums[key][e] = sums[key].get(e, 0.0) + values[i]
            if "attitude_error" in chunk:
                sums["error"][e] = chunk["attitude_error"][last[i]]  # the episode's latest record
    episodes = np.array(sorted(sums["n"]), dtype=np.int64)

    def per_episode(key: str) -> np.ndarray:
        return np.array([sums[key][e] for e in episodes.tolist()], dtype=np.float64)

    count = per_episode("n")
    mean = per_episode("td") / count
    totals = {"total_reward": per_episode("reward")} if "reward" in train else {}
    return {
        **totals,
        "episode": episodes,
        "mean_td": mean,
        "std_td": np.sqrt(np.maximum(per_episode("td2") / count - mean**2, 0.0)),
        "mean_abs_td": per_episode("abs") / count,
        "terminated": per_episode("terminal") > 0 if "terminal" in train else np.zeros(len(episodes), bool),
        "saturation_fraction": np.full(len(episodes), np.nan),  # not recorded per step
        "final_attitude_error_deg": (
            np.rad2deg(per_episode("error")) if "attitude_error" in train else np.full(len(episodes), np.nan)
        ),
    }


def last_episode_traces(recording: Recording, sums: TrainSums | None = None) -> dict[str, np.ndarray]:
    """The last episode's states and actions against sim time (and their ``step``): for the
    spacecraft its quaternion, angular velocity and applied torque; for a user's agent ``state`` and
    ``action`` (of the first environment, where a vector env recorded several)."""
    latest = (sums or train_sums(recording)).last_episode
    if latest.episode is None:
        raise AnalysisError(f"{recording.path}: the {TRAIN_STREAM!r} stream holds no records")
    last = latest.records()
    out = {"episode": latest.episode, "sim_time": last["sim_time"], "step": last["step"]}
    if is_spacecraft(recording):
        out.update(
            quaternion=last["state"][:, STATE_QUATERNION],
            angular_velocity=last["state"][:, STATE_ANGULAR_VELOCITY],
            torque=last["action"],
        )
    else:
        out.update(state=last["state"], action=last["action"])
    return out


# --- one pass over the train stream ---------------------------------------------------------------


class _TDWindows:
    """Per checkpoint step: the records up to it and the sums of their TD errors (and |TD|)."""

    fields = ("step", "td_error")

    def __init__(self, steps: np.ndarray) -> None:
        self.steps = np.asarray(steps, dtype=np.int64)
        self.ends = np.zeros(len(self.steps), np.int64)
        self.td, self.td_abs = np.zeros(len(self.steps)), np.zeros(len(self.steps))

    def update(self, chunk: dict[str, np.ndarray]) -> None:
        upto = np.searchsorted(chunk["step"], self.steps, side="right")  # the steps are in order
        td = np.nan_to_num(chunk["td_error"])
        self.ends += upto
        self.td += np.concatenate([[0.0], np.cumsum(td)])[upto]
        self.td_abs += np.concatenate([[0.0], np.cumsum(np.abs(td))])[upto]


class _StateMoments:
    """Count, mean and scatter matrix of the finite states, merged chunk by chunk (Chan et al.); for
    states wider than :data:`MAX_MOMENT_WIDTH` (an image, say) nothing: their PCA is fitted on the
    thinned points instead (:func:`state_td`)."""

    def __init__(self, width: int) -> None:
        self.width, self.wide = width, width > MAX_MOMENT_WIDTH
        self.fields = () if self.wide else ("state",)
        self.n, self.mean, self.scatter = 0, None, None

    def update(self, chunk: dict[str, np.ndarray]) -> None:
        if self.wide or not len(chunk["state"]):
            return
        x = chunk["state"].reshape(len(chunk["state"]), -1).astype(np.float64)
        x = x[np.isfinite(x).all(axis=1)]
        if not len(x):
            return
        m = x.mean(axis=0)
        d = x - m
        if self.mean is None:
            self.n, self.mean, self.scatter = len(x), m, d.T @ d
            return
        total, delta = self.n + len(x), m - self.mean
        self.scatter = self.scatter + d.T @ d + np.outer(delta, delta) * self.n * len(x) / total
        self.mean = self.mean + delta * len(x) / total
        self.n = total


class _LatestEpisode:
    """The records of the latest episode of the first environment, kept while the pass goes on."""

    def __init__(self, available: tuple[str, ...]) -> None:
        wanted = ("episode", "env", "sim_time", "step", "state", "action")
        self.fields = tuple(f for f in wanted if f in available)
        self.episode: int | None = None
        self.kept: list[dict[str, np.ndarray]] = []

    def update(self, chunk: dict[str, np.ndarray]) -> None:
        rows = chunk["env"] == 0 if "env" in chunk else np.ones(len(chunk["step"]), bool)
        if not rows.any():
            return
        latest = int(chunk["episode"][rows].max())
        if self.episode is None or latest > self.episode:
            self.episode, self.kept = latest, []
        if latest == self.episode:
            take = rows & (chunk["episode"] == latest)
            self.kept.append({f: chunk[f][take] for f in self.fields})
            while sum(len(k["step"]) for k in self.kept[1:]) >= MAX_LAST_EPISODE:
                self.kept.pop(0)  # an episode that never ends: its latest records

    def records(self) -> dict[str, np.ndarray]:
        return {f: np.concatenate([k[f] for k in self.kept])[-MAX_LAST_EPISODE:] for f in self.fields}


@dataclass
class TrainSums:
    """What one streaming pass over the ``train`` stream gives the trajectories: the TD sums per
    actor checkpoint, the states' moments and the last episode's records."""

    td_windows: _TDWindows
    states: _StateMoments
    last_episode: _LatestEpisode


def train_sums(recording: Recording, actor_steps: np.ndarray | None = None) -> TrainSums:
    """One pass over the ``train`` stream, a chunk at a time (memory: one chunk and one episode),
    for :func:`actor_td_trajectory` (at ``actor_steps``, default the actor's checkpoints),
    :func:`state_td` and :func:`last_episode_traces`."""
    train = train_steps(recording)
    if actor_steps is None:
        actor_steps = (
            recording.vector_timelines("actor")["step"] if "actor" in recording.vector_streams else []
        )
    state = next((f for f in recording.step_streams[TRAIN_STREAM] if f.name == "state"), None)
    width = int(np.prod(state.shape)) if state is not None else 0
    sums = TrainSums(_TDWindows(actor_steps), _StateMoments(width), _LatestEpisode(train.fields))
    parts = (sums.td_windows, sums.states, sums.last_episode)
    fields = tuple(dict.fromkeys(f for part in parts for f in part.fields))
    for chunk in train.chunks(*fields):
        for part in parts:
            part.update(chunk)
    return sums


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

    def met(self, final_attitude_error_deg, final_angular_rate, terminated, saturation_fraction):
        """Whether episodes ending so met the criteria (scalars, or arrays of many episodes)."""
        return (
            (np.asarray(final_attitude_error_deg) < self.attitude_error_deg)
            & (np.asarray(final_angular_rate) < self.angular_rate)
            & ~np.asarray(terminated, dtype=bool)
            & (np.asarray(saturation_fraction) < self.saturation_fraction)
        )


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
        criteria.met(out["final_attitude_error_deg"], out["final_angular_rate"], out["terminated"],
                     out["saturation_fraction"])
    )  # fmt: skip
    return out
