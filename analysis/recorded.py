"""What the analyzers read from a training recording: the contract with ``agents/train.py``.

Everything is read through :class:`telemetry.Recording`; this module is the one place that names
the trainer's streams, fields, layout keys and config entries.

* Step stream ``train`` (one record per step t): ``state`` x_t (7: q0..q3, ω1..ω3), ``action`` the
  applied, clipped torque u_t (3, N·m), ``td_target`` y_t and ``td_error`` y_t − J(x_t, u_t) (in the
  scaled-cost units the critic trains in), ``attitude_error`` (rad), ``terminal``, and the
  ``step``/``episode``/``sim_time`` timelines.
* Step stream ``episodes`` (one record per episode end): ``mean_td``, ``std_td``, ``mean_abs_td``,
  ``terminated``, ``saturation_fraction``, ``final_attitude_error`` (rad).

Recorded attitude errors are radians; the analyzers' outputs carry them in degrees, suffixed ``_deg``
(converted in :mod:`analysis.trajectories`).
* Vector streams ``actor``, ``critic`` (and ``target_critic``): the flat weights after the update of
  the recorded step. Their layout JSON holds ``mlp`` (see :class:`analysis.networks.MLPSpec`),
  ``dim`` and ``training_loss`` (what the network is trained to minimise, see :func:`training_loss`).
* Config: ``task.dt`` (s), ``task.max_torque`` (N·m) and ``saturation_threshold`` (the fraction of
  the torque limit that counts as saturated).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from analysis import budgets
from analysis.errors import AnalysisError
from analysis.networks import MLPSpec, ProgramNetwork
from analysis.programs import Program
from telemetry import Recording, StreamNotFoundError
from telemetry.format import layout_metadata
from telemetry.metadata import MetadataError, parse_json

#: The trainer's per-step stream and its per-episode summaries.
TRAIN_STREAM = "train"
EPISODE_STREAM = "episodes"
#: The layout key that states a network's training loss.
TRAINING_LOSS_KEY = "training_loss"
#: Where the quaternion q0..q3 and the angular velocity ω1..ω3 (rad/s) sit in a recorded state.
STATE_QUATERNION = slice(0, 4)
STATE_ANGULAR_VELOCITY = slice(4, 7)
#: At least this many checkpoints make a trajectory (and a PCA plane).
MIN_CHECKPOINTS = 3


@dataclass(frozen=True)
class Checkpoints:
    """The recorded weight vectors of one network."""

    network: str
    steps: np.ndarray  # (N,) recorded steps
    weights: np.ndarray  # (N, D) float32
    spec: MLPSpec

    @property
    def moved(self) -> bool:
        """False if every checkpoint equals the last one (e.g. an actor frozen for the whole run)."""
        return bool(np.any(self.weights != self.weights[-1]))


#: Which recorded checkpoints the analyzers use: every one, or the paper's set, the weights at the
#: end of each episode (the trainer also records every ``weights_every`` steps).
CHECKPOINT_SETS = ("all", "episode-ends")


class EpisodeEndCheckpoints:
    """A recording whose vector streams hold only the checkpoints recorded at an episode's last step
    (the steps of the ``episodes`` stream): the paper's checkpoint set. Everything else is the
    recording's own."""

    def __init__(self, recording: Recording) -> None:
        if EPISODE_STREAM not in recording.step_streams:
            raise AnalysisError(
                f"{recording.path}: --checkpoints episode-ends needs the {EPISODE_STREAM!r} stream, "
                "which this recording does not have"
            )
        self._recording = recording
        self.episode_end_steps = recording.scalars(EPISODE_STREAM)["step"]

    def __getattr__(self, name):
        return getattr(self._recording, name)

    def vectors(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        steps, weights = self._recording.vectors(name)
        keep = np.isin(steps, self.episode_end_steps)
        return steps[keep], weights[keep]


def with_checkpoints(recording: Recording, which: str) -> Recording:
    """``recording`` with the checkpoint set ``which`` (one of :data:`CHECKPOINT_SETS`)."""
    if which == "all":
        return recording
    if which == "episode-ends":
        return EpisodeEndCheckpoints(recording)  # type: ignore[return-value]
    raise AnalysisError(f"unknown checkpoint set {which!r}; choose from {', '.join(CHECKPOINT_SETS)}")


def checkpoints(recording: Recording, network: str, output: int = 0) -> Checkpoints:
    """The ``network`` vector stream, with at least :data:`MIN_CHECKPOINTS` checkpoints (``output``:
    which output of a multi-output network the evaluator shows, see :func:`network_of`)."""
    if network not in recording.vector_streams:
        raise AnalysisError(
            f"{recording.path}: the recording has no {network!r} weight vectors "
            f"(vector streams: {sorted(recording.vector_streams) or 'none'})"
        )
    dim, where = recording.vector_streams[network], f"{recording.path}: the {network!r} checkpoints"
    count = recording.vector_count(network)
    if count is not None:  # before reading them: the matrix is held whole
        budgets.check_memory(4 * count * dim, where, f"{count:,} checkpoints of {dim:,} weights")
        steps, weights = recording.vectors(network)
    else:  # a salvaged file: its indexes are lost, so the budget is kept while reading
        parts, held = [], 0
        for batch in recording.iter_vectors(network):
            held += len(batch[0])
            budgets.check_memory(
                4 * held * dim, where, f"more than {held - len(batch[0]):,} checkpoints of {dim:,} weights"
            )
            parts.append(batch)
        steps = np.concatenate([np.zeros(0, np.int64), *(p[0] for p in parts)])
        weights = np.concatenate([np.zeros((0, dim), np.float32), *(p[1] for p in parts)])
    if len(steps) < MIN_CHECKPOINTS:
        raise AnalysisError(
            f"{recording.path}: only {len(steps)} {network!r} checkpoints; need at least {MIN_CHECKPOINTS}"
        )
    return Checkpoints(network, steps, weights, network_of(recording, network, output))


#: The layout key naming the attachment that holds a network's program (recorded user agents).
PROGRAM_KEY = "program"
#: Which output of a multi-output critic program (e.g. SB3's twin Q-heads) the landscapes show.
DEFAULT_OUTPUT = 0


def network_of(recording: Recording, network: str, output: int = DEFAULT_OUTPUT) -> MLPSpec | ProgramNetwork:
    """The evaluator of a recorded network: the trainer's plain MLP from its ``mlp`` layout, or a
    user's network from the program its layout names (validated before anything is built; nothing
    in a recording is executed or unpickled)."""
    layout = recording.layouts.get(network, {})
    if set(layout) <= {"dim"}:
        raise AnalysisError(
            f"{recording.path}: the recording holds no layout for the {network!r} weights (its "
            f"{layout_metadata(network)!r} metadata record is missing)"
        )
    if "mlp" in layout:
        return MLPSpec.from_layout(layout)
    if layout.get("kind") == PROGRAM_KEY:
        return ProgramNetwork(_program(recording, network, layout, f"{network!r} program"), output)
    raise AnalysisError(
        f"{recording.path}: the {network!r} layout describes an unknown kind of network "
        f"(neither an 'mlp' nor a {PROGRAM_KEY!r}: keys {sorted(layout)})"
    )


#: The most bytes of a network program's JSON (its buffers travel inside it, base64).
MAX_PROGRAM_BYTES = 256 * 2**20


def _program(recording: Recording, network: str, layout: dict, what: str) -> Program:
    """The validated program the ``layout`` names (under ``program``) for the vectors of ``network``."""
    source = f"{recording.path}: {what}"
    try:
        data = parse_json(
            recording.attachment(layout[PROGRAM_KEY]), "the program", max_bytes=MAX_PROGRAM_BYTES
        )
    except (KeyError, TypeError, StreamNotFoundError, UnicodeDecodeError, MetadataError) as exc:
        raise AnalysisError(f"{source} cannot be read ({exc})") from None
    program = Program.from_json(data, source=source)
    if program.dim != recording.vector_streams.get(network):
        raise AnalysisError(f"{source} has {program.dim} parameters, its vectors do not")
    return program


#: The actor layout's key describing a stochastic actor's distribution (SAC), and its one kind.
DISTRIBUTION_KEY, SQUASHED_GAUSSIAN = "distribution", "squashed_gaussian"
#: The train stream's field holding SAC's entropy coefficient α at each step.
ENTROPY_FIELD = "entropy_coef"


@dataclass(frozen=True)
class PolicyDistribution:
    """A stochastic actor's recorded distribution: ``program`` maps the actor's weights and states to
    (mean, log_std) of u, the action is tanh(u)·scale + bias (``squash``: action_scale, action_bias,
    log_prob_epsilon), and ``alpha`` is the entropy coefficient at the last recorded step."""

    program: Program
    squash: dict
    alpha: float


def policy_distribution(recording: Recording, network: str = "actor") -> PolicyDistribution:
    """The distribution the ``network`` layout records (``agents.ActorCriticRecorder``'s
    ``policy_distribution``, e.g. SAC's), or an :class:`AnalysisError` naming what is missing."""
    layout = recording.layouts.get(network, {})
    spec = layout.get(DISTRIBUTION_KEY)
    if spec is None:
        raise AnalysisError(
            f"{recording.path}: the {network!r} layout records no policy distribution (the entropy term "
            "needs a stochastic actor recorded with policy_distribution, e.g. SAC)"
        )
    try:
        if spec["kind"] != SQUASHED_GAUSSIAN:
            raise AnalysisError(f"{recording.path}: unknown policy distribution kind {spec['kind']!r}")
        squash = {k: spec[k] for k in ("action_scale", "action_bias", "log_prob_epsilon")}
        scale, bias = (np.asarray(squash[k], dtype=np.float64) for k in ("action_scale", "action_bias"))
        eps = float(squash["log_prob_epsilon"])
    except (KeyError, TypeError, ValueError) as exc:
        raise AnalysisError(
            f"{recording.path}: the {network!r} policy distribution is malformed ({exc})"
        ) from None
    program = _program(recording, network, spec, f"{network!r} policy distribution program")
    act = program.output_shapes[0][-1] if program.num_outputs == 2 else None
    if act is None or scale.shape != (act,) or bias.shape != (act,) or not eps > 0:
        raise AnalysisError(
            f"{recording.path}: the {network!r} policy distribution must give (mean, log_std) with one "
            "action_scale and action_bias per action dimension"
        )
    train = train_steps(recording)
    if ENTROPY_FIELD not in train or not len(train):
        raise AnalysisError(f"{recording.path}: the {TRAIN_STREAM!r} stream has no {ENTROPY_FIELD!r} field")
    return PolicyDistribution(program, squash, float(train.at(ENTROPY_FIELD, [len(train) - 1])[0]))


#: What the recorded ``reward`` or cost means: minimised ("cost", the paper's ADHDP) or maximised.
OBJECTIVES = ("cost", "reward")


def objective(recording: Recording) -> str:
    """``"cost"`` (the critic estimates a cost-to-go: lower is better) or ``"reward"`` (a return:
    higher is better), as the config states; recordings of our own trainer are costs."""
    sense = (recording.config or {}).get("objective", "cost")
    if sense not in OBJECTIVES:
        raise AnalysisError(f"{recording.path}: unknown objective {sense!r} (cost or reward)")
    return sense


def is_spacecraft(recording: Recording) -> bool:
    """A recording of the paper's spacecraft (our ADHDP trainer): its states are quaternion and body
    rates, its actions torques, and its episodes record attitude error and saturation."""
    return recording.metadata.get("producer") == SPACECRAFT_PRODUCER


#: The ``producer`` metadata of the ADHDP trainer's recordings.
SPACECRAFT_PRODUCER = "agents.train"


class TrainRows:
    """The ``train`` stream as the analyzers read it, never whole: its length (from the chunk
    indexes), every column at chosen rows (one streaming pass, kept), chosen columns whole, or chosen
    columns chunk by chunk. Memory does not grow with the run beyond the columns asked whole."""

    def __init__(self, recording: Recording) -> None:
        if TRAIN_STREAM not in recording.step_streams:
            raise AnalysisError(f"{recording.path}: no {TRAIN_STREAM!r} step stream")
        self.recording = recording
        self.fields = recording.step_fields(TRAIN_STREAM)

    def __len__(self) -> int:
        return self.recording.num_records(TRAIN_STREAM)

    def __contains__(self, field: str) -> bool:
        return field in self.fields

    def at(self, field: str, rows: np.ndarray) -> np.ndarray:
        """``field`` at ``rows`` (indices from 0, in any order)."""
        unique, back = np.unique(np.asarray(rows, dtype=np.int64), return_inverse=True)
        return self.recording.take(TRAIN_STREAM, unique)[field][back.reshape(-1)]

    def columns(self, *fields: str) -> dict[str, np.ndarray]:
        """``fields`` of every record (e.g. ``step``: 8 bytes a record)."""
        return self.recording.scalars(TRAIN_STREAM, fields)

    def chunks(self, *fields: str) -> Iterator[dict[str, np.ndarray]]:
        """``fields`` chunk by chunk (a few thousand records each), in order."""
        return self.recording.iter_scalars(TRAIN_STREAM, fields)


def train_steps(recording: Recording) -> TrainRows:
    """The ``train`` stream (:class:`TrainRows`)."""
    return TrainRows(recording)


def spread(n_total: int, n: int) -> np.ndarray:
    """``n`` indices spread evenly over ``range(n_total)``, first and last included."""
    if n_total == 0:
        raise AnalysisError("the recording holds no training steps")
    return np.unique(np.linspace(0, n_total - 1, min(n, n_total)).round().astype(np.int64))


def training_loss(recording: Recording, network: str) -> dict:
    """The training loss the layout of ``network`` states, e.g. ``{"kind": "huber", "kappa": 1.0}``,
    ``{"kind": "half_squared"}`` (critic) or ``{"kind": "critic_value", "l2": 0.1}`` (actor)."""
    layout = recording.layouts.get(network, {})
    if TRAINING_LOSS_KEY not in layout:
        raise AnalysisError(
            f"{recording.path}: the {network!r} layout does not state its training loss (no "
            f"{TRAINING_LOSS_KEY!r} key), so the trained-loss landscapes cannot be computed"
        )
    loss = layout[TRAINING_LOSS_KEY]
    if not isinstance(loss, dict) or "kind" not in loss:
        raise AnalysisError(f"{recording.path}: the {network!r} training loss {loss!r} has no 'kind'")
    return loss


@dataclass(frozen=True)
class RecordedTask:
    """The physical facts of the recorded task (None where the recording does not state them)."""

    dt: float | None  # control period (s)
    max_torque: float | None  # actuator limit per axis (N·m)
    saturation_threshold: float | None  # |torque| ≥ this fraction of the limit counts as saturated
    time_unit: str = "s"  # of dt and sim_time ("steps" for a user's env without a time step)

    @classmethod
    def from_recording(cls, recording: Recording) -> RecordedTask:
        config = recording.config or {}
        task = config.get("task", {})

        def number(value) -> float | None:
            return None if value is None else float(value)

        return cls(
            dt=number(task.get("dt")),
            max_torque=number(task.get("max_torque")),
            saturation_threshold=number(config.get("saturation_threshold")),
            time_unit=str(task.get("time_unit", "s")),
        )

    def require_dt(self, recording: Recording) -> float:
        if self.dt is None:
            raise AnalysisError(f"{recording.path}: the recorded config has no task.dt (the time step)")
        return self.dt
