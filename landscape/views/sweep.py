"""``sweep.rrd``: a sweep in the Rerun viewer: a comparison tab, one tab per configuration, the report.

* **comparison**: mean |TD| by episode of every configuration, the mean over its seeds with its 95 %
  bootstrap band (:func:`landscape.reports.sweep.bootstrap_ci` per episode), on one log axis; the landscape
  indices of sweep.md (:data:`landscape.reports.sweep.COLUMNS`) as bars (the mean over seeds) with their
  intervals, labelled by configuration; a note of the trials left out and why.
* **one tab per configuration** (:func:`landscape.reports.sweep.by_configuration`): its seeds' TD-by-episode
  curves, each index per seed as a bar, and a table of its trials.

Means and intervals are over the trials that finished without diverging (failed, diverged and unrun
trials are named in the tabs' notes). A trial's curve comes from its analysis ``.npz``, else from its
MCAP (salvaged if torn). The numbers are also in the file as data: the bands as scalars on the
``episode`` timeline (``comparison/td_by_episode/<configuration id>/{mean,ci_low,ci_high}``, each
seed's curve under ``configurations/<id>/td_by_episode/seed<N>``) and the bars as
``.../indices/<network>_<index>/data`` (mean, ci_low, ci_high, n per configuration or seed).
The layout is built in one place, :func:`sweep_blueprint`; every array handed to Rerun is a fresh copy
(Rerun does not copy numpy buffers).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from analysis.errors import AnalysisError
from landscape.reports.sweep import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    COLUMNS,
    ConfigurationTrials,
    bootstrap_ci,
    by_configuration,
    exclusion,
)
from landscape.sweep_file import Configuration, Sweep
from landscape.views.analysis import (
    PLOT_HEIGHT,
    WIDE_PLOT_WIDTH,
    Axes2D,
    data_range,
    log10_floor,
    log_axes,
    log_text,
    plot_strips,
)
from landscape.views.study import BAR_PLOT_WIDTH, SEED_DOT, TEXT
from telemetry import RecordingError, open_recording
from telemetry.files import replaced_whole
from telemetry.format import APPLICATION_ID
from telemetry.rerun_sink import PALETTE

SWEEP_RRD = "sweep.rrd"
#: A trial folder's files the TD curve is read from (as :func:`landscape.sweep.run_trial` names them).
ANALYSIS_NPZ, RUN_MCAP = "run.analysis.npz", "run.mcap"
#: Entity roots: the comparison, the configurations' tabs, the report.
COMPARISON, CONFIGURATIONS, REPORT = "comparison", "configurations", "report"
#: Opacity of a configuration's bootstrap band, and the colour of trials left out of the means.
BAND_ALPHA = 80
EXCLUDED_GREY = [140, 140, 140]
#: Pixels of the band raster over the TD plot's frame (a filled band: Rerun's 2-D views have no
#: filled polygons, and lines around a band are unreadable where several cross).
BAND_PIXELS = (1440, 400)
#: Whiskers (the bars' intervals): colour, half the cap's width as a share of the bar's.
WHISKER = [250, 250, 250]
CAP_SHARE = 0.25
#: A bar plot's frame is this many plot heights wide per bar (at least :data:`BAR_PLOT_WIDTH`), so
#: that the names under the bars fit; each value label sits this far (in plot heights) over its bar
#: (the viewer hangs a label below its anchor), with this much headroom (a share of the values' span).
BAR_WIDTH_PER_BAR = 1.3
VALUE_ABOVE, VALUE_HEADROOM = 0.32, 0.55
#: Room under a bar plot's frame for names of two lines; a character's width (in plot heights, at
#: about 100 pixels per plot height), and how far over the frame the y name sits.
_BAR_NAMES_BELOW = 0.6
_CHAR_WIDTH, _Y_NAME_ABOVE = 0.075, 0.13
#: Legend rows under the x axis name, each this far (in plot heights) below the one before.
_LEGEND_FIRST, _LEGEND_STEP = 0.36, 0.11
#: About how many legend characters fit in one plot height of width (the viewer's text is a fixed
#: pixel size; a plot of one frame at ~1000 pixels fits ~40 characters per 250 pixels).
_LEGEND_CHARS_PER_UNIT = 34
#: The TD plots' view title (each tab adds what its curves are).
TD_TITLE = "Mean |TD| by episode, log scale"


# --------------------------------------------------------------------------------------------------
# The numbers


@dataclass(frozen=True)
class Curve:
    """Mean |TD| of each ended episode of one trial, and where it was read from."""

    episodes: np.ndarray
    mean_abs_td: np.ndarray
    source: str


@dataclass(frozen=True)
class Band:
    """Per episode, the mean over seeds of their mean |TD| and its 95 % bootstrap interval."""

    episodes: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    seeds: int


@dataclass(frozen=True)
class Interval:
    """An index's mean over the seeds that have a value, its 95 % bootstrap interval, and ``n``."""

    mean: float
    low: float
    high: float
    n: int


@dataclass(frozen=True)
class ConfigurationView:
    """What a configuration's tab and its share of the comparison show."""

    trials: ConfigurationTrials
    name: str  # short, telling it from the sweep's other configurations (:func:`configuration_names`)
    colour: list[int]
    curves: dict[str, Curve | None]  # by trial id, every trial (None: nothing readable)
    band: Band | None  # over the included trials' curves
    indices: dict[str, Interval | None]  # by column (:func:`column_key`), over the included trials

    @property
    def root(self) -> str:
        return f"{CONFIGURATIONS}/{self.trials.configuration.id}"


def column_key(network: str, index: str) -> str:
    return f"{network}_{index}"


def td_curve(out: Path, record: dict) -> Curve | None:
    """A trial's mean |TD| by episode: from its analysis .npz, else from its MCAP (a torn one salvaged);
    None if neither is there and readable."""
    trial = out / record["id"]
    npz = trial / ANALYSIS_NPZ
    if npz.is_file():
        try:
            with np.load(npz) as data:
                episodes = np.array(data["td_by_episode_episode"], dtype=np.int64)
                values = np.array(data["td_by_episode_mean_abs_td"], dtype=np.float64)
            return Curve(episodes, values, "analysis .npz")
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            pass
    mcap = trial / RUN_MCAP
    if mcap.is_file():
        from analysis.trajectories import td_by_episode

        try:
            with warnings.catch_warnings(), open_recording(mcap) as recording:
                warnings.simplefilter("ignore")  # a salvaged file: said in the tab's source column
                td = td_by_episode(recording)
            return Curve(np.array(td["episode"], np.int64), np.array(td["mean_abs_td"], float), "MCAP")
        except (RecordingError, AnalysisError, KeyError, ValueError, OSError):
            pass
    return None


def td_band(curves: list[Curve]) -> Band | None:
    """The bootstrap band of ``curves`` (one per seed) over their common episodes (one
    :func:`landscape.reports.sweep.bootstrap_ci` per episode); None for no curve or no episode."""
    n = min((len(c.mean_abs_td) for c in curves), default=0)
    if n == 0:
        return None
    stack = np.stack([c.mean_abs_td[:n] for c in curves])
    rows = np.array([bootstrap_ci(stack[:, e]) for e in range(n)]).reshape(n, 3)
    return Band(curves[0].episodes[:n].copy(), *(rows[:, k].copy() for k in range(3)), seeds=len(curves))


def index_interval(values: list[float | None]) -> Interval | None:
    """Mean and bootstrap interval of the values that are numbers (one alone: its interval is itself)."""
    x = [v for v in values if v is not None]
    if not x:
        return None
    return Interval(*bootstrap_ci(x), n=len(x))


def configuration_names(configurations: list[Configuration]) -> list[str]:
    """Short names that tell the configurations apart: the variant where the sweep has several and
    the overrides whose values differ between configurations (``Configuration.label`` for a lone
    configuration, or where the short names would coincide)."""
    overrides = [dict(c.overrides) for c in configurations]
    keys = sorted({k for o in overrides for k in o})
    varying = [k for k in keys if len({repr(o.get(k, Ellipsis)) for o in overrides}) > 1]
    several = len({c.variant for c in configurations}) > 1
    names = [
        ", ".join([c.variant] * several + [f"{k}={o[k]}" for k in varying if k in o]) or c.label
        for c, o in zip(configurations, overrides)
    ]
    return names if len(set(names)) == len(names) else [c.label for c in configurations]


def configuration_views(sweep: Sweep, records: dict[str, dict], out: Path) -> list[ConfigurationView]:
    """Every configuration's curves, band and index intervals, from the manifest's records and the
    trial folders under ``out``."""
    groups = by_configuration(sweep, records)
    names = configuration_names([g.configuration for g in groups])
    views = []
    for k, (group, name) in enumerate(zip(groups, names)):
        curves = {r["id"]: td_curve(out, r) for r in group.records}
        included = [curves[r["id"]] for r in group.included if curves[r["id"]] is not None]
        indices = {
            column_key(net, key): index_interval([r["indices"][net][key] for r in group.included])
            for net, key, _ in COLUMNS
        }
        colour = PALETTE[k % len(PALETTE)]
        views.append(ConfigurationView(group, name, colour, curves, td_band(included), indices))
    return views


# --------------------------------------------------------------------------------------------------
# Logging


def log_series(rec: rr.RecordingStream, path: str, episodes: np.ndarray, values: np.ndarray) -> None:
    """One scalar series on the ``episode`` timeline (fresh copies: Rerun aliases numpy buffers)."""
    rec.send_columns(
        path,
        indexes=[rr.TimeColumn("episode", sequence=np.array(episodes, dtype=np.int64))],
        columns=rr.Scalars.columns(scalars=np.array(values, dtype=np.float64)),
    )


def td_axes(curves: list[np.ndarray], episodes: np.ndarray) -> Axes2D:
    """A log10 axis over every value of ``curves`` (whole decades), episodes along x."""
    values = np.concatenate([np.asarray(c, float) for c in curves]) if curves else np.zeros(0)
    finite = values[np.isfinite(values) & (values > 0)]
    bottom = log10_floor(finite)
    top = float(np.ceil(np.log10(finite.max()))) if finite.size else bottom + 1
    y_range = (bottom, max(top, bottom + 1))
    name = "mean |TD| per episode (log scale)"
    return Axes2D(
        data_range(episodes), y_range, "episode", name, log_y=True, width=WIDE_PLOT_WIDTH, x_integer=True
    )


def _legend_rows(names: list[str], width: float) -> list[list[int]]:
    """Legend entries (their indices) in rows that fit ``width``."""
    longest = max((len(n) for n in names), default=1) + 4
    per_row = max(1, int(width * _LEGEND_CHARS_PER_UNIT // longest))
    return [list(range(i, min(i + per_row, len(names)))) for i in range(0, len(names), per_row)]


def log_legend(
    rec: rr.RecordingStream, path: str, width: float, entries: list[tuple[str, list[int]]]
) -> None:
    """``entries`` (name, colour) as coloured text in rows under the x axis name, spread over ``width``."""
    rows = _legend_rows([n for n, _ in entries], width)
    at = [
        [width * (j + 0.5) / len(row), (_LEGEND_FIRST + r * _LEGEND_STEP) * PLOT_HEIGHT]
        for r, row in enumerate(rows)
        for j in range(len(row))
    ]
    order = [i for row in rows for i in row]
    log_text(rec, f"{path}/legend", at, [entries[i][0] for i in order], [entries[i][1] for i in order])


def plot_bounds(width: float, legend_rows: int = 0, below: float = 0.4) -> rrb.VisualBounds2D:
    """What a plot's view shows: the frame, its axes' text, and ``below`` plot heights under it or
    ``legend_rows`` rows of legend."""
    h = PLOT_HEIGHT
    below = (_LEGEND_FIRST + legend_rows * _LEGEND_STEP) * h if legend_rows else below * h
    return rrb.VisualBounds2D(x_range=(-0.45 * h, width + 0.08 * h), y_range=(-1.25 * h, below))


def band_image(axes: Axes2D, bands: list[tuple[Band, list[int]]], pixels=BAND_PIXELS) -> np.ndarray:
    """An RGBA raster of the frame with each band filled in its colour at :data:`BAND_ALPHA`
    (composited in order), transparent elsewhere; row 0 is the frame's top."""
    w, h = pixels
    (x0, x1), (y0, y1) = axes.x_range, axes.y_range
    x = x0 + (np.arange(w) + 0.5) / w * (x1 - x0)  # the data x of each pixel column
    height = (h - np.arange(h) - 0.5) / h  # each pixel row's height in the frame, 0 (bottom) to 1
    rgb, alpha = np.zeros((h, w, 3)), np.zeros((h, w, 1))
    for band, colour in bands:
        ep = np.asarray(band.episodes, float)
        inside = (x >= ep[0]) & (x <= ep[-1])
        lo, hi = (
            (np.log10(np.interp(x, ep, np.where(v > 0, v, np.nan))) - y0) / (y1 - y0)
            for v in (band.low, band.high)
        )
        mask = inside & (height[:, None] >= lo) & (height[:, None] <= hi)
        a = BAND_ALPHA / 255 * mask[..., None]
        rgb = np.asarray(colour[:3], float) * a + rgb * (1 - a)
        alpha = a + alpha * (1 - a)
    straight = np.where(alpha > 0, rgb / np.maximum(alpha, 1e-12), 0)
    return np.concatenate([straight, alpha * 255], axis=2).round().astype(np.uint8)


def log_image_over(rec: rr.RecordingStream, path: str, pixels: np.ndarray, left, top, width, height) -> None:
    """An image stretched over a rectangle of view units (top-left corner, size; y points down)."""
    rows, cols = pixels.shape[:2]
    rec.log(
        path,
        rr.Transform3D(translation=[left, top, 0.0], scale=[width / cols, height / rows, 1.0]),
        static=True,
    )
    rec.log(path, rr.Image(pixels.copy(), color_model="RGBA" if pixels.shape[2] == 4 else "RGB"), static=True)


def log_td_plot(
    rec: rr.RecordingStream,
    path: str,
    lines: list[tuple[Curve | Band, list[int]]],
    bands: list[tuple[Band, list[int]]],
    legend: list[tuple[str, list[int]]],
) -> None:
    """Curves (a :class:`Curve`'s values or a :class:`Band`'s mean) on one log10 axis, bands filled
    behind them, a legend under the axes."""
    ys = [c.mean_abs_td if isinstance(c, Curve) else c.mean for c, _ in lines]
    ys += [v for b, _ in bands for v in (b.low, b.high)]
    episodes = np.concatenate([np.asarray(c.episodes, float) for c, _ in lines]) if lines else np.zeros(1)
    axes = td_axes(ys, episodes)
    strips, colours = [], []
    for curve, colour in lines:
        values = curve.mean_abs_td if isinstance(curve, Curve) else curve.mean
        pieces = plot_strips(axes, curve.episodes, values)
        strips += pieces
        colours += [colour] * len(pieces)
    if strips:
        width = rr.components.Radius.ui_points(1.5)
        rec.log(f"{path}/lines", rr.LineStrips2D(strips, colors=colours, radii=width), static=True)
    if bands:
        pixels = band_image(axes, bands)
        log_image_over(rec, f"{path}/bands", pixels, 0.0, -PLOT_HEIGHT, axes.width, PLOT_HEIGHT)
    log_axes(rec, path, axes)
    log_legend(rec, f"{path}/axes", axes.width, legend)


def bar_frame_width(bars: int) -> float:
    return max(BAR_PLOT_WIDTH, BAR_WIDTH_PER_BAR * bars)


def wrap(label: str) -> str:
    """A bar's name in lines: one per part (``basic, critic_lr=0.001``; ``seed 1 (diverged)``)."""
    return label.replace(", ", "\n").replace(" (", "\n(")


def log_interval_bars(
    rec: rr.RecordingStream,
    path: str,
    labels: list[str],
    intervals: list[Interval | None],
    colours: list[list[int]],
    y_name: str,
    dots: list[list[float]] | None = None,
    of: list[int] | None = None,
) -> None:
    """One bar per label (its interval's mean), its interval as a whisker where it has width, its value
    over it ("n/a" for none; with the number of values where fewer than ``of``), ``dots`` (per bar) on
    it; labels under the bars, a named y axis. The numbers are also logged as data at ``path/data``."""
    k = len(labels)
    dots = dots or [[] for _ in labels]
    every = [0.0] + [v for i in intervals if i is not None for v in (i.low, i.high, i.mean)]
    every += [v for d in dots for v in d]
    finite = np.array([v for v in every if np.isfinite(v)])
    lo, hi = float(finite.min()), float(finite.max())
    span = hi - lo if hi > lo else 1.0
    y_range = (lo - 0.05 * span * (lo < 0), hi + VALUE_HEADROOM * span)  # room for the value labels
    ticks = tuple((i + 0.5, wrap(label)) for i, label in enumerate(labels))
    axes = Axes2D((0.0, float(k)), y_range, "", y_name, width=bar_frame_width(k), x_ticks=ticks)
    bar_width = min(0.6 * axes.width / k, 0.5 * PLOT_HEIGHT)
    (zero,) = axes.to_view(np.zeros(1), np.zeros(1))[:, 1]
    whiskers, texts, text_at, dot_at = [], [], [], []
    for i, interval in enumerate(intervals):
        x = (i + 0.5) * axes.width / k
        if interval is None or not np.isfinite(interval.mean):
            texts.append("n/a")
            text_at.append([x, zero - VALUE_ABOVE * PLOT_HEIGHT])
            continue
        (_, tip), (_, low), (_, high) = axes.to_view(
            np.zeros(3), np.array([interval.mean, interval.low, interval.high])
        )
        top, bottom = min(tip, zero), max(tip, zero)
        if bottom - top > 0:
            bar = np.empty((2, 2, 3), np.uint8)
            bar[:] = colours[i][:3]
            log_image_over(rec, f"{path}/bars/{i}", bar, x - bar_width / 2, top, bar_width, bottom - top)
        if high < low:  # view y points down: an interval with width
            cap = CAP_SHARE * bar_width
            whiskers += [
                np.array([[x, low], [x, high]], np.float32),
                np.array([[x - cap, low], [x + cap, low]], np.float32),
                np.array([[x - cap, high], [x + cap, high]], np.float32),
            ]
        seeds = [y for _, y in axes.to_view(np.zeros(len(dots[i])), np.asarray(dots[i], float))]
        dot_at += [[x, y] for y in seeds]
        fewer = of is not None and interval.n < of[i]
        texts.append(f"{interval.mean:.3g}" + (f" (n={interval.n})" if fewer else ""))
        text_at.append([x, min([tip, high, zero, *seeds]) - VALUE_ABOVE * PLOT_HEIGHT])
    if whiskers:
        rec.log(
            f"{path}/intervals",
            rr.LineStrips2D(whiskers, colors=[WHISKER], radii=rr.components.Radius.ui_points(1.0)),
            static=True,
        )
    if dot_at:
        radius = rr.components.Radius.ui_points(2.5)
        rec.log(
            f"{path}/seeds",
            rr.Points2D(np.array(dot_at, np.float32), colors=[SEED_DOT], radii=radius),
            static=True,
        )
    log_text(rec, f"{path}/values", text_at, texts, [TEXT])
    log_axes(rec, path, dataclasses.replace(axes, y_name=""))
    # The y name starts at the axis, over the frame (centred on the axis it would be cut off where the
    # view is narrow): its half width at about 100 pixels per plot height.
    half = len(y_name) * _CHAR_WIDTH / 2
    log_text(rec, f"{path}/axes/y_name", [[half, -(1 + _Y_NAME_ABOVE) * PLOT_HEIGHT]], [y_name], [TEXT])

    def column(field: str) -> np.ndarray:
        return np.array([np.nan if i is None else getattr(i, field) for i in intervals], np.float64)

    data = rr.AnyValues(
        label=list(labels),
        mean=column("mean"),
        ci_low=column("low"),
        ci_high=column("high"),
        n=np.array([0 if i is None else i.n for i in intervals], np.int64),
    )
    rec.log(f"{path}/data", data, static=True)


def log_markdown(rec: rr.RecordingStream, path: str, markdown: str) -> None:
    rec.log(path, rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN), static=True)


def _interval_text(interval: Interval | None, of: int) -> str:
    if interval is None:
        return "–"
    missing = f" (n={interval.n})" if interval.n < of else ""
    return f"{interval.mean:.3g} [{interval.low:.3g}, {interval.high:.3g}]{missing}"


def configuration_notes(view: ConfigurationView) -> str:
    """A configuration's tab text: what it is, the trials left out of its means and why, its trials
    (status, where the curve came from) and each index's mean and interval."""
    c, group = view.trials.configuration, view.trials
    included = {r["id"] for r in group.included}
    lines = [
        f"## {view.name}",
        "",
        f"`{c.id}`: {c.label}. Means over {len(included)} of {len(group.records)} seeds (the trials that "
        "finished without diverging).",
    ]
    left_out = [(r, exclusion(r)) for r in group.records if r["id"] not in included]
    if left_out:
        lines += ["", "**Left out of the means:**", ""]
        lines += [f"- seed {r['seed']} (`{r['id']}`): {why}" for r, why in left_out]
    lines += ["", "| seed | status | TD curve from |", "| --- | --- | --- |"]
    for r in group.records:
        curve = view.curves[r["id"]]
        status = r.get("status", "missing") + (" (diverged)" if r.get("diverged") else "")
        lines.append(f"| {r['seed']} | {status} | {'–' if curve is None else curve.source} |")
    lines += ["", "| index | mean [95 % CI] |", "| --- | --- |"]
    lines += [
        f"| {heading} | {_interval_text(view.indices[column_key(net, key)], len(included))} |"
        for net, key, heading in COLUMNS
    ]
    lines += ["", "n/a, –: no value (e.g. the anisotropy of a surface flat in one direction)."]
    return "\n".join(lines) + "\n"


def comparison_notes(views: list[ConfigurationView]) -> str:
    """The comparison tab's text: what the band and bars are, each configuration by name, and every
    trial left out of the means."""
    lines = [
        "## Configurations",
        "",
        f"Mean over seeds; band and whiskers: 95 % percentile-bootstrap interval of the mean "
        f"({BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}); dots: seeds. Only trials that finished "
        "without diverging count.",
        "",
    ]
    left_out = []
    for view in views:
        group = view.trials
        lines.append(
            f"- **{view.name}**: `{group.configuration.id}`, {len(group.included)}/{len(group.records)} seeds"
        )
        left_out += [(r, exclusion(r)) for r in group.records if exclusion(r) is not None]
    if left_out:
        lines += ["", "**Left out of the means:**", ""]
        lines += [f"- `{r['id']}`: {why}" for r, why in left_out]
    else:
        lines += ["", "Every trial finished without diverging."]
    return "\n".join(lines) + "\n"


def log_comparison(rec: rr.RecordingStream, views: list[ConfigurationView]) -> None:
    """The comparison tab: every configuration's band and mean, the index bars with intervals, notes."""
    banded = [v for v in views if v.band is not None]
    for v in banded:
        path = f"{COMPARISON}/td_by_episode/{v.trials.configuration.id}"
        for name, values in (("mean", v.band.mean), ("ci_low", v.band.low), ("ci_high", v.band.high)):
            log_series(rec, f"{path}/{name}", v.band.episodes, values)
    log_td_plot(
        rec,
        f"{COMPARISON}/td_plot",
        [(v.band, v.colour) for v in banded],
        [(v.band, v.colour) for v in banded],
        [(v.name, v.colour) for v in views],
    )
    for net, key, heading in COLUMNS:
        column = column_key(net, key)
        dots = [
            [r["indices"][net][key] for r in v.trials.included if r["indices"][net][key] is not None]
            for v in views
        ]
        log_interval_bars(
            rec,
            f"{COMPARISON}/indices/{column}",
            [v.name for v in views],
            [v.indices[column] for v in views],
            [v.colour for v in views],
            heading,
            dots,
            [len(v.trials.included) for v in views],
        )
    log_markdown(rec, f"{COMPARISON}/notes", comparison_notes(views))


def seed_legend(view: ConfigurationView) -> list[tuple[str, list[int]]]:
    """(name, colour) of each seed of a configuration: ``seed N``, and why where it is left out of
    the means (then grey)."""
    included = {r["id"] for r in view.trials.included}
    legend = []
    for k, r in enumerate(view.trials.records):
        if r["id"] in included:
            legend.append((f"seed {r['seed']}", PALETTE[k % len(PALETTE)]))
        else:
            legend.append((f"seed {r['seed']} ({exclusion(r).split(':')[0]})", EXCLUDED_GREY))
    return legend


def log_configuration(rec: rr.RecordingStream, view: ConfigurationView) -> None:
    """A configuration's tab: each seed's curve (grey if left out of the means), each index per seed."""
    legend = seed_legend(view)
    lines = []
    for r, (_, colour) in zip(view.trials.records, legend):
        curve = view.curves[r["id"]]
        if curve is not None:
            lines.append((curve, colour))
            log_series(rec, f"{view.root}/td_by_episode/seed{r['seed']}", curve.episodes, curve.mean_abs_td)
    log_td_plot(rec, f"{view.root}/td_plot", lines, [], legend)
    for net, key, heading in COLUMNS:
        values = [((r.get("indices") or {}).get(net) or {}).get(key) for r in view.trials.records]
        log_interval_bars(
            rec,
            f"{view.root}/indices/{column_key(net, key)}",
            [name for name, _ in legend],
            [None if v is None else Interval(v, v, v, 1) for v in values],
            [colour for _, colour in legend],
            heading,
        )
    log_markdown(rec, f"{view.root}/notes", configuration_notes(view))


# --------------------------------------------------------------------------------------------------
# The layout and the file


def _td_view(origin: str, title: str, legend: list[str]) -> rrb.Spatial2DView:
    rows = len(_legend_rows(legend, WIDE_PLOT_WIDTH))
    return rrb.Spatial2DView(origin=origin, name=title, visual_bounds=plot_bounds(WIDE_PLOT_WIDTH, rows))


def _index_views(root: str, suffix: str, bars: int) -> rrb.Vertical:
    """The index plots: a row per network, a column per index."""
    bounds = plot_bounds(bar_frame_width(bars), below=_BAR_NAMES_BELOW)
    return rrb.Vertical(
        *(
            rrb.Horizontal(
                *(
                    rrb.Spatial2DView(
                        origin=f"{root}/indices/{column_key(net, key)}",
                        name=f"{heading[0].upper()}{heading[1:]}{suffix}",
                        visual_bounds=bounds,
                    )
                    for net, key, heading in COLUMNS
                    if net == network
                )
            )
            for network in dict.fromkeys(net for net, *_ in COLUMNS)
        )
    )


def sweep_blueprint(views: list[ConfigurationView], report: bool = True) -> rrb.Blueprint:
    """The one definition of sweep.rrd's layout: the comparison, a tab per configuration, the report."""
    comparison = rrb.Vertical(
        rrb.Horizontal(
            _td_view(
                f"{COMPARISON}/td_plot",
                f"{TD_TITLE}: mean over seeds, 95 % bootstrap band",
                [v.name for v in views],
            ),
            rrb.TextDocumentView(origin=f"{COMPARISON}/notes", name="Configurations"),
            column_shares=[5, 2],
        ),
        _index_views(COMPARISON, ": mean over seeds, 95 % CI, dots: seeds", len(views)),
        row_shares=[2, 3],
        name="comparison",
    )
    tabs = [
        rrb.Vertical(
            rrb.Horizontal(
                _td_view(f"{v.root}/td_plot", f"{TD_TITLE}, each seed", [name for name, _ in seed_legend(v)]),
                rrb.TextDocumentView(origin=f"{v.root}/notes", name="Trials"),
                column_shares=[5, 2],
            ),
            _index_views(v.root, ", each seed", len(v.trials.records)),
            row_shares=[2, 3],
            name=v.name,
        )
        for v in views
    ]
    report_tab = [rrb.TextDocumentView(origin=REPORT, name="report")] if report else []
    return rrb.Blueprint(rrb.Tabs(comparison, *tabs, *report_tab), collapse_panels=True)


def write_sweep_rrd(
    path: Path, sweep: Sweep, records: dict[str, dict], out: Path, markdown: str | None = None
) -> list[ConfigurationView]:
    """Write ``path`` whole (a temporary file renamed over it) from the manifest's ``records`` and the
    trial folders under ``out``; ``markdown`` (sweep.md) becomes its report tab. Returns what it shows."""
    views = configuration_views(sweep, records, out)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"sweep-{time.strftime('%Y%m%dT%H%M%S')}")
    with replaced_whole(path) as tmp:
        rec.save(str(tmp), default_blueprint=sweep_blueprint(views, report=markdown is not None))
        try:
            log_comparison(rec, views)
            for view in views:
                log_configuration(rec, view)
            if markdown is not None:
                log_markdown(rec, REPORT, markdown)
            rec.flush()
        finally:
            rec.disconnect()
    return views


__all__ = [
    "SWEEP_RRD",
    "Band",
    "ConfigurationView",
    "Curve",
    "Interval",
    "configuration_names",
    "configuration_views",
    "index_interval",
    "sweep_blueprint",
    "td_band",
    "td_curve",
    "write_sweep_rrd",
]
