"""``RUN.analysis.md``: the report of one run's analysis, and the words for numbers every report uses."""

from __future__ import annotations

import numpy as np

from analysis import trajectories
from analysis.grids import (
    UNIT_SPAN,
    Landscape,
)
from analysis.hessian import HessianSpectrum
from analysis.indices import BASIN_LEVEL
from analysis.interpolation import Interpolation
from analysis.recorded import (
    RecordedTask,
)
from analysis.run import RunAnalysis
from analysis.timeline import (
    HESSIAN_TOL,
    HESSIAN_TRACE_PROBES,
    Timeline,
)
from analysis.trajectories import ActorTDTrajectory
from landscape.views import analysis as run_views

#: The report compares true and projected losses at this many final checkpoints.
REPORTED_CHECKPOINTS = 3
#: Numbers at least this large (in magnitude) are written in scientific notation.
_SCIENTIFIC_FROM = 1e4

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
    return run_views.SURFACES[key][1]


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
    if a.generalisation is not None:
        e = a.generalisation
        lines.append(
            f"  random starts: {int(e.success.sum())}/{len(e.success)} successes ({e.success_rate:.0%})"
        )
    if a.truth is not None:
        g = a.truth.gradient
        cosine = f"{fmt(g.cosine)} ± {fmt(g.error)}" if g is not None else "n/a"
        lines.append(
            f"  critic vs truth: rank correlation {fmt(a.truth.rank_correlation)}, gradient cosine {cosine}: "
            f"{truth_verdict(a.truth)}"
        )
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
        f"- surface height shown as: {run_views.height_transform(land.values)[1]}",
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
        how = (
            "exact"
            if h.trace_stderr == 0
            else f"± {fmt(h.trace_stderr)} (Hutchinson, {HESSIAN_TRACE_PROBES} probes)"
        )
        lines += [
            f"- {network} (step {h.step}): λ_max {fmt(h.lambda_max)}, λ_min {fmt(h.lambda_min)}, "
            f"λ_min/λ_max {fmt(h.ratio)}, trace {fmt(h.trace)} {how}; top {len(h.eigenvalues)}: "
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


def truth_verdict(t) -> str:
    """Whether the critic's view of the actor's plane agrees with the true cost, in a few words."""
    g = t.gradient
    order = "orders the policies as their true costs do" if t.rank_correlation >= 0.7 else (
        "orders the policies partly as their true costs do" if t.rank_correlation >= 0.3
        else "does not order the policies as their true costs do")  # fmt: skip
    if g is None or not np.isfinite(g.cosine):
        return f"the critic {order}"
    leads = "points the actor downhill on the true cost" if g.cosine >= 0.5 else (
        "points the actor uphill on the true cost" if g.cosine <= -0.2
        else "gives the actor a direction nearly unrelated to the true cost's")  # fmt: skip
    return f"the critic {order}, and its gradient {leads}"


def truth_lines(t) -> list[str]:
    """The true-cost surface beside the critic's view of it."""
    g = t.gradient
    units = "the negated return" if t.info.get("objective") == "reward" else "the task's cost"
    scale = f" (the critic's values × its cost scaling {fmt(t.cost_scale)})" if t.cost_scale != 1 else ""
    lines = [
        "## Critic vs truth on the actor's plane",
        "",
        f"- truth: the discounted cost-to-go Σ γ^t c_t (γ = {t.gamma:g}) of each policy on the plane, flown "
        f"greedily for {t.horizon} steps from {t.start_source}, in {units}; critic's view: mean Ĵ(x, π(x)) "
        f"over the same starts, by the critic of step {t.info.get('critic_step')}{scale}",
        f"- truth over the grid: {fmt(np.nanmin(t.truth))} to {fmt(np.nanmax(t.truth))}; the critic's view: "
        f"{fmt(np.nanmin(t.critic))} to {fmt(np.nanmax(t.critic))}; flights that terminated: "
        f"{np.nanmean(t.terminated):.1%}",
        f"- rank correlation of the two surfaces (Spearman's ρ over {t.truth.size} grid points): "
        f"{fmt(t.rank_correlation)}",
    ]
    if g is not None and not np.isfinite(g.cosine):
        lines.append(
            "- gradient cosine at the final checkpoint: undefined, a gradient is zero in the directions "
            f"compared (critic's: {fmt(float(np.linalg.norm(g.critic)))}, true: "
            f"{fmt(float(np.linalg.norm(g.true)))})"
        )
    elif g is not None:
        lines.append(
            f"- gradient cosine at the final checkpoint (the critic's deterministic policy gradient against "
            f"central differences of the true cost, step {fmt(g.step)}): {fmt(g.cosine)} ± {fmt(g.error)} "
            f"in the plane's two directions and {len(g.true) - 2} random ones; in the plane alone "
            f"{fmt(g.plane_cosine)}"
        )
    lines += [f"- in short: {truth_verdict(t)}", ""]
    along = t.info.get("along")
    if along is not None:
        lines += [
            "Along training (each actor checkpoint of the timeline judged by the critic of its moment):",
            "",
            "| actor step | critic step | rank correlation | gradient cosine |",
            "|---|---|---|---|",
            *(
                f"| {s} | {j} | {fmt(r)} | {fmt(c)} ± {fmt(e)} |"
                for s, j, r, c, e in zip(along["steps"], along["judge_steps"], along["rank_correlation"],
                                         along["cosine"], along["cosine_error"])
            ),
            "",
        ]  # fmt: skip
    return lines


def generalisation_lines(e) -> list[str]:
    """The final actor flown from random start states (:mod:`analysis.evaluation`)."""
    return [
        "## From random start states",
        "",
        f"- the final actor (step {e.actor_step}) flown for one episode from each of {len(e.success)} random "
        f"starts (uniform axes, angles up to {e.max_angle_deg:g}°, rates up to {e.max_rate:g} rad/s, seed "
        f"{e.seed}): {int(e.success.sum())} successes ({e.success_rate:.0%}), {int(e.terminated.sum())} "
        f"terminated; final error median {np.median(e.final_attitude_error_deg):.3g}°, largest "
        f"{np.max(e.final_attitude_error_deg):.3g}° (`landscape evaluate` writes each start's outcome)",
        "",
    ]


def run_report(a: RunAnalysis) -> str:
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
    if a.truth is not None:
        lines += truth_lines(a.truth)
    if a.generalisation is not None:
        lines += generalisation_lines(a.generalisation)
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
        f"{fmt(e['final_attitude_error_deg'])}°, ‖ω‖ {fmt(e['final_angular_rate'])} rad/s, torque "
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
    if not np.isfinite(td["final_attitude_error_deg"][-1]):  # neither recorded: say what is known
        return f"{head} {ended}"
    return (
        f"{head} final attitude error {fmt(td['final_attitude_error_deg'][-1])}°, torque saturation "
        f"{_percent(td['saturation_fraction'][-1], 'not recorded')}{_saturation_rule(a.task)}, {ended}"
    )
