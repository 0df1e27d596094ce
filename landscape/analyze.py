"""``landscape analyze``: one recording's analysis written as ``OUT.rrd`` (beside the training run in the
viewer), ``OUT.npz`` for scripts and ``OUT.md``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from analysis.executor import Executor
from analysis.run import AnalysisOptions, RunAnalysis, analyse
from landscape.outputs import write_npz, write_text
from landscape.reports.analysis import run_report
from landscape.views import analysis as run_views
from telemetry import open_recording
from telemetry.files import refuse_existing, replaced_whole

#: Entity root of a single run's analysis in its .rrd.
ANALYSIS_ROOT = "analysis"

#: The indices of each timeline surface saved as (K,) arrays (NaN where an index does not exist).
TIMELINE_INDICES = ("sharpness", "anisotropy", "basin_fraction", "min", "max", "loss_at_origin")


def _number(x) -> float:
    return float("nan") if x is None else float(x)


def run_arrays(a: RunAnalysis) -> dict[str, np.ndarray]:
    """The results as the arrays of ``.npz`` for scripts: per surface (prefix ``critic``, ``actor``, and
    with the trained loss ``critic_trained``, ``actor_trained``) its grid, plane (``_plane_kind`` "pca" or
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
    if a.truth is not None:
        t = a.truth
        names = ("alphas", "betas", "truth", "critic", "difference", "terminated", "checkpoint_truth",
                 "checkpoint_steps", "starts", "horizon", "gamma", "cost_scale", "rank_correlation",
                 "rank_p_value")  # fmt: skip
        for name in names:
            arrays[f"truth_{name}"] = np.asarray(getattr(t, name))
        for name, values in (t.info.get("along") or {}).items():
            arrays[f"truth_along_{name}"] = np.asarray(values)
        if t.gradient is not None:
            for name in ("cosine", "error", "plane_cosine", "critic", "true", "step"):
                arrays[f"truth_gradient_{name}"] = np.asarray(getattr(t.gradient, name))
    if a.generalisation is not None:
        e = a.generalisation
        fields = ("start_attitude", "start_rate", "start_angle_deg", "final_attitude_error_deg",
                  "final_angular_rate", "terminated", "steps", "saturation_fraction", "success")  # fmt: skip
        for name in fields:
            arrays[f"starts_{name}"] = np.asarray(getattr(e, name))
    return arrays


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
    live_url: str | None = None,
) -> tuple[RunAnalysis, Path]:
    """``landscape analyze``: write OUT.rrd (same application and recording id as the training run),
    OUT.npz and OUT.md (default OUT: RUN.analysis.rrd); returns the analysis and the .rrd path.
    Refuses (before any work) to replace an existing output unless ``force``. ``executor``: as in
    :func:`analyse` (``landscape analyze --ray``: :func:`landscape.ray_analysis.analyse_file_on_ray`);
    ``live_url``: also stream it to the viewer there."""
    options = options or AnalysisOptions()
    mcap = Path(mcap)
    out = analysis_outputs(mcap, out, force)
    with open_recording(mcap) as recording:
        result = analyse(recording, options, executor=executor)
    rec = rr.RecordingStream(result.application_id, recording_id=result.run_id)
    with replaced_whole(out) as tmp:  # an interrupted analysis leaves no half file
        timeline = tuple(run_views.timeline_series(result.critic_timeline)) if result.critic_timeline else ()
        blueprint = run_views.blueprint(
            ANALYSIS_ROOT,
            result.label,
            trained_loss=options.trained_loss,
            traces=result.traces,
            timeline=timeline,
            truth=result.truth is not None,
        )
        sinks = [rr.FileSink(str(tmp))] + ([rr.GrpcSink(live_url)] if live_url is not None else [])
        rec.set_sinks(*sinks, default_blueprint=blueprint)
        run_views.log_run(rec, ANALYSIS_ROOT, result)
        markdown = run_report(result)
        run_views.log_report(rec, f"{ANALYSIS_ROOT}/{run_views.REPORT}", markdown)
        rec.flush()
        rec.disconnect()
    write_npz(out.with_suffix(".npz"), run_arrays(result))
    write_text(out.with_suffix(".md"), markdown)
    return result, out
