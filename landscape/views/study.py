"""``study.rrd``: every run's figure set (the per-run views of :mod:`landscape.views.analysis`), one tab per
variant, a comparison tab and the report."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from landscape.study_result import StudyResult
from landscape.views.analysis import log_run, run_rows
from landscape.views.plots import (
    BARS_PER_ROW,
    TD_Y_NAME,
    BarPlot,
    Comparison,
    Line,
    LinePlot,
    comparison_view,
    log_comparison,
    rows_of,
)
from telemetry.rerun_sink import PALETTE

#: The comparison tab's plots: key → (entity, view title).
COMPARISON = {
    "td": ("comparison/td_plot", "Mean |TD| by episode, all variants, log scale"),
    "final": ("comparison/final_attitude_error_deg", "Final attitude error, last training episode"),
    "saturation": ("comparison/torque_saturation", "Torque saturation, last training episode"),
    "evaluation": ("comparison/evaluation_error_deg", "Final attitude error, greedy evaluation"),
}


def _index(network: str, name: str):
    return lambda a: (a.critic_indices if network == "critic" else a.actor_indices).get(name)


def _lambda_max(network: str):
    return lambda a: a.curvature[network].lambda_max if a.curvature else None


#: The landscape indices the comparison shows as bars, a row under the outcomes: (key, title,
#: y-axis name, value format, the value of one run's analysis or None).
INDEX_BARS = (
    ("critic_sharpness", "Critic sharpness", "critic sharpness", "{:.3g}", _index("critic", "sharpness")),
    ("critic_anisotropy", "Critic anisotropy", "critic anisotropy", "{:.3g}", _index("critic", "anisotropy")),
    ("actor_anisotropy", "Actor anisotropy", "actor anisotropy", "{:.3g}", _index("actor", "anisotropy")),
    ("critic_basin", "Critic basin area", "critic basin", "{:.2f}", _index("critic", "basin_fraction")),
    ("actor_pc1", "Actor PC1 variance", "actor PC1 [share of variance]", "{:.2f}",
     lambda a: None if a.actor_td.frozen else a.actor_td.explained_variance),
    ("critic_lambda_max", "Critic λ_max (--hessian)", "critic λ_max", "{:.3g}", _lambda_max("critic")),
    ("truth_rank", "Critic vs truth: rank correlation", "Spearman ρ", "{:.2f}",
     lambda a: a.truth.rank_correlation if a.truth else None),
    ("truth_cosine", "Critic vs truth: gradient cosine", "cosine", "{:.2f}",
     lambda a: a.truth.gradient.cosine if a.truth and a.truth.gradient else None),
    ("random_starts", "Success from random starts", "share of starts", "{:.0%}",
     lambda a: a.generalisation.success_rate if a.generalisation else None),
)  # fmt: skip


def run_root(variant: str, seed: int) -> str:
    """Entity path of one run's views in study.rrd."""
    return f"{variant}/seed{seed}"


def write_study_rrd(result: StudyResult, path: Path, markdown: str, live_url: str | None = None) -> None:
    rec = rr.RecordingStream("rl-landscape", recording_id=f"study-{time.strftime('%Y%m%dT%H%M%S')}")
    tab = comparison(result)
    bp = study_blueprint(result, tab)
    if live_url:
        rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(live_url), default_blueprint=bp)
    else:
        rec.save(str(path), default_blueprint=bp)
    for variant, runs in result.runs.items():
        for run in runs:
            log_run(rec, run_root(variant, run.seed), run.analysis)
    log_td_series(rec, result)
    log_comparison(rec, tab)
    rec.log("report", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()


def _scalars(rec: rr.RecordingStream, path: str, episodes: np.ndarray, values: np.ndarray) -> None:
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn("episode", sequence=episodes)],
        columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)),  # a copy: Rerun aliases
    )


def variant_colours(variants: list[str]) -> dict[str, list[int]]:
    """One colour per variant, the same in every comparison plot (a categorical palette: viridis'
    dark end is unreadable on the viewer's dark background)."""
    return {v: PALETTE[k % len(PALETTE)] for k, v in enumerate(variants)}


def _td_curves(result: StudyResult) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Per variant, mean |TD| by episode: the mean over seeds and its spread (None for one seed)."""
    curves = {}
    for variant, runs in result.runs.items():
        rows = [r.analysis.td_by_episode for r in runs]
        n = min(len(r["mean_abs_td"]) for r in rows)
        stack = np.stack([np.asarray(r["mean_abs_td"][:n], float) for r in rows])
        curves[variant] = (stack.mean(axis=0), stack.std(axis=0) if len(runs) > 1 else None)
    return curves


def log_td_series(rec: rr.RecordingStream, result: StudyResult) -> None:
    """Each variant's mean |TD| by episode (and ± its spread over seeds) as scalars on the ``episode``
    timeline under ``comparison/td_by_episode``."""
    for variant, (mean, spread) in _td_curves(result).items():
        episodes = np.arange(len(mean))
        _scalars(rec, f"comparison/td_by_episode/{variant}/mean_abs_td", episodes, mean)
        if spread is not None:
            _scalars(rec, f"comparison/td_by_episode/{variant}/plus_std", episodes, mean + spread)
            _scalars(rec, f"comparison/td_by_episode/{variant}/minus_std", episodes, mean - spread)


def _td_plot(result: StudyResult) -> LinePlot:
    """Mean |TD| by episode of every variant on one log10 axis (a variant whose TD is 100x smaller
    than another's is two decades lower, not a flat line at zero), ± its spread over seeds a band,
    over the episodes every variant has."""
    curves, colours = _td_curves(result), variant_colours(list(result.runs))
    n = min(len(mean) for mean, _ in curves.values())
    lines = []
    for variant, (mean, spread) in curves.items():
        band = (None, None) if spread is None else (mean[:n] - spread[:n], mean[:n] + spread[:n])
        lines.append(Line(variant, colours[variant], np.arange(n), mean[:n], *band))
    title = COMPARISON["td"][1] + (" (faint: ± std over seeds)" if len(result.seeds) > 1 else "")
    return LinePlot(COMPARISON["td"][0], title, TD_Y_NAME, lines, list(colours.items()))


def _bars(result: StudyResult, path: str, title: str, y_name: str, fmt: str, value) -> BarPlot:
    """One bar per variant: the mean over seeds of ``value`` (of a run), the seeds as dots."""
    per_seed = {v: np.array([value(r) for r in runs], float) for v, runs in result.runs.items()}
    means = [float(np.nanmean(x)) if np.isfinite(x).any() else float("nan") for x in per_seed.values()]
    dots = [x[np.isfinite(x)] if len(x) > 1 else np.zeros(0) for x in per_seed.values()]
    several = ", dots: seeds" if len(result.seeds) > 1 else ""
    colours = variant_colours(list(per_seed))
    return BarPlot(
        path, title + several, y_name, list(per_seed), list(colours.values()), means, dots=dots, fmt=fmt
    )


def comparison(result: StudyResult) -> Comparison:
    """The comparison tab: mean |TD| by episode of all variants overlaid (mean ± spread over seeds,
    log scale); the final attitude error (last training episode and greedy evaluation) and the torque
    saturation of each variant as labelled bars; the landscape indices of :data:`INDEX_BARS` under them."""

    def final(r) -> float:
        return r.analysis.td_by_episode["final_attitude_error_deg"][-1]

    def saturation(r) -> float:
        return 100 * r.analysis.td_by_episode["saturation_fraction"][-1]

    outcomes = [
        _bars(result, *COMPARISON["final"], "final attitude error [deg]", "{:.1f}°", final),
        _bars(result, *COMPARISON["evaluation"], "final attitude error [deg]", "{:.1f}°",
              lambda r: _evaluation_error_deg(r.analysis)),
        _bars(result, *COMPARISON["saturation"], "saturated steps [%]", "{:.1f} %", saturation),
    ]  # fmt: skip
    indices = [
        _bars(
            result, f"comparison/{key}", title, y_name, fmt, lambda r, value=value: _number(value(r.analysis))
        )
        for key, title, y_name, fmt, value in _index_bars(result)
    ]
    return Comparison("comparison", _td_plot(result), [outcomes, *rows_of(indices, BARS_PER_ROW)])


def _evaluation_error_deg(a) -> float:
    return float(a.evaluation["final_attitude_error_deg"]) if a.evaluation else float("nan")


def _number(x) -> float:
    """An index as a float: NaN where it is not a number (None, e.g. a flat anisotropy)."""
    return float(x) if isinstance(x, (int, float, np.floating)) else float("nan")


def _index_bars(result: StudyResult) -> list[tuple]:
    """The bars of :data:`INDEX_BARS` that some run of the study has a value for."""
    analyses = [r.analysis for runs in result.runs.values() for r in runs]
    return [bar for bar in INDEX_BARS if any(np.isfinite(_number(bar[4](a))) for a in analyses)]


def study_blueprint(result: StudyResult, tab: Comparison | None = None) -> rrb.Blueprint:
    """One tab per variant (its first seed's figure set, the paper's layout), the comparison
    (:func:`comparison`, or ``tab``), the report."""
    tabs = [
        rrb.Vertical(*run_rows(run_root(variant, runs[0].seed)), name=variant)
        for variant, runs in result.runs.items()
    ]
    compared = comparison_view(tab or comparison(result))
    return rrb.Blueprint(
        rrb.Tabs(*tabs, compared, rrb.TextDocumentView(origin="report", name="report")),
        collapse_panels=True,
    )
