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
Each tab is a :class:`landscape.views.plots.Comparison` (:func:`sweep_tabs`), the layout built in one
place, :func:`sweep_blueprint`; every array handed to Rerun is a fresh copy (Rerun does not copy numpy
buffers).
"""

from __future__ import annotations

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
from landscape.views.plots import (
    TD_Y_NAME,
    BarPlot,
    Comparison,
    Line,
    LinePlot,
    comparison_view,
    log_comparison,
)
from telemetry import RecordingError, open_recording
from telemetry.files import replaced_whole
from telemetry.format import APPLICATION_ID
from telemetry.rerun_sink import PALETTE

SWEEP_RRD = "sweep.rrd"
#: A trial folder's files the TD curve is read from (as :func:`landscape.sweep.run_trial` names them).
ANALYSIS_NPZ, RUN_MCAP = "run.analysis.npz", "run.mcap"
#: Entity roots: the comparison, the configurations' tabs, the report.
COMPARISON, CONFIGURATIONS, REPORT = "comparison", "configurations", "report"
#: The colour of trials left out of the means.
EXCLUDED_GREY = [140, 140, 140]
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


def _bars(path: str, title: str, heading: str, names: list[str], colours: list, intervals: list, **kw):
    """An index's bars: each interval's mean, its interval a whisker ("n/a" for none)."""

    def column(field: str) -> list[float]:
        return [np.nan if i is None else getattr(i, field) for i in intervals]

    n = [0 if i is None else i.n for i in intervals]
    return BarPlot(
        path, title, heading, names, colours, column("mean"), column("low"), column("high"), n, **kw
    )


def _title(heading: str) -> str:
    return heading[0].upper() + heading[1:]


def _by_network(plots: list[BarPlot]) -> list[list[BarPlot]]:
    """The index plots (in :data:`COLUMNS`' order) in a row per network."""
    networks = [net for net, *_ in COLUMNS]
    return [[p for p, net in zip(plots, networks) if net == network] for network in dict.fromkeys(networks)]


def comparison_tab(views: list[ConfigurationView]) -> Comparison:
    """The comparison tab: every configuration's mean over its seeds and its band, the index bars with
    their intervals (dots: the seeds), the notes."""
    banded = [v for v in views if v.band is not None]
    lines = [Line(v.name, v.colour, v.band.episodes, v.band.mean, v.band.low, v.band.high) for v in banded]
    td = LinePlot(
        f"{COMPARISON}/td_plot",
        f"{TD_TITLE}: mean over seeds, 95 % bootstrap band",
        TD_Y_NAME,
        lines,
        [(v.name, v.colour) for v in views],
    )
    names, colours = [v.name for v in views], [v.colour for v in views]
    bars = []
    for net, key, heading in COLUMNS:
        column = column_key(net, key)
        dots = [
            [r["indices"][net][key] for r in v.trials.included if r["indices"][net][key] is not None]
            for v in views
        ]
        bars.append(
            _bars(
                f"{COMPARISON}/indices/{column}",
                f"{_title(heading)}: mean over seeds, 95 % CI, dots: seeds",
                heading,
                names,
                colours,
                [v.indices[column] for v in views],
                of=[len(v.trials.included) for v in views],
                dots=dots,
            )
        )
    return Comparison(COMPARISON, td, _by_network(bars), notes=(f"{COMPARISON}/notes", "Configurations"))


def log_numbers(rec: rr.RecordingStream, views: list[ConfigurationView]) -> None:
    """The numbers behind the plots as scalars on the ``episode`` timeline (each configuration's band,
    each trial's curve) and the notes of the comparison and of each configuration."""
    for v in views:
        if v.band is not None:
            path = f"{COMPARISON}/td_by_episode/{v.trials.configuration.id}"
            for name, values in (("mean", v.band.mean), ("ci_low", v.band.low), ("ci_high", v.band.high)):
                log_series(rec, f"{path}/{name}", v.band.episodes, values)
        for r in v.trials.records:
            curve = v.curves[r["id"]]
            if curve is not None:
                log_series(rec, f"{v.root}/td_by_episode/seed{r['seed']}", curve.episodes, curve.mean_abs_td)
        log_markdown(rec, f"{v.root}/notes", configuration_notes(v))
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


def configuration_tab(view: ConfigurationView) -> Comparison:
    """A configuration's tab: each seed's curve (grey if left out of the means), each index per seed,
    its trials."""
    legend = seed_legend(view)
    lines = [
        Line(name, colour, curve.episodes, curve.mean_abs_td)
        for r, (name, colour) in zip(view.trials.records, legend)
        if (curve := view.curves[r["id"]]) is not None
    ]
    td = LinePlot(f"{view.root}/td_plot", f"{TD_TITLE}, each seed", TD_Y_NAME, lines, legend)
    bars = []
    for net, key, heading in COLUMNS:
        values = [((r.get("indices") or {}).get(net) or {}).get(key) for r in view.trials.records]
        bars.append(
            _bars(
                f"{view.root}/indices/{column_key(net, key)}",
                f"{_title(heading)}, each seed",
                heading,
                [name for name, _ in legend],
                [colour for _, colour in legend],
                [None if v is None else Interval(v, v, v, 1) for v in values],
            )
        )
    return Comparison(view.name, td, _by_network(bars), notes=(f"{view.root}/notes", "Trials"))


# --------------------------------------------------------------------------------------------------
# The layout and the file


def sweep_tabs(views: list[ConfigurationView]) -> list[Comparison]:
    """sweep.rrd's plot tabs: the comparison, then a tab per configuration."""
    return [comparison_tab(views), *(configuration_tab(v) for v in views)]


def sweep_blueprint(tabs: list[Comparison], report: bool = True) -> rrb.Blueprint:
    """The one definition of sweep.rrd's layout: the tabs of :func:`sweep_tabs`, the report."""
    report_tab = [rrb.TextDocumentView(origin=REPORT, name="report")] if report else []
    return rrb.Blueprint(rrb.Tabs(*(comparison_view(t) for t in tabs), *report_tab), collapse_panels=True)


def write_sweep_rrd(
    path: Path, sweep: Sweep, records: dict[str, dict], out: Path, markdown: str | None = None
) -> list[ConfigurationView]:
    """Write ``path`` whole (a temporary file renamed over it) from the manifest's ``records`` and the
    trial folders under ``out``; ``markdown`` (sweep.md) becomes its report tab. Returns what it shows."""
    views = configuration_views(sweep, records, out)
    tabs = sweep_tabs(views)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"sweep-{time.strftime('%Y%m%dT%H%M%S')}")
    with replaced_whole(path) as tmp:
        rec.save(str(tmp), default_blueprint=sweep_blueprint(tabs, report=markdown is not None))
        try:
            for tab in tabs:
                log_comparison(rec, tab)
            log_numbers(rec, views)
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
