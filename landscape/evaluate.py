"""``landscape evaluate``: a spacecraft run's final actor flown greedily from random start states,
written as ``OUT.mcap`` (stream ``starts``, one record per start: docs/recording-format.md), ``OUT.rrd``
(final error against start angle, coloured by success) and ``OUT.md``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.evaluation import Evaluation, evaluate
from landscape.args import UsageError
from landscape.outputs import write_text
from landscape.views.plots import Axes2D, data_range, log_axes, log_legend, plot_layout, plot_view, tab_boxes
from telemetry import Recorder, open_recording
from telemetry.files import refuse_existing, replaced_whole
from telemetry.wire import FieldSpec

#: The stream of an evaluation file, one record per start state.
STARTS_STREAM = "starts"
STARTS_FIELDS = [
    FieldSpec("start_attitude", (4,)),
    FieldSpec("start_rate", (3,)),
    FieldSpec("start_angle_deg"),
    FieldSpec("final_attitude_error_deg"),
    FieldSpec("final_angular_rate"),
    FieldSpec("terminated", (), "bool"),
    FieldSpec("steps", (), "int64"),
    FieldSpec("saturation_fraction"),
    FieldSpec("total_cost"),
    FieldSpec("success", (), "bool"),
]
#: Entities and colours of the view.
ROOT = "evaluation"
_SUCCESS, _FAILURE = [90, 200, 110], [230, 80, 80]
_LAYOUT = plot_layout(
    tab_boxes([1], [[1]])[0][0], "final attitude error (deg, log10)", ("success", "failure")
)


def outputs(run: Path, out: str | Path | None, force: bool) -> Path:
    """OUT.mcap (default RUN.evaluate.mcap); refuses an existing OUT.mcap, OUT.rrd or OUT.md unless
    ``force``."""
    out = Path(out) if out is not None else run.with_suffix(".evaluate.mcap")
    if out.suffix != ".mcap":
        raise UsageError(f"{out}: the evaluation file is an .mcap")
    for path in (out, out.with_suffix(".rrd"), out.with_suffix(".md")):
        refuse_existing(path, force)
    return out


def evaluate_file(
    run: str | Path, out: str | Path | None = None, *, force: bool = False, **options
) -> tuple[Evaluation, Path]:
    """Evaluate the final actor of ``run`` (``options``: :func:`analysis.evaluation.evaluate`'s) and
    write OUT.mcap, OUT.rrd and OUT.md; returns the evaluation and OUT.mcap."""
    run = Path(run)
    out = outputs(run, out, force)
    with open_recording(run) as recording:
        result = evaluate(recording, **options)
        run_id, label = recording.run_id, recording.metadata.get("variant", "") or recording.run_id[:8]
    write_stream(out, result, run, run_id)
    markdown = report(result, run)
    rec = rr.RecordingStream("rl-landscape-evaluate", recording_id=run_id)
    with replaced_whole(out.with_suffix(".rrd")) as tmp:
        rec.save(str(tmp), default_blueprint=blueprint(label))
        log_evaluation(rec, f"{ROOT}/final_error", result)
        rec.log(
            f"{ROOT}/report",
            rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        rec.flush()
        rec.disconnect()
    write_text(out.with_suffix(".md"), markdown)
    return result, out


def write_stream(out: Path, e: Evaluation, run: Path, run_id: str) -> None:
    """The evaluation as an MCAP recording: stream ``starts``, record i = start i (its ``step``)."""
    config = {
        "evaluated": str(run),
        "evaluated_run_id": run_id,
        "actor_step": e.actor_step,
        "starts": len(e.success),
        "seed": e.seed,
        "max_angle_deg": e.max_angle_deg,
        "max_rate": e.max_rate,
        "criteria": vars(e.criteria),
    }
    meta = {"producer": "landscape.evaluate"}
    with replaced_whole(out) as tmp, Recorder(tmp, config=config, seed=e.seed, overwrite=True,
                                              extra_metadata=meta) as rec:  # fmt: skip
        rec.add_step_stream(STARTS_STREAM, STARTS_FIELDS)
        rec.start()
        n = len(e.success)
        rec.record_steps(
            STARTS_STREAM, np.arange(n), np.zeros(n, np.int64), np.zeros(n), np.full(n, rec.now_ns()),
            {f.name: np.asarray(getattr(e, f.name)) for f in STARTS_FIELDS},
        )  # fmt: skip


def log_evaluation(rec: rr.RecordingStream, path: str, e: Evaluation) -> None:
    """Final attitude error (log10) against start angle, one point per start, green for a success."""
    y = np.log10(np.maximum(e.final_attitude_error_deg, 1e-6))
    threshold = np.log10(e.criteria.attitude_error_deg)  # the success criterion's line, always shown
    x_range = data_range(np.append(e.start_angle_deg, 0.0))
    axes = Axes2D(x_range, data_range(np.append(y, [threshold - 1, threshold + 1])), "start angle (deg)",
                  "final attitude error (deg, log10)", _LAYOUT, log_y=True)  # fmt: skip
    line = axes.to_view(np.array(x_range), np.array([threshold, threshold]))
    label = f"success: < {e.criteria.attitude_error_deg:g}°"
    criterion = rr.LineStrips2D([line], colors=[[160, 160, 160]], labels=[label])
    rec.log(f"{path}/criterion", criterion, static=True)
    colours = np.where(e.success[:, None], _SUCCESS, _FAILURE).astype(np.uint8)
    rec.log(path, rr.Points2D(axes.to_view(e.start_angle_deg, y), colors=colours,
                              radii=rr.components.Radius.ui_points(4.0)), static=True)  # fmt: skip
    log_axes(rec, path, axes)
    log_legend(rec, path, axes, [("success", _SUCCESS), ("failure", _FAILURE)])


def blueprint(label: str) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Tabs(
            plot_view(f"{ROOT}/final_error", f"{label}: final error against start angle", _LAYOUT),
            rrb.TextDocumentView(origin=f"{ROOT}/report", name="Report"),
        ),
        collapse_panels=True,
    )


def report(e: Evaluation, run: Path) -> str:
    c = e.criteria
    failed = ~e.success
    lines = [
        f"# Evaluation from random start states: `{run}`",
        "",
        f"- the final actor (step {e.actor_step}) flown greedily for one episode from each of "
        f"{len(e.success)} starts: uniformly random axes, angles up to {e.max_angle_deg:g}°, body rates up "
        f"to {e.max_rate:g} rad/s (seed {e.seed})",
        f"- success (final error < {c.attitude_error_deg:g}°, ‖ω‖ < {c.angular_rate:g} rad/s, no "
        f"termination, < {c.saturation_fraction:.0%} of the torque components at the limit): "
        f"**{int(e.success.sum())} of "
        f"{len(e.success)} ({e.success_rate:.0%})**",
        f"- final error: median {np.median(e.final_attitude_error_deg):.3g}°, largest "
        f"{np.max(e.final_attitude_error_deg):.3g}°; terminated: {int(e.terminated.sum())}",
    ]
    if failed.any():
        lines.append(
            f"- the failures started at {np.min(e.start_angle_deg[failed]):.1f}° to "
            f"{np.max(e.start_angle_deg[failed]):.1f}° and ended "
            f"{np.min(e.final_attitude_error_deg[failed]):.3g}° to "
            f"{np.max(e.final_attitude_error_deg[failed]):.3g}° from the target"
        )
    return "\n".join([*lines, ""])
