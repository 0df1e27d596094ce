"""Analyse one recording end to end: every index and supporting view of the paper, as arrays and
dataclasses (the application writes them as a report, an ``.npz`` and a Rerun file)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from analysis import budgets, trajectories
from analysis.errors import AnalysisError
from analysis.evaluation import Evaluation, evaluate
from analysis.executor import Executor
from analysis.grids import (
    DEFAULT_PROBES,
    DEFAULT_RESOLUTION,
    DEFAULT_SAMPLES,
    GridOptions,
    Landscape,
    actor_landscape,
    check_resolution,
    critic_landscape,
)
from analysis.hessian import LANCZOS_BASIS, HessianSpectrum, hessian_plane, hessian_spectrum
from analysis.indices import landscape_indices
from analysis.interpolation import Interpolation, first_to_last, interpolation_t, paper_loss
from analysis.losses import one_value_per_sample
from analysis.networks import MLPSpec, check_device
from analysis.recorded import (
    CHECKPOINT_SETS,
    TRAIN_STREAM,
    RecordedTask,
    checkpoints,
    is_spacecraft,
    network_of,
    objective,
    policy_distribution,
    spread,
    training_loss,
    with_checkpoints,
)
from analysis.timeline import (
    HESSIAN_K,
    HESSIAN_SAMPLES,
    HESSIAN_TOL,
    HESSIAN_TRACE_PROBES,
    MIN_TIMELINE,
    Timeline,
    timeline,
)
from analysis.trajectories import ActorTDTrajectory, StateTD
from analysis.truth import DEFAULT_TRUTH_PROBES, TruthSurface, strided, truth_landscape, truth_work
from telemetry import Recording
from telemetry.format import APPLICATION_ID

#: A run without a variant name is labelled by this many characters of its run id.
_SHORT_RUN_ID = 8


@dataclass(frozen=True)
class AnalysisOptions:
    """What ``landscape analyze`` (and :func:`analyse`) computes.

    Attributes:
        resolution: grid points per axis of every landscape, odd (:func:`check_resolution`).
        samples: recorded (state, action, TD target) samples of the critic landscapes.
        probes: recorded probe states of the actor landscapes.
        device: "cpu" or "cuda", where the grids are evaluated.
        trained_loss: also show, on the same planes, the loss each network trains on (the critic's
            Huber or ½e², the actor's critic value plus its L2 term) beside the paper's.
        critic: which recorded critic the landscapes show and the actor's surface is judged by
            (``critic2``: the twin of a TD3 or SAC run recorded by ``agents.ActorCriticRecorder``).
        critic_output: which output of a multi-output critic (e.g. 1: SB3's second Q-head).
        entropy: the actor's surface with SAC's entropy term, mean α log π(ã|x) − Q(x, ã) (a
            stochastic actor recorded with its distribution); the deterministic mean action otherwise.
        timeline: also K landscapes of each network along training (:mod:`analysis.timeline`), on
            the run's planes; 0: none.
        directions: the planes of the landscapes: "pca" (the trajectory's), "random"
            (filter-normalised) or "hessian" (the top two Hessian eigenvectors at the final
            checkpoint, :func:`analysis.hessian.hessian_plane`).
        hessian: the Hessian's λ_max, λ_min, ratio and trace at the final checkpoint of each network
            (and with ``timeline``, at each of its checkpoints).
        progress: a progress bar (stderr) for the timeline's surfaces.
        checkpoints: which recorded weight vectors make the trajectories, planes and timelines:
            "all", or "episode-ends", the paper's set (the weights at the end of each episode; the
            trainer also records every ``weights_every`` steps).
        max_memory: bytes the intermediate values of one evaluation may take
            (:mod:`analysis.budgets`); None: a quarter of the memory available when it starts.
        max_flops: floating-point operations the analysis may take; an analysis estimated to need
            more is refused before any work.
        truth: also the true cost of the policies on the actor's plane, by greedy flights
            (:mod:`analysis.truth`), beside the critic's view, with their rank correlation and the
            gradient cosine.
        truth_probes: start states of those flights.
        truth_horizon: steps of a flight; None: until γ^t < 1e-3 or the episode's limit.
        truth_stride: the truth on every stride-th point of the actor's grid axes (1: every point).
        starts: also greedy episodes of the final actor from this many random start states
            (:mod:`analysis.evaluation`, spacecraft runs); 0: none.
    """

    resolution: int | tuple[int, int] = DEFAULT_RESOLUTION
    samples: int = DEFAULT_SAMPLES
    probes: int = DEFAULT_PROBES
    device: str = "cpu"
    trained_loss: bool = False
    critic: str = "critic"
    critic_output: int = 0
    entropy: bool = False
    timeline: int = 0
    directions: str = "pca"
    hessian: bool = False
    progress: bool = False
    checkpoints: str = "all"
    max_memory: int | None = None
    max_flops: float = budgets.DEFAULT_FLOPS
    truth: bool = False
    truth_probes: int = DEFAULT_TRUTH_PROBES
    truth_horizon: int | None = None
    truth_stride: int = 1
    starts: int = 0

    def __post_init__(self) -> None:
        check_resolution(self.resolution)
        self.budget  # noqa: B018 (checks both limits)
        if self.checkpoints not in CHECKPOINT_SETS:
            raise AnalysisError(
                f"checkpoints must be one of {', '.join(CHECKPOINT_SETS)}, got {self.checkpoints!r}"
            )
        check_device(self.device)
        if self.directions not in DIRECTIONS:
            raise AnalysisError(f"directions must be one of {', '.join(DIRECTIONS)}, got {self.directions!r}")
        if self.timeline and self.timeline < MIN_TIMELINE:
            raise AnalysisError(f"--timeline needs at least {MIN_TIMELINE} landscapes, got {self.timeline}")
        if self.starts < 0:
            raise AnalysisError(f"starts must be >= 0, got {self.starts}")
        for name in ("samples", "probes", "truth_probes", "truth_stride"):
            if getattr(self, name) < 1:
                raise AnalysisError(f"{name} must be positive, got {getattr(self, name)}")

    @property
    def budget(self) -> budgets.Budget:
        return budgets.Budget.of(self.max_memory, self.max_flops)

    @property
    def grid(self) -> GridOptions:
        planes = "pca" if self.directions == "hessian" else self.directions  # a Hessian plane is passed in
        return GridOptions(resolution=self.resolution, device=self.device, directions=planes)


@dataclass
class RunAnalysis:
    """All four indices and the supporting views of one run."""

    recording_path: Path
    run_id: str
    application_id: str
    label: str
    options: AnalysisOptions
    task: RecordedTask
    critic: Landscape
    actor: Landscape
    critic_indices: dict
    actor_indices: dict
    actor_td: ActorTDTrajectory
    state_td: StateTD
    td_by_episode: dict
    traces: dict
    objective: str  # "cost" (lower is better) or "reward" (the recorded rewards are maximised)
    # with options.trained_loss: the training-loss surfaces, on the planes of critic and actor
    critic_trained: Landscape | None = None
    actor_trained: Landscape | None = None
    critic_trained_indices: dict | None = None
    actor_trained_indices: dict | None = None
    # with options.timeline: K surfaces of each network along training, on the planes above
    critic_timeline: Timeline | None = None
    actor_timeline: Timeline | None = None
    # with options.hessian: the curvature at each network's final checkpoint
    curvature: dict[str, HessianSpectrum] | None = None
    # the paper's loss along the straight line from each network's first checkpoint to its last
    interpolations: dict[str, Interpolation] | None = None
    # the greedy evaluation episode recorded after training (None if the run recorded none)
    evaluation: dict | None = None
    # the recorded cost scaling α_cost of an ADHDP run (TD is in units of c / α_cost; 1 otherwise)
    cost_scale: float = 1.0
    # with options.truth: the true cost of the policies on the actor's plane, beside the critic's view
    truth: TruthSurface | None = None
    # with options.starts: the final actor flown from random start states
    generalisation: Evaluation | None = None

    def timelines(self) -> list[Timeline]:
        return [t for t in (self.critic_timeline, self.actor_timeline) if t is not None]

    def surfaces(self) -> list[tuple[str, Landscape, dict]]:
        """(key, landscape, indices) of every surface computed, the paper's first; the keys are those
        of :data:`landscape.views.analysis.SURFACES` and prefix the surface's arrays in the .npz."""
        out = [("critic", self.critic, self.critic_indices), ("actor", self.actor, self.actor_indices)]
        if self.critic_trained is not None:
            out.append(("critic_trained", self.critic_trained, self.critic_trained_indices))
        if self.actor_trained is not None:
            out.append(("actor_trained", self.actor_trained, self.actor_trained_indices))
        return out


def analyse(
    recording: Recording, options: AnalysisOptions | None = None, *, executor: Executor | None = None
) -> RunAnalysis:
    """Compute everything for one recording (no files written). ``executor`` (:mod:`analysis.executor`;
    default here): where the landscapes' grids, the timeline's surfaces and the Hessians are computed,
    e.g. as Ray tasks (:mod:`landscape.ray_analysis`); at the same thread count, the same to the bit."""
    options = options or AnalysisOptions()
    with budgets.applied(options.budget):
        return _analyse(with_checkpoints(recording, options.checkpoints), options, executor)


def _analyse(recording: Recording, options: AnalysisOptions, executor: Executor | None) -> RunAnalysis:
    check_budget(recording, options)
    if TRAIN_STREAM in recording.step_streams:  # every sample row the analysis reads, in one pass
        total = recording.num_records(TRAIN_STREAM)
        counts = (options.samples, options.probes, HESSIAN_SAMPLES, trajectories.STATE_TD_MAX_POINTS,
                  *([options.truth_probes] if options.truth else []))  # fmt: skip
        if total:
            recording.take(TRAIN_STREAM, np.unique(np.concatenate([spread(total, n) for n in counts])))
    grid = options.grid
    if options.trained_loss:  # refuse before the long work if the recording does not state them
        for network in ("critic", "actor"):
            training_loss(recording, network)
    if options.entropy:  # likewise if the actor has no recorded distribution
        policy_distribution(recording)
    judge = dict(critic=options.critic, critic_output=options.critic_output)
    planes = dict.fromkeys(("critic", "actor"))
    if options.directions == "hessian":
        planes = {
            network: hessian_plane(recording, network, **_HESSIAN_AT_FINAL, **judge, executor=executor)
            for network in planes
        }
    critic = critic_landscape(recording, grid, samples=options.samples, critic=options.critic,
                              output=options.critic_output, plane=planes["critic"],
                              executor=executor)  # fmt: skip
    actor = actor_landscape(recording, grid, probes=options.probes, entropy=options.entropy,
                            plane=planes["actor"], executor=executor, **judge)  # fmt: skip
    trained = {}
    if options.hessian:
        trained["curvature"] = {
            network: hessian_spectrum(
                recording,
                network,
                k=HESSIAN_K,
                trace_probes=HESSIAN_TRACE_PROBES,
                executor=executor,
                **_HESSIAN_AT_FINAL,
                **judge,
            )
            for network in ("critic", "actor")
        }
    if options.trained_loss:
        critic_trained = critic_landscape(
            recording, grid, samples=options.samples, loss="trained", plane=critic.plane,
            critic=options.critic, output=options.critic_output, executor=executor,
        )  # fmt: skip
        actor_trained = actor_landscape(
            recording, grid, probes=options.probes, loss="trained", plane=actor.plane, executor=executor,
            **judge,
        )  # fmt: skip
        trained.update(  # beside --hessian's curvature, not instead of it
            critic_trained=critic_trained,
            actor_trained=actor_trained,
            critic_trained_indices=landscape_indices(critic_trained),
            actor_trained_indices=landscape_indices(actor_trained),
        )
    if options.timeline:
        trained.update(_timelines(recording, options, grid, critic, actor, executor))
    if options.truth:
        tl = trained.get("actor_timeline")
        along = (tl.steps, tl.judge_steps) if tl is not None and tl.judge_steps is not None else None
        trained["truth"] = _truth(recording, options, actor, along, executor)
    if options.starts and is_spacecraft(recording):
        trained["generalisation"] = evaluate(recording, starts=options.starts)
    sizes = dict(samples=options.samples, probes=options.probes, device=options.device)
    trained["interpolations"] = {
        network: first_to_last(paper_loss(recording, network, **sizes, **judge), interpolation_t())
        for network in ("critic", "actor")
    }
    sums = trajectories.train_sums(recording, checkpoints(recording, "actor").steps)
    label = run_label(recording)
    return RunAnalysis(
        recording_path=recording.path,
        run_id=recording.run_id,
        # the training run's, so that both .rrd files merge in the viewer
        application_id=recording.metadata.get("application_id", APPLICATION_ID),
        label=label,
        options=options,
        task=RecordedTask.from_recording(recording),
        critic=critic,
        actor=actor,
        critic_indices=landscape_indices(critic),
        actor_indices=landscape_indices(actor),
        actor_td=trajectories.actor_td_trajectory(recording, sums),
        state_td=trajectories.state_td(recording, sums=sums),
        td_by_episode=trajectories.td_by_episode(recording),
        traces=trajectories.last_episode_traces(recording, sums),
        objective=objective(recording),
        evaluation=trajectories.evaluation_outcome(recording),
        cost_scale=float(((recording.config or {}).get("agent") or {}).get("cost_scale", 1.0)),
        **trained,
    )


def analysis_work(recording: Recording, options: AnalysisOptions) -> float:
    """The floating-point operations of :func:`analyse` with ``options``, estimated from the
    networks' per-sample work before anything is evaluated: every grid point and interpolation
    point on every sample it uses, and every Hessian-vector product (four evaluations) on its."""
    networks = recorded_networks(recording, options.critic, options.critic_output)
    distribution = policy_distribution(recording).program if options.entropy else None
    return _work(recording, options, networks, distribution)


def _work(recording: Recording, options: AnalysisOptions, networks: dict, distribution) -> float:
    """:func:`analysis_work` of the networks already read (``distribution``: the actor's program
    of ``--entropy``, or None)."""
    critic = networks[options.critic]
    actor = networks.get("actor", critic)
    rows, cols = check_resolution(options.resolution)
    surfaces = 1 + options.trained_loss + options.timeline
    # every surface also evaluates the loss at each checkpoint and at its projection on the plane
    recorded = max(recording.vector_count(n) or 0 for n in networks)
    points = surfaces * (rows * cols + 2 * recorded) + len(interpolation_t())
    hessians = int(options.hessian or options.directions == "hessian") + options.hessian * options.timeline
    entropy = distribution.flops if distribution is not None else 0
    work = 0.0
    for net, samples, per_sample in (
        (critic, options.samples, critic.flops_per_sample),
        (actor, options.probes, actor.flops_per_sample + critic.flops_per_sample + entropy),
    ):
        products = min(net.num_params, LANCZOS_BASIS) + HESSIAN_TRACE_PROBES
        work += points * samples * per_sample + hessians * products * 4 * HESSIAN_SAMPLES * per_sample
    if options.truth:
        work += truth_work(recording, options, actor, critic)
    return work


def check_budget(recording: Recording, options: AnalysisOptions) -> None:
    """Refuse, before any work, an analysis whose estimated work (:func:`analysis_work`) exceeds the
    compute budget or whose networks do not fit the memory budget (:func:`check_networks`)."""
    if options.critic not in recording.vector_streams:
        return  # the landscapes refuse it, naming the streams there are
    networks = recorded_networks(recording, options.critic, options.critic_output)
    check_networks(recording, networks, options.critic, max(options.samples, options.probes))
    distribution = None
    if options.entropy:  # the distribution program is evaluated on all the probes at once
        distribution = policy_distribution(recording).program
        where = f"{recording.path}: the actor's distribution"
        budgets.check_memory(
            4 * distribution.activations * options.probes, where, "all probes' intermediate values"
        )
    budgets.check_work(_work(recording, options, networks, distribution), str(recording.path))


def recorded_networks(recording: Recording, critic: str, critic_output: int) -> dict:
    """The evaluators (:func:`analysis.recorded.network_of`) of the critic ``critic`` (its output
    ``critic_output``) and of the actor, those the recording holds, read once."""
    return {
        network: network_of(recording, network, critic_output if network == critic else 0)
        for network in dict.fromkeys((critic, "actor"))
        if network in recording.vector_streams
    }


def check_networks(recording: Recording, networks: dict, critic: str, samples: int) -> None:
    """Refuse a critic that does not give one value per sample, and a network (of
    :func:`recorded_networks`) whose evaluation does not fit the memory budget: a plain MLP is
    evaluated on all ``samples`` at once, a program in chunks of samples (one sample must fit)."""
    for network, net in networks.items():
        where = f"{recording.path}: the {network!r} network"
        if network == critic:
            one_value_per_sample(net, where)
        if isinstance(net, MLPSpec):
            budgets.check_memory(
                4 * net.activation_floats * samples, where, "all samples' intermediate values"
            )
        else:
            budgets.check_memory(4 * net.activation_floats, where, "one sample's intermediate values")


def _truth(recording: Recording, options: AnalysisOptions, actor: Landscape, along, executor) -> TruthSurface:
    """The true-cost surface on the actor landscape's grid (with ``along``, the actor timeline's steps
    and judges: its indices along training), with a progress bar of the grid points flown; the grid on
    ``executor``."""
    from tqdm import tqdm

    rows, cols = (
        len(strided(np.zeros(k), options.truth_stride)) for k in check_resolution(options.resolution)
    )
    with tqdm(total=rows * cols, desc="true-cost flights", unit="point", disable=not options.progress) as bar:
        return truth_landscape(
            recording, actor, probes=options.truth_probes, horizon=options.truth_horizon,
            critic=options.critic, critic_output=options.critic_output, stride=options.truth_stride,
            along=along, progress=bar.update, executor=executor,
        )  # fmt: skip


#: The Hessian at the final checkpoint (``--hessian``, ``--directions hessian``): as along training.
_HESSIAN_AT_FINAL = dict(samples=HESSIAN_SAMPLES, probes=HESSIAN_SAMPLES, tol=HESSIAN_TOL)
#: The planes ``--directions`` offers.
DIRECTIONS = ("pca", "random", "hessian")


def run_label(recording: Recording) -> str:
    """A run's label: its variant (or the start of its run id) and seed, e.g. ``target-seed0``."""
    label = recording.metadata.get("variant", "") or recording.run_id[:_SHORT_RUN_ID]
    return f"{label}-seed{recording.seed}" if recording.seed is not None else label


def _timelines(
    recording: Recording,
    options: AnalysisOptions,
    grid: GridOptions,
    critic: Landscape,
    actor: Landscape,
    executor: Executor | None,
) -> dict:
    """The critic's and the actor's timelines, on the planes of their landscapes, with one progress
    bar for all their surfaces."""
    from tqdm import tqdm

    count = sum(min(options.timeline, len(land.checkpoint_steps)) for land in (critic, actor))
    judge = dict(critic=options.critic, critic_output=options.critic_output, executor=executor)
    with tqdm(total=count, desc="timeline surfaces", unit="surface", disable=not options.progress) as bar:
        return {
            "critic_timeline": timeline(recording, "critic", options.timeline, grid, plane=critic.plane,
                                        samples=options.samples, progress=bar.update, hessian=options.hessian,
                                        **judge),
            "actor_timeline": timeline(recording, "actor", options.timeline, grid, plane=actor.plane,
                                       samples=options.probes, progress=bar.update, hessian=options.hessian,
                                       **judge),
        }  # fmt: skip
