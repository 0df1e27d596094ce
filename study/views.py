"""``study.rrd``: every run's figure set (the per-run views of :mod:`analysis.rerun_log`), one tab per
variant, a comparison tab and the report."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.rerun_log import colormap, log_run, run_rows, td_plot_height, td_plot_strips
from study.run import StudyResult

#: Opacity of the ± spread lines drawn around a mean curve.
SPREAD_ALPHA = 90


def run_root(variant: str, seed: int) -> str:
    """Entity path of one run's views in study.rrd."""
    return f"{variant}/seed{seed}"


def write_study_rrd(result: StudyResult, path: Path, markdown: str, live_url: str | None = None) -> None:
    rec = rr.RecordingStream("rl-landscape", recording_id=f"study-{time.strftime('%Y%m%dT%H%M%S')}")
    bp = study_blueprint(result)
    if live_url:
        rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(live_url), default_blueprint=bp)
    else:
        rec.save(str(path), default_blueprint=bp)
    for variant, runs in result.runs.items():
        for run in runs:
            log_run(rec, run_root(variant, run.seed), run.analysis)
    log_comparison(rec, result)
    rec.log("report", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()


def _scalars(rec: rr.RecordingStream, path: str, episodes: np.ndarray, values: np.ndarray) -> None:
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn("episode", sequence=episodes)],
        columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)),  # a copy: Rerun aliases
    )


def log_comparison(rec: rr.RecordingStream, result: StudyResult) -> None:
    """Mean |TD| by episode of all variants overlaid (mean ± spread over seeds), and bar charts."""
    finals, saturations, curves = [], [], []
    for variant, runs in result.runs.items():
        rows = [r.analysis.td_by_episode for r in runs]
        n = min(len(r["mean_abs_td"]) for r in rows)
        stack = np.stack([np.asarray(r["mean_abs_td"][:n], float) for r in rows])
        mean, spread = stack.mean(axis=0), (stack.std(axis=0) if len(runs) > 1 else None)
        curves.append((variant, mean, spread))
        episodes = np.arange(n)
        _scalars(rec, f"comparison/td_by_episode/{variant}/mean_abs_td", episodes, mean)
        if spread is not None:
            _scalars(rec, f"comparison/td_by_episode/{variant}/plus_std", episodes, mean + spread)
            _scalars(rec, f"comparison/td_by_episode/{variant}/minus_std", episodes, mean - spread)
        finals.append(np.mean([np.rad2deg(r["final_attitude_error"][-1]) for r in rows]))
        saturations.append(np.mean([r["saturation_fraction"][-1] for r in rows]))
    n = min(len(c[1]) for c in curves)
    series, labels, colours = [], [], []
    for k, (variant, mean, spread) in enumerate(curves):
        colour = colormap(np.array([k / max(len(curves) - 1, 1)]))[0].tolist()
        series.append(mean[:n])
        labels.append(f"{variant}: mean |TD|")
        colours.append(colour)
        if spread is not None:
            for sign in (1, -1):
                series.append(mean[:n] + sign * spread[:n])
                labels.append(f"{variant}: ±std over seeds")
                colours.append([*colour, SPREAD_ALPHA])
    strips, _ = td_plot_strips(np.arange(n), series, td_plot_height(n))
    rec.log("comparison/td_plot", rr.LineStrips2D(strips, colors=colours, labels=labels), static=True)
    rec.log("comparison/final_attitude_error_deg", rr.BarChart(np.array(finals)), static=True)
    rec.log("comparison/torque_saturation", rr.BarChart(np.array(saturations)), static=True)
    legend = "Bars, left to right: " + ", ".join(result.runs)
    rec.log("comparison/legend", rr.TextDocument(legend), static=True)


def study_blueprint(result: StudyResult) -> rrb.Blueprint:
    """One tab per variant (its first seed's figure set, the paper's layout), the comparison, the report."""
    tabs = [
        rrb.Vertical(*run_rows(run_root(variant, runs[0].seed)), name=variant)
        for variant, runs in result.runs.items()
    ]
    comparison = rrb.Vertical(
        rrb.Spatial2DView(
            origin="comparison/td_plot", name="Mean |TD| by episode, all variants (± std over seeds)"
        ),
        rrb.Horizontal(
            rrb.BarChartView(origin="comparison/final_attitude_error_deg", name="Final attitude error [deg]"),
            rrb.BarChartView(origin="comparison/torque_saturation", name="Torque saturation (last episode)"),
            rrb.TextDocumentView(origin="comparison/legend", name="Legend"),
        ),
        name="comparison",
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, comparison, rrb.TextDocumentView(origin="report", name="report")),
        collapse_panels=True,
    )
