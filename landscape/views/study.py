"""``study.rrd``: every run's figure set (the per-run views of :mod:`landscape.views.analysis`), one tab per
variant, a comparison tab and the report."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from landscape.study import StudyResult
from landscape.views.analysis import (
    PLOT_HEIGHT,
    WIDE_PLOT_WIDTH,
    Axes2D,
    data_range,
    log10_floor,
    log_axes,
    log_run,
    log_text,
    plot_strips,
    plot_view,
    run_rows,
)
from telemetry.rerun_sink import PALETTE

#: Opacity of the ± spread lines drawn around a mean curve.
SPREAD_ALPHA = 90
#: Colour of the per-seed dots on the bars, and of the value labels.
SEED_DOT = [235, 235, 235]
TEXT = [220, 220, 220]
#: A bar's value label sits this far (in plot heights) above it.
VALUE_ABOVE = 0.14
#: The bar plots' frame is wider than a plain plot's (3:1): their views are, and the variant names
#: under the bars need the room.
BAR_PLOT_WIDTH = 3.0
#: Bar plots side by side in a row of the comparison tab (more squeeze the variants' names).
BARS_PER_ROW = 3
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
)  # fmt: skip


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


def log_td_overlay(rec: rr.RecordingStream, path: str, result: StudyResult) -> None:
    """Mean |TD| by episode of every variant on one log10 axis (a variant whose TD is 100x smaller
    than another's is two decades lower, not a flat line at zero), ± spread over seeds as faint lines;
    also each curve as scalars on the ``episode`` timeline under ``comparison/td_by_episode``."""
    curves, colours = _td_curves(result), variant_colours(list(result.runs))
    for variant, (mean, spread) in curves.items():
        episodes = np.arange(len(mean))
        _scalars(rec, f"comparison/td_by_episode/{variant}/mean_abs_td", episodes, mean)
        if spread is not None:
            _scalars(rec, f"comparison/td_by_episode/{variant}/plus_std", episodes, mean + spread)
            _scalars(rec, f"comparison/td_by_episode/{variant}/minus_std", episodes, mean - spread)
    n = min(len(mean) for mean, _ in curves.values())
    means = np.concatenate([mean[:n] for mean, _ in curves.values()])
    highs = np.concatenate([mean[:n] + (0 if s is None else s[:n]) for mean, s in curves.values()])
    top = np.log10(np.nanmax(highs)) if np.isfinite(highs).any() and np.nanmax(highs) > 0 else 1.0
    y_range = (log10_floor(means), max(float(np.ceil(top)), log10_floor(means) + 1))
    x_range, y_name = data_range(np.arange(n)), "mean |TD| (log scale)"
    axes = Axes2D(x_range, y_range, "episode", y_name, log_y=True, width=WIDE_PLOT_WIDTH, x_integer=True)
    strips, strip_colours = [], []
    for variant, (mean, spread) in curves.items():
        colour = colours[variant]
        lines = [(mean[:n], colour)]
        if spread is not None:
            lines += [(mean[:n] + sign * spread[:n], [*colour, SPREAD_ALPHA]) for sign in (1, -1)]
        for values, c in lines:
            pieces = plot_strips(axes, np.arange(n), values)
            strips += pieces
            strip_colours += [c] * len(pieces)
    rec.log(path, rr.LineStrips2D(strips, colors=strip_colours), static=True)
    log_axes(rec, path, axes, list(colours.items()))


def log_bar(rec: rr.RecordingStream, path: str, left: float, width: float, height: float, colour) -> None:
    """A filled bar standing on the x axis of a 2-D plot (view units): a one-colour 2x2 image
    stretched over it - crisp edges, where 2-D boxes are outlines and thick lines have round caps."""
    pixels = np.empty((2, 2, 3), np.uint8)
    pixels[:] = colour[:3]
    rec.log(
        path,
        rr.Transform3D(translation=[left, -height, 0.0], scale=[width / 2, height / 2, 1.0]),
        static=True,
    )
    rec.log(path, rr.Image(pixels, color_model="RGB"), static=True)


def log_bars(
    rec: rr.RecordingStream,
    path: str,
    per_seed: dict[str, np.ndarray],
    y_name: str,
    fmt: str,
) -> None:
    """One bar per variant (the mean over seeds), named under it, its value over it, the seeds as
    dots on it; a 2-D plot with named axes (Rerun's bar chart has no category labels)."""
    variants, colours = list(per_seed), variant_colours(list(per_seed))
    means = np.array([np.nanmean(v) if np.isfinite(v).any() else np.nan for v in per_seed.values()])
    every = np.concatenate([*per_seed.values(), means])
    top = float(np.nanmax(every)) if np.isfinite(every).any() else 1.0
    top = top * 1.25 if top > 0 else 1.0  # room for the value labels
    k = len(variants)
    ticks = tuple((i + 0.5, v) for i, v in enumerate(variants))
    # no x name: the bars name the variants
    axes = Axes2D((0.0, float(k)), (0.0, top), "", y_name, width=BAR_PLOT_WIDTH, x_ticks=ticks)
    bar_width = 0.6 * axes.width / k
    labels, label_at = [], []
    for i, (variant, mean) in enumerate(zip(variants, means)):
        x, tip = axes.to_view(np.array([i + 0.5]), np.array([mean]))[0]
        height = -float(tip) if np.isfinite(mean) and mean > 0 else 0.0  # view y points down
        if height > 0:
            log_bar(rec, f"{path}/bars/{variant}", x - bar_width / 2, bar_width, height, colours[variant])
        labels.append(fmt.format(mean) if np.isfinite(mean) else "n/a")
        label_at.append([x, -height - VALUE_ABOVE * PLOT_HEIGHT])
    log_text(rec, f"{path}/values", label_at, labels, [TEXT])
    several = [(i, values) for i, values in enumerate(per_seed.values()) if len(values) > 1]
    seeds = [(i, x) for i, values in several for x in values if np.isfinite(x)]
    if seeds:
        dots = axes.to_view(np.array([i + 0.5 for i, _ in seeds]), np.array([x for _, x in seeds]))
        rec.log(
            f"{path}/seeds",
            rr.Points2D(dots, colors=[SEED_DOT], radii=rr.components.Radius.ui_points(2.5)),
            static=True,
        )
    log_axes(rec, path, axes)


def log_comparison(rec: rr.RecordingStream, result: StudyResult) -> None:
    """Mean |TD| by episode of all variants overlaid (mean ± spread over seeds, log scale), and the
    final attitude error and torque saturation of each variant as labelled bars."""
    log_td_overlay(rec, COMPARISON["td"][0], result)
    finals = {
        v: np.array([np.rad2deg(r.analysis.td_by_episode["final_attitude_error"][-1]) for r in runs])
        for v, runs in result.runs.items()
    }
    saturations = {
        v: 100 * np.array([r.analysis.td_by_episode["saturation_fraction"][-1] for r in runs])
        for v, runs in result.runs.items()
    }
    log_bars(rec, COMPARISON["final"][0], finals, "final attitude error [deg]", "{:.1f}°")
    log_bars(rec, COMPARISON["saturation"][0], saturations, "saturated steps [%]", "{:.1f} %")
    evaluations = {
        v: np.array([_evaluation_error_deg(r.analysis) for r in runs]) for v, runs in result.runs.items()
    }
    log_bars(rec, COMPARISON["evaluation"][0], evaluations, "final attitude error [deg]", "{:.1f}°")
    for key, _, y_name, fmt, value in _index_bars(result):
        per_seed = {
            v: np.array([_number(value(r.analysis)) for r in runs]) for v, runs in result.runs.items()
        }
        log_bars(rec, f"comparison/{key}", per_seed, y_name, fmt)


def _evaluation_error_deg(a) -> float:
    return float(np.rad2deg(a.evaluation["final_attitude_error"])) if a.evaluation else float("nan")


def _number(x) -> float:
    """An index as a float: NaN where it is not a number (None, e.g. a flat anisotropy)."""
    return float(x) if isinstance(x, (int, float, np.floating)) else float("nan")


def _index_bars(result: StudyResult) -> list[tuple]:
    """The bars of :data:`INDEX_BARS` that some run of the study has a value for."""
    analyses = [r.analysis for runs in result.runs.values() for r in runs]
    return [bar for bar in INDEX_BARS if any(np.isfinite(_number(bar[4](a))) for a in analyses)]


def study_blueprint(result: StudyResult) -> rrb.Blueprint:
    """One tab per variant (its first seed's figure set, the paper's layout), the comparison, the report."""
    tabs = [
        rrb.Vertical(*run_rows(run_root(variant, runs[0].seed)), name=variant)
        for variant, runs in result.runs.items()
    ]
    spread = " (faint: ± std over seeds)" if len(result.seeds) > 1 else ""
    dots = ", dots: seeds" if len(result.seeds) > 1 else ""
    td_path, td_title = COMPARISON["td"]
    bars = [
        plot_view(f"comparison/{key}", title + dots, BAR_PLOT_WIDTH) for key, title, *_ in _index_bars(result)
    ]
    index_rows = [rrb.Horizontal(*bars[i : i + BARS_PER_ROW]) for i in range(0, len(bars), BARS_PER_ROW)]
    comparison = rrb.Vertical(
        plot_view(td_path, td_title + spread, WIDE_PLOT_WIDTH),
        rrb.Horizontal(
            *(
                plot_view(COMPARISON[key][0], COMPARISON[key][1] + dots, BAR_PLOT_WIDTH)
                for key in ("final", "evaluation", "saturation")
            )
        ),
        *index_rows,
        row_shares=[3, 2] + [2] * len(index_rows),
        name="comparison",
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs, comparison, rrb.TextDocumentView(origin="report", name="report")),
        collapse_panels=True,
    )
