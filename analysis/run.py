"""Analyse one recording end to end: every index, a report, arrays for scripts, and a Rerun file."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from analysis import rerun_log, trajectories
from analysis.errors import AnalysisError
from analysis.executor import Executor
from analysis.grids import (
    DEFAULT_PROBES,
    DEFAULT_RESOLUTION,
    DEFAULT_SAMPLES,
    UNIT_SPAN,
    GridOptions,
    Landscape,
    actor_landscape,
    check_resolution,
    critic_landscape,
)
from analysis.hessian import HessianSpectrum, hessian_plane, hessian_spectrum
from analysis.indices import BASIN_LEVEL, landscape_indices
from analysis.interpolation import Interpolation, first_to_last, interpolation_t, paper_loss
from analysis.networks import check_device
from analysis.recorded import (
    CHECKPOINT_SETS,
    RecordedTask,
    objective,
    policy_distribution,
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
from telemetry import Recording, open_recording
from telemetry.files import refuse_existing, replaced_whole
from telemetry.format import APPLICATION_ID

#: Entity root of a single run's analysis in its .rrd.
ANALYSIS_ROOT = "analysis"
#: The report compares true and projected losses at this many final checkpoints.
REPORTED_CHECKPOINTS = 3
#: Numbers at least this large (in magnitude) are written in scientific notation.
_SCIENTIFIC_FROM = 1e4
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

    def __post_init__(self) -> None:
        check_resolution(self.resolution)
        if self.checkpoints not in CHECKPOINT_SETS:
            raise AnalysisError(
                f"checkpoints must be one of {', '.join(CHECKPOINT_SETS)}, got {self.checkpoints!r}"
            )
        check_device(self.device)
        if self.directions not in DIRECTIONS:
            raise AnalysisError(f"directions must be one of {', '.join(DIRECTIONS)}, got {self.directions!r}")
        if self.timeline and self.timeline < MIN_TIMELINE:
            raise AnalysisError(f"--timeline needs at least {MIN_TIMELINE} landscapes, got {self.timeline}")
        for name in ("samples", "probes"):
            if getattr(self, name) < 1:
                raise AnalysisError(f"{name} must be positive, got {getattr(self, name)}")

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

    def timelines(self) -> list[Timeline]:
        return [t for t in (self.critic_timeline, self.actor_timeline) if t is not None]

    def surfaces(self) -> list[tuple[str, Landscape, dict]]:
        """(key, landscape, indices) of every surface computed, the paper's first; the keys are those
        of :data:`analysis.rerun_log.SURFACES` and prefix the surface's arrays in the .npz."""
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
    e.g. as Ray tasks (:mod:`analysis.distributed`); at the same thread count, the same to the bit."""
    options = options or AnalysisOptions()
    recording = with_checkpoints(recording, options.checkpoints)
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
    sizes = dict(samples=options.samples, probes=options.probes, device=options.device)
    trained["interpolations"] = {
        network: first_to_last(paper_loss(recording, network, **sizes, **judge), interpolation_t())
        for network in ("critic", "actor")
    }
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
        actor_td=trajectories.actor_td_trajectory(recording),
        state_td=trajectories.state_td(recording),
        td_by_episode=trajectories.td_by_episode(recording),
        traces=trajectories.last_episode_traces(recording),
        objective=objective(recording),
        evaluation=trajectories.evaluation_outcome(recording),
        cost_scale=float(((recording.config or {}).get("agent") or {}).get("cost_scale", 1.0)),
        **trained,
    )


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


# --- words for numbers (never "nan" or "inf") ----------------------------------------------------------


def fmt(x: float | None) -> str:
    """A number for the report, or "not finite"."""
    if x is None or not np.isfinite(x):
        return "not finite"
    return f"{x:.3g}" if abs(x) < _SCIENTIFIC_FROM else f"{x:.3e}"


def _percent(x: float | None, missing: str) -> str:
    return f"{x:.1%}" if x is not None and np.isfinite(x) else missing


def anisotropy_text(indices: dict) -> str:
    """The anisotropy index, or which direction is flat (then there is no ratio)."""
    flat = indices["flat_direction"]
    if flat == "both":
        return "flat along both directions"
    if flat is not None:
        return f"flat along direction {flat}"
    return fmt(indices["anisotropy"])


def _plane_kind_text(land: Landscape) -> str:
    """Which kind of plane, and for a random one, why."""
    if land.plane.kind in ("pca", "hessian"):
        return f"{'PCA' if land.plane.kind == 'pca' else 'Hessian'} plane"
    return "random plane" if land.info["moved"] else f"random plane: the {land.info['network']} never moved"


def plane_text(land: Landscape) -> str:
    """Which plane a surface lies on, and why."""
    n, steps = len(land.checkpoint_steps), land.checkpoint_steps
    if land.plane.kind == "pca":
        return f"trajectory PCA of {n} checkpoints (steps {steps[0]}–{steps[-1]}), origin = final checkpoint"
    if land.plane.kind == "hessian":
        return (
            "the top two Hessian eigenvectors of the paper's loss at the final checkpoint (the origin), "
            f"{n} checkpoints (steps {steps[0]}–{steps[-1]}) projected"
        )
    if not land.info["moved"]:
        return (
            f"{_plane_kind_text(land)} ({n} identical checkpoints), so PCA has no plane; "
            "filter-normalised random directions through its weights"
        )
    return f"{_plane_kind_text(land)}: filter-normalised random directions, origin = final checkpoint"


def explained_variance_text(land: Landscape) -> str:
    ratio = land.plane.explained_variance_ratio
    if land.plane.kind == "pca":
        return f"PC1 {ratio[0]:.1%}, PC2 {ratio[1]:.1%}"
    if land.plane.kind == "hessian" and np.all(np.isfinite(ratio)):
        return f"of the trajectory's variance, direction 1 {ratio[0]:.1%}, direction 2 {ratio[1]:.1%}"
    return f"none ({_plane_kind_text(land)})"


def actor_pc1_text(traj: ActorTDTrajectory) -> str:
    """What the actor weights' PC1 explains, or that there is none."""
    if traj.frozen:
        return "none: the actor never moved (every checkpoint is the same)"
    return f"explains {_percent(traj.explained_variance, 'not finite')} of the actor-weight variance"


def _title(key: str) -> str:
    return rerun_log.SURFACES[key][1]


def summary_lines(a: RunAnalysis) -> list[str]:
    """A few lines for the terminal: each surface's range and indices, and the actor's PC1."""
    lines = []
    for key, land, idx in a.surfaces():
        name = _title(key).removesuffix(" landscape").lower()
        lines.append(
            f"  {name:<20} min {fmt(idx['min'])}  max {fmt(idx['max'])}  sharpness {fmt(idx['sharpness'])}  "
            f"anisotropy {anisotropy_text(idx)}  ({_plane_kind_text(land)})"
        )
    lines.append(f"  actor PC1: {actor_pc1_text(a.actor_td)}")
    return lines


def _task_line(task: RecordedTask) -> str:
    if task.time_unit == "steps":  # a user's env recorded without a time step
        return "- time in environment steps (no time step recorded)"
    dt = f"{task.dt:g} {task.time_unit}" if task.dt is not None else "not recorded"
    if task.max_torque is None:  # a user's environment: no torque limit to state
        return f"- time step {dt}"
    return f"- time step {dt}; torque limit ±{task.max_torque:g} N·m per axis"


def _saturation_rule(task: RecordedTask) -> str:
    if task.max_torque is None or task.saturation_threshold is None:
        return ""
    return f" (|M| ≥ {task.saturation_threshold:.0%} of the {task.max_torque:g} N·m limit)"


def _critic_shown(land: Landscape) -> str:
    """Which recorded critic (and output) a critic surface shows, where it is not the first."""
    stream, output = land.info.get("stream", "critic"), land.info.get("output", 0)
    if land.info["network"] != "critic" or (stream == "critic" and output == 0):
        return ""
    return f" (critic {stream!r}" + (f", output {output})" if output else ")")


def _span_text(land: Landscape) -> str:
    if len(land.plane.coords) and np.any(land.plane.coords):
        return "weight units; trajectory span"
    return f"the checkpoints do not extend along the plane: {UNIT_SPAN:g} direction length"


def _surface_lines(key: str, land: Landscape, idx: dict) -> list[str]:
    p = land.plane
    critic = land.info["network"] == "critic"
    residuals = (
        f"median {np.median(p.residuals):.3f}, max {np.max(p.residuals):.3f}"
        if p.kind in ("pca", "hessian")
        else "none (a random plane is not fitted to the checkpoints)"
    )
    shown = REPORTED_CHECKPOINTS
    return [
        f"## {_title(key)}",
        "",
        f"- loss shown: {land.loss}{_critic_shown(land)}",
        f"- plane: {plane_text(land)}",
        f"- explained variance: {explained_variance_text(land)}",
        f"- grid {len(land.alphas)}×{len(land.betas)}, "
        f"α ∈ ±{land.alphas[-1]:.4g}, β ∈ ±{land.betas[-1]:.4g} "
        f"({_span_text(land)} × {1 + land.info['margin']:.2f})",
        f"- {land.info['samples']} {'samples' if critic else 'probe states'} "
        f"spread over steps {land.sample_steps[0]}–{land.sample_steps[-1]}",
        f"- loss range on the grid: {fmt(idx['min'])} … {fmt(idx['max'])}; "
        f"at the origin {fmt(idx['loss_at_origin'])}"
        f"; non-finite: {idx['nonfinite_fraction']:.1%}",
        f"- off-plane residual ‖d − Pd‖/‖d‖: {residuals}",
        f"- true loss vs loss at the projection (last {shown} checkpoints): "
        + ", ".join(
            f"{fmt(t)} vs {fmt(q)}"
            for t, q in zip(land.checkpoint_values[-shown:], land.checkpoint_plane_values[-shown:])
        ),
        f"- sharpness {fmt(idx['sharpness'])}; curvature α {fmt(idx['curvature_alpha'])}, "
        f"β {fmt(idx['curvature_beta'])}; anisotropy {anisotropy_text(idx)}; "
        f"basin (≤ min + {BASIN_LEVEL:.0%} of range) {idx['basin_fraction']:.1%} of the grid",
        f"- surface height shown as: {rerun_log.height_transform(land.values)[1]}",
        "",
    ]


def _interpolation_lines(lines_by_network: dict[str, Interpolation]) -> list[str]:
    """The paper's loss on the straight line from the first checkpoint to the last (Goodfellow et al.)."""
    lines = ["## From the first checkpoint to the last, in a straight line", ""]
    for network, line in lines_by_network.items():
        barrier = "none (never above the worse end)" if line.barrier == 0 else fmt(line.barrier)
        lines.append(
            f"- {network} (steps {line.steps[0]} → {line.steps[1]}, ‖Δw‖ {fmt(line.distance)}): L(0) "
            f"{fmt(line.loss_a)}, L(1) {fmt(line.loss_b)}, max over t ∈ [{line.t[0]:g}, {line.t[-1]:g}] "
            f"{fmt(np.nanmax(line.values))}; "
            f"barrier max L(t) − max(L(0), L(1)) on [0, 1]: {barrier}"
        )
    return [*lines, ""]


def _curvature_lines(spectra: dict[str, HessianSpectrum]) -> list[str]:
    """The Hessian at each network's final checkpoint, in words."""
    lines = ["## Curvature at the final checkpoints (Hessian)", ""]
    for network, h in spectra.items():
        lines += [
            f"- {network} (step {h.step}): λ_max {fmt(h.lambda_max)}, λ_min {fmt(h.lambda_min)}, "
            f"λ_min/λ_max {fmt(h.ratio)}, trace {fmt(h.trace)} ± {fmt(h.trace_stderr)} (Hutchinson, "
            f"{HESSIAN_TRACE_PROBES} probes); top {len(h.eigenvalues)}: "
            + ", ".join(fmt(v) for v in h.eigenvalues),
            f"  - of {h.description}; Lanczos to {HESSIAN_TOL:g} relative",
        ]
    return [*lines, ""]


def _timeline_lines(tl: Timeline) -> list[str]:
    """A table of one network's landscapes along training: step, sample window and indices."""
    first, judged = tl.surfaces[0], tl.judge_steps is not None
    header = "| step | samples from steps | loss at the checkpoint | sharpness | anisotropy | basin |"
    if tl.hessian:
        header += " λ_max | λ_min | λ_min/λ_max | trace |"
    lines = [
        f"## {tl.network.capitalize()} landscapes along training ({len(tl.steps)} checkpoints)",
        "",
        f"- loss: {first.loss}, each surface on the samples of its own window of the run (the steps nearer "
        "to its checkpoint than to any other); all on the plane above, so they are comparable",
        "",
        header + (" judged by the critic of step |" if judged else ""),
        "|---" * (header.count("|") - 1 + judged) + "|",
    ]
    for k, (land, idx) in enumerate(zip(tl.surfaces, tl.indices)):
        row = (
            f"| {tl.steps[k]} | {tl.windows[k][0]}–{tl.windows[k][1]} | {fmt(land.checkpoint_values[0])} | "
            f"{fmt(idx['sharpness'])} | {anisotropy_text(idx)} | {idx['basin_fraction']:.1%} |"
        )
        if tl.hessian:
            h = {name: tl.hessian[name][k] for name in ("lambda_max", "lambda_min", "ratio", "trace")}
            row += " " + " | ".join(fmt(v) for v in h.values()) + " |"
        lines.append(row + (f" {tl.judge_steps[k]} |" if judged else ""))
    return [*lines, ""]


def report_markdown(a: RunAnalysis) -> str:
    """The run's report: the task, then per surface the loss it shows, its plane, explained
    variance, span, grid range, residuals and indices, then the trajectories."""
    lines = [
        f"# Loss-landscape report: {a.label}",
        "",
        f"Recording `{a.recording_path}`, run id `{a.run_id}`.",
        "",
        _task_line(a.task),
        "",
        f"Checkpoints: {_checkpoint_set_text(a)}.",
        "",
    ]
    for key, land, idx in a.surfaces():
        lines += _surface_lines(key, land, idx)
    if a.interpolations:
        lines += _interpolation_lines(a.interpolations)
    if a.curvature:
        lines += _curvature_lines(a.curvature)
    for tl in a.timelines():
        lines += _timeline_lines(tl)
    td = a.td_by_episode
    last_time = a.traces["sim_time"][-1] if len(a.traces["sim_time"]) else 0.0
    lines += [
        "## TD and trajectories",
        "",
        f"- actor-weight PC1: {actor_pc1_text(a.actor_td)}",
        f"- state PC1 explains {_percent(a.state_td.explained_variance, 'not finite')} of the state variance",
        f"- TD by episode: first {fmt(td['mean_td'][0])} ± {fmt(td['std_td'][0])}, "
        f"last {fmt(td['mean_td'][-1])} ± {fmt(td['std_td'][-1])} over {len(td['episode'])} episodes",
        _last_episode_line(a, last_time),
        *([_evaluation_line(a.evaluation)] if a.evaluation else []),
        "",
    ]
    return "\n".join(lines)


def _checkpoint_set_text(a: RunAnalysis) -> str:
    n = {"critic": len(a.critic.checkpoint_steps), "actor": len(a.actor.checkpoint_steps)}
    which = "every recorded one"
    if a.options.checkpoints != "all":
        which = "the episode ends only (the paper's set)"
    return f"{which}: {n['critic']} of the critic, {n['actor']} of the actor"


def _evaluation_line(e: dict) -> str:
    """The greedy evaluation episode's outcome, against the success criteria."""
    c = trajectories.SuccessCriteria()
    ended = "terminated" if e["terminated"] else "not terminated"
    return (
        f"- greedy evaluation episode (no noise, no learning; {e['steps']} steps): final attitude error "
        f"{fmt(np.rad2deg(e['final_attitude_error']))}°, ‖ω‖ {fmt(e['final_angular_rate'])} rad/s, torque "
        f"saturation {_percent(e['saturation_fraction'], 'n/a')}, {ended}: "
        + ("**success**" if e["success"] else "not a success")
        + f" (< {c.attitude_error_deg:g}°, < {c.angular_rate:g} rad/s, "
        f"< {c.saturation_fraction:.0%} saturated, "
        "no termination)"
    )


def _last_episode_line(a: RunAnalysis, last_time: float) -> str:
    """The last episode's outcome: the spacecraft's attitude error and saturation, or a user agent's
    total reward (each only where recorded)."""
    td, ended = a.td_by_episode, "terminated" if a.td_by_episode["terminated"][-1] else "not terminated"
    length = f"{last_time:.4g} {a.task.time_unit}" + (" simulated" if a.task.time_unit == "s" else "")
    head = f"- last episode (episode {a.traces['episode']}, {length}):"
    if "total_reward" in td:
        return f"{head} total {a.objective} {fmt(td['total_reward'][-1])}, {ended}"
    if not np.isfinite(td["final_attitude_error"][-1]):  # neither recorded: say what is known
        return f"{head} {ended}"
    return (
        f"{head} final attitude error {fmt(np.rad2deg(td['final_attitude_error'][-1]))}°, torque saturation "
        f"{_percent(td['saturation_fraction'][-1], 'not recorded')}{_saturation_rule(a.task)}, {ended}"
    )


#: The indices of each timeline surface saved as (K,) arrays (NaN where an index does not exist).
TIMELINE_INDICES = ("sharpness", "anisotropy", "basin_fraction", "min", "max", "loss_at_origin")


def _number(x) -> float:
    return float("nan") if x is None else float(x)


def save_arrays(a: RunAnalysis, path: Path) -> None:
    """The results as ``.npz`` for scripts: per surface (prefix ``critic``, ``actor``, and with the
    trained loss ``critic_trained``, ``actor_trained``) its grid, plane (``_plane_kind`` "pca" or
    "random"), checkpoints and ``_loss`` (what it shows); then ``actor_td_``, ``state_td_``,
    ``td_by_episode_``, ``last_episode_`` and (when recorded) ``evaluation_`` arrays."""
    arrays = {}
    for prefix, land, _ in a.surfaces():
        arrays.update(
            {
                f"{prefix}_loss": np.asarray(land.loss),
                f"{prefix}_plane_kind": np.asarray(land.plane.kind),
                f"{prefix}_alphas": land.alphas,
                f"{prefix}_betas": land.betas,
                f"{prefix}_values": land.values,
                f"{prefix}_finite": land.finite,
                f"{prefix}_origin": land.plane.origin,
                f"{prefix}_directions": land.plane.directions,
                f"{prefix}_explained_variance_ratio": land.plane.explained_variance_ratio,
                f"{prefix}_coords": land.plane.coords,
                f"{prefix}_residuals": land.plane.residuals,
                f"{prefix}_checkpoint_steps": land.checkpoint_steps,
                f"{prefix}_checkpoint_values": land.checkpoint_values,
                f"{prefix}_checkpoint_plane_values": land.checkpoint_plane_values,
                f"{prefix}_sample_steps": land.sample_steps,
            }
        )
    for tl in a.timelines():
        prefix = f"timeline_{tl.network}"
        arrays[f"{prefix}_steps"], arrays[f"{prefix}_windows"] = tl.steps, tl.windows
        arrays[f"{prefix}_values"], arrays[f"{prefix}_coords"] = tl.values(), tl.coords
        for name in ("checkpoint_values", "checkpoint_plane_values"):
            arrays[f"{prefix}_{name}"] = np.array([getattr(land, name)[0] for land in tl.surfaces])
        for name in TIMELINE_INDICES:
            arrays[f"{prefix}_{name}"] = np.array([_number(idx[name]) for idx in tl.indices])
        if tl.judge_steps is not None:
            arrays[f"{prefix}_judge_steps"] = tl.judge_steps
        for name, series in tl.hessian.items():
            arrays[f"{prefix}_{name}"] = series
    for network, line in (a.interpolations or {}).items():
        for name in ("t", "values", "steps", "distance", "barrier"):
            arrays[f"interpolation_{network}_{name}"] = np.asarray(getattr(line, name))
    for network, h in (a.curvature or {}).items():
        for name in (
            "step",
            "eigenvalues",
            "lambda_max",
            "lambda_min",
            "trace",
            "trace_stderr",
            "sample_steps",
        ):
            arrays[f"hessian_{network}_{name}"] = np.asarray(getattr(h, name))
        arrays[f"hessian_{network}_ratio"] = np.asarray(_number(h.ratio))
    arrays.update({f"actor_td_{k}": np.asarray(v) for k, v in vars(a.actor_td).items()})
    arrays.update({f"state_td_{k}": np.asarray(v) for k, v in vars(a.state_td).items()})
    arrays.update({f"td_by_episode_{k}": np.asarray(v) for k, v in a.td_by_episode.items()})
    arrays.update({f"last_episode_{k}": np.asarray(v) for k, v in a.traces.items()})
    arrays.update({f"evaluation_{k}": np.asarray(v) for k, v in (a.evaluation or {}).items()})
    np.savez_compressed(path, **arrays)


def analysis_outputs(mcap: Path, out: str | Path | None, force: bool) -> Path:
    """OUT.rrd of :func:`analyse_file` (default RUN.analysis.rrd); refuses, before any work, an
    existing OUT.rrd, OUT.npz or OUT.md unless ``force``."""
    out = Path(out) if out is not None else mcap.with_suffix(".analysis.rrd")
    for path in (out, out.with_suffix(".npz"), out.with_suffix(".md")):
        refuse_existing(path, force)
    return out


def analyse_file(
    mcap: str | Path,
    out: str | Path | None = None,
    options: AnalysisOptions | None = None,
    *,
    force: bool = False,
    executor: Executor | None = None,
) -> tuple[RunAnalysis, Path]:
    """``landscape analyze``: write OUT.rrd (same application and recording id as the training run),
    OUT.npz and OUT.md (default OUT: RUN.analysis.rrd); returns the analysis and the .rrd path.
    Refuses (before any work) to replace an existing output unless ``force``. ``executor``: as in
    :func:`analyse` (``landscape analyze --ray``: :func:`analysis.distributed.analyse_file_on_ray`)."""
    options = options or AnalysisOptions()
    mcap = Path(mcap)
    out = analysis_outputs(mcap, out, force)
    with open_recording(mcap) as recording:
        result = analyse(recording, options, executor=executor)
    rec = rr.RecordingStream(result.application_id, recording_id=result.run_id)
    with replaced_whole(out) as tmp:  # an interrupted analysis leaves no half file
        timeline = tuple(rerun_log.timeline_series(result.critic_timeline)) if result.critic_timeline else ()
        blueprint = rerun_log.blueprint(
            ANALYSIS_ROOT,
            result.label,
            trained_loss=options.trained_loss,
            traces=result.traces,
            timeline=timeline,
        )
        rec.save(str(tmp), default_blueprint=blueprint)
        rerun_log.log_run(rec, ANALYSIS_ROOT, result)
        markdown = report_markdown(result)
        rerun_log.log_report(rec, f"{ANALYSIS_ROOT}/{rerun_log.REPORT}", markdown)
        rec.flush()
        rec.disconnect()
    save_arrays(result, out.with_suffix(".npz"))
    out.with_suffix(".md").write_text(markdown)
    return result, out
