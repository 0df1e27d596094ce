"""Analyse one recording end to end: every index, a report, arrays for scripts, and a Rerun file."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr

from analysis import rerun_log
from analysis.core import (
    ActorTDTrajectory,
    AnalysisError,
    Landscape,
    StateTD,
    actor_landscape,
    actor_td_trajectory,
    critic_landscape,
    landscape_indices,
    last_episode_traces,
    state_td,
    td_by_episode,
)
from telemetry import Recording, open_recording
from telemetry.errors import RecordingExistsError


@dataclass
class RunAnalysis:
    """All four indices and the supporting views of one run."""

    recording_path: Path
    run_id: str
    application_id: str
    label: str
    critic: Landscape
    actor: Landscape
    critic_indices: dict
    actor_indices: dict
    actor_td: ActorTDTrajectory
    state_td: StateTD
    td_by_episode: dict
    traces: dict
    height_rules: dict


def analyse(
    recording: Recording, *, resolution: int = 51, samples: int = 2048, probes: int = 512, device: str = "cpu"
) -> RunAnalysis:
    """Compute everything for one recording (no files written)."""
    critic = critic_landscape(recording, resolution=resolution, samples=samples, device=device)
    actor = actor_landscape(recording, resolution=resolution, probes=probes, device=device)
    label = recording.metadata.get("variant", "") or recording.run_id[:8]
    if recording.seed is not None:
        label = f"{label}-seed{recording.seed}"
    return RunAnalysis(
        recording.path,
        recording.run_id,
        recording.metadata.get("application_id", "rl-landscape"),  # the training run's, so both merge
        label,
        critic,
        actor,
        landscape_indices(critic),
        landscape_indices(actor),
        actor_td_trajectory(recording),
        state_td(recording),
        td_by_episode(recording),
        last_episode_traces(recording),
        {},
    )


def _fmt(x: float) -> str:
    return "nan" if not np.isfinite(x) else (f"{x:.3g}" if abs(x) < 1e4 else f"{x:.3e}")


def report_markdown(a: RunAnalysis) -> str:
    """The run's report: explained variances, spans, grid ranges, residuals, min/max and indices."""
    lines = [
        f"# Loss-landscape report: {a.label}",
        "",
        f"Recording `{a.recording_path}`, run id `{a.run_id}`.",
        "",
    ]
    for title, land, idx in (
        ("Critic match loss", a.critic, a.critic_indices),
        ("Actor loss (final critic frozen)", a.actor, a.actor_indices),
    ):
        p = land.plane
        lines += [
            f"## {title}",
            "",
            f"- plane: {land.info['directions']}, origin = final checkpoint; "
            f"{len(land.checkpoint_steps)} checkpoints "
            f"(steps {land.checkpoint_steps[0]}–{land.checkpoint_steps[-1]})",
            f"- explained variance: PC1 {p.explained_variance_ratio[0]:.1%}, "
            f"PC2 {p.explained_variance_ratio[1]:.1%}",
            f"- grid {len(land.alphas)}×{len(land.betas)}, "
            f"α ∈ ±{land.alphas[-1]:.4g}, β ∈ ±{land.betas[-1]:.4g} "
            f"(weight units; trajectory span × {1 + land.info['margin']:.2f})",
            f"- {land.info['samples']} {'samples' if land.name.startswith('critic') else 'probe states'} "
            f"spread over steps {land.sample_steps[0]}–{land.sample_steps[-1]}",
            f"- loss range on the grid: {_fmt(idx['min'])} … {_fmt(idx['max'])}; "
            f"at the origin {_fmt(idx['loss_at_origin'])}"
            f"; non-finite: {idx['nonfinite_fraction']:.1%}",
            f"- off-plane residual ‖d − Pd‖/‖d‖: median {np.median(p.residuals):.3f}, "
            f"max {np.max(p.residuals):.3f}",
            "- true loss vs loss at the projection (last 3 checkpoints): "
            + ", ".join(
                f"{_fmt(t)} vs {_fmt(q)}"
                for t, q in zip(land.checkpoint_values[-3:], land.checkpoint_plane_values[-3:])
            ),
            f"- sharpness {_fmt(idx['sharpness'])}; curvature α {_fmt(idx['curvature_alpha'])}, "
            f"β {_fmt(idx['curvature_beta'])}; anisotropy {_fmt(idx['anisotropy'])}; "
            f"basin (≤ min + 10% of range) {idx['basin_fraction']:.1%} of the grid",
            f"- surface height shown as: {a.height_rules.get(land.name, 'linear')}",
            "",
        ]
    td = a.td_by_episode
    lines += [
        "## TD and trajectories",
        "",
        f"- actor-weight PC1 explains {a.actor_td.explained_variance:.1%} of the weight variance",
        f"- state PC1 explains {a.state_td.explained_variance:.1%} of the state variance",
        f"- TD by episode: first {_fmt(td['mean_td'][0])} ± {_fmt(td['std_td'][0])}, "
        f"last {_fmt(td['mean_td'][-1])} ± {_fmt(td['std_td'][-1])} over {len(td['episode'])} episodes",
        f"- last episode: final attitude error {np.rad2deg(td['final_attitude_error'][-1]):.2f}°, "
        f"torque saturation {td['saturation_fraction'][-1]:.1%}, "
        f"{'terminated' if td['terminated'][-1] else 'not terminated'}",
        "",
    ]
    return "\n".join(lines)


def save_arrays(a: RunAnalysis, path: Path) -> None:
    """The results as ``.npz`` for scripts (keys are prefixed critic_/actor_/...)."""
    arrays = {}
    for prefix, land in (("critic", a.critic), ("actor", a.actor)):
        arrays.update(
            {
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
    arrays.update({f"actor_td_{k}": np.asarray(v) for k, v in vars(a.actor_td).items()})
    arrays.update({f"state_td_{k}": np.asarray(v) for k, v in vars(a.state_td).items()})
    arrays.update({f"td_by_episode_{k}": np.asarray(v) for k, v in a.td_by_episode.items()})
    arrays.update({f"last_episode_{k}": np.asarray(v) for k, v in a.traces.items()})
    np.savez_compressed(path, **arrays)


def log_run(rec: rr.RecordingStream, root: str, a: RunAnalysis) -> None:
    """Every view of one analysed run under entity ``root``."""
    a.height_rules["critic_match_loss"] = rerun_log.log_landscape(rec, f"{root}/critic_landscape", a.critic)[
        "height_rule"
    ]
    a.height_rules["actor_loss"] = rerun_log.log_landscape(rec, f"{root}/actor_landscape", a.actor)[
        "height_rule"
    ]
    rerun_log.log_actor_td(rec, f"{root}/time_td_actor_pc1", a.actor_td)
    rerun_log.log_state_td(rec, f"{root}/state_td", a.state_td)
    rerun_log.log_td_by_episode(rec, f"{root}/td_by_episode", a.td_by_episode)
    rerun_log.log_traces(rec, f"{root}/last_episode", a.traces)


def _claim(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise RecordingExistsError(path, "already exists; refusing to overwrite (use --force)")
    if path.is_dir():
        raise RecordingExistsError(path, "is a directory")


def analyse_file(
    mcap: str | Path,
    out: str | Path | None = None,
    *,
    resolution: int = 51,
    samples: int = 2048,
    probes: int = 512,
    device: str = "cpu",
    force: bool = False,
) -> tuple[RunAnalysis, Path]:
    """``landscape analyze``: write OUT.rrd (same application and recording id as the training run),
    OUT.npz and OUT.md; returns the analysis and the .rrd path."""
    mcap = Path(mcap)
    out = Path(out) if out is not None else mcap.with_suffix(".analysis.rrd")
    targets = [out, out.with_suffix(".npz"), out.with_suffix(".md")]
    for path in targets:
        _claim(path, force)
    if resolution < 3 or resolution % 2 == 0:
        raise AnalysisError(
            f"--resolution must be odd and >= 3 so the origin is a grid point, got {resolution}"
        )
    with open_recording(mcap) as recording:
        result = analyse(recording, resolution=resolution, samples=samples, probes=probes, device=device)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(result.application_id, recording_id=result.run_id)
    # Write beside the target and rename at the end: an interrupted analysis leaves no half file.
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".partial", dir=out.parent)
    os.close(fd)
    try:
        rec.save(tmp, default_blueprint=rerun_log.blueprint("analysis", result.label))
        log_run(rec, "analysis", result)
        markdown = report_markdown(result)
        rerun_log.log_report(rec, "analysis/report", markdown)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    save_arrays(result, out.with_suffix(".npz"))
    out.with_suffix(".md").write_text(markdown)
    return result, out
