"""The Rerun sink: the run as a ``.rrd`` (and optionally a live viewer), and how it is presented.

Entity paths (see "Rerun .rrd" in docs/recording-format.md): ``<stream>/<field>`` scalars (or
``<stream>/<field>/<part>`` where the run's views split an array field), ``vectors/<name>/norm``
a vector's L2 norm (``vectors/<name>`` the raw vector, with ``vectors=True``), ``lines/<entity>``
the constant lines of the plot that draws ``<entity>`` first, ``events`` and ``run/metadata``.
:func:`blueprint` lays out the run's :class:`~telemetry.layout.RunViews`; :func:`metadata_markdown`
is the config tab. ``rerun`` is imported only when a sink is made.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from telemetry.files import open_new
from telemetry.layout import (
    Plot,
    RunViews,
    lines_entity,
    norm_entity,
    norm_names,
    step_series,
    unplotted,
    views_of,
)
from telemetry.sinks import Batch, RunSpec, Sink

EVENTS_ENTITY = "events"
METADATA_ENTITY = "run/metadata"
#: The timeline the viewer opens on.
DEFAULT_TIMELINE = "step"
#: Colour of a plot's constant lines (limits, references): data stays in the palette's colours.
LINE_GREY = [150, 150, 150]
#: Series colours, in order within each plot (Okabe-Ito, colour-blind safe; its dark blue last, as
#: it reads poorly on the viewer's dark background). The viewer's own pick can give two series of
#: one plot the same colour.
PALETTE = [
    [86, 180, 233],
    [230, 159, 0],
    [0, 158, 115],
    [213, 94, 0],
    [204, 121, 167],
    [240, 228, 66],
    [0, 114, 178],
]


def field_entity(stream: str, field: str) -> str:
    return f"{stream}/{field}"


def vector_entity(name: str) -> str:
    return f"vectors/{name}"


def metadata_markdown(run: RunSpec) -> str:
    """The run's id, seed and config as the markdown document logged at ``run/metadata``."""
    lines = [f"# Run `{run.run_id}`", "", f"seed: {run.seed}", "", "## Config", "", "```json"]
    lines += [json.dumps(run.config, indent=2, sort_keys=True, default=str), "```"]
    return "\n".join(lines)


def _x_axis(window: int | None):
    """The x axis of a plot: the whole recorded range (the viewer's default follows the cursor), or
    the last ``window`` steps up to the cursor."""
    import rerun as rr
    import rerun.blueprint as rrb

    if window is None:
        inf = rrb.TimeRangeBoundary.infinite()
        return rrb.TimeAxis(view_range=rr.TimeRange(start=inf, end=inf))
    start = rrb.TimeRangeBoundary.cursor_relative(seq=-int(window))
    return rrb.TimeAxis(
        view_range=rr.TimeRange(start=start, end=rrb.TimeRangeBoundary.cursor_relative(seq=0))
    )


def other_plots(run: RunSpec, views: RunViews) -> list[Plot]:
    """One plot per entity that no plot of ``views`` draws (the "Other fields" tab)."""
    return [Plot(e, (e,)) for e in unplotted(run, views)]


def series_colours(plots: Sequence[Plot], names: Mapping[str, Sequence[str]]) -> dict[str, list[list[int]]]:
    """Entity → one colour per series: :data:`PALETTE` in order within each plot, so that no two
    series of a plot share a colour (an entity drawn by several plots keeps its first)."""
    colours: dict[str, list[list[int]]] = {}
    for plot in plots:
        k = 0
        for entity in plot.entities:
            width = len(names[entity])
            if entity not in colours:
                colours[entity] = [PALETTE[(k + i) % len(PALETTE)] for i in range(width)]
            k += width
    return colours


def plot_view(plot: Plot):
    """One :class:`~telemetry.layout.Plot` as a time-series view of exactly its entities."""
    import rerun.blueprint as rrb

    contents = [f"+ /{e}" for e in plot.entities] + ([f"+ /{lines_entity(plot)}"] if plot.lines else [])
    return rrb.TimeSeriesView(origin="/", contents=contents, name=plot.title, axis_x=_x_axis(plot.window))


def blueprint(run: RunSpec):
    """The default Rerun layout: the run's :class:`~telemetry.layout.RunViews` (the producer's, else
    one row per stream) as rows of plots over the whole run in the first tab, the fields no plot
    draws in a second, and a tab with the run's metadata and events."""
    import rerun.blueprint as rrb

    views = views_of(run)
    rows = [rrb.Horizontal(*(plot_view(p) for p in row.plots), name=row.title) for row in views.rows]
    tabs = [rrb.Vertical(*rows, name="Training")]
    rest = other_plots(run, views)
    if rest:
        tabs.append(rrb.Grid(*(plot_view(p) for p in rest), name="Other fields"))
    tabs.append(
        rrb.Vertical(
            rrb.TextDocumentView(origin=METADATA_ENTITY, name="Config"),
            rrb.TextLogView(origin=EVENTS_ENTITY, name="Events"),
            row_shares=[3, 1],
            name="Run",
        )
    )
    return rrb.Blueprint(
        rrb.Tabs(*tabs),
        rrb.TimePanel(timeline=DEFAULT_TIMELINE, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),  # the plots get the window; both panels open on a click
        rrb.SelectionPanel(state="collapsed"),
    )


class RerunSink(Sink):
    """Writes the ``.rrd`` (and streams to ``live_url``, a Rerun gRPC URL, if given): every step
    stream, each vector's L2 norm, the events and the config; the raw vectors too with ``vectors``."""

    name = "rrd"

    def __init__(
        self,
        path: Path,
        run: RunSpec,
        *,
        overwrite: bool,
        queue_size: int,
        live_url: str | None = None,
        vectors: bool = False,
    ) -> None:
        super().__init__(path, queue_size)
        import rerun as rr

        self.rr = rr
        self.vectors = vectors
        open_new(path, overwrite).close()  # claim the path with the same no-overwrite rule
        self.rec = rr.RecordingStream(run.application_id, recording_id=run.run_id)
        layout = blueprint(run)
        if live_url:  # also stream to a running viewer (`rerun` or rr.spawn) while writing the file
            self.rec.set_sinks(rr.FileSink(str(path)), rr.GrpcSink(live_url), default_blueprint=layout)
        else:
            self.rec.save(str(path), default_blueprint=layout)
        self.rec.log(
            METADATA_ENTITY,
            rr.TextDocument(metadata_markdown(run), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        views = views_of(run)
        self.series = step_series(run, views)
        self.lines = {
            lines_entity(p): p.lines for row in views.rows for p in row.plots if p.lines
        }  # entity -> (name, value) pairs
        names = {**{e: s.names for e, s in self.series.items()}, **norm_names(run, views)}
        plots = [p for row in views.rows for p in row.plots] + other_plots(run, views)
        colours = series_colours(plots, names)
        for entity, labels in names.items():
            style = rr.SeriesLines(names=list(labels), colors=colours.get(entity))
            self.rec.log(entity, style, static=True)
        for entity, lines in self.lines.items():
            grey = [LINE_GREY] * len(lines)
            self.rec.log(entity, rr.SeriesLines(names=[n for n, _ in lines], colors=grey), static=True)

    def _time_columns(self, steps, episodes, sim_times, log_ns):
        rr = self.rr
        return [
            rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
            rr.TimeColumn("episode", sequence=np.asarray(episodes, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(sim_times, dtype=np.float64)),
            rr.TimeColumn("wall_time", timestamp=np.asarray(log_ns, dtype=np.int64).astype("datetime64[ns]")),
        ]

    def _write_steps(self, stream: str, block) -> None:
        rr, n, c = self.rr, block.count, block.columns
        times = self._time_columns(c["step"][:n], c["episode"][:n], c["sim_time"][:n], block.log_time[:n])
        for entity, s in self.series.items():
            if s.stream != stream:
                continue
            column = c[s.field][:n]
            # float64, and a fresh copy: Rerun aliases buffers
            values = np.array(column[:, s.start : s.stop] if s.array else column, dtype=np.float64)
            scalars = rr.Scalars.columns(scalars=values.ravel())
            if s.array:
                scalars = scalars.partition(np.full(n, s.stop - s.start))
            self.rec.send_columns(entity, indexes=times, columns=scalars)

    def _write_lines(self, batch: Batch) -> None:
        """The constant lines at the batch's first and last step: over all batches, the whole run."""
        if not self.lines:
            return
        rows = []  # (step, episode, sim_time, log ns) of each block's first and last record
        for b in (b for b in batch.steps.values() if b.count):
            c, ends = b.columns, (0, b.count - 1)
            rows += [(c["step"][i], c["episode"][i], c["sim_time"][i], b.log_time[i]) for i in ends]
        for b in (b for b in batch.vectors if b.count):
            rows += [(b.steps[i], b.episodes[i], b.sim_times[i], b.log_ns[i]) for i in (0, b.count - 1)]
        if not rows:
            return
        rows.sort(key=lambda r: int(r[0]))
        times = self._time_columns(*zip(rows[0], rows[-1]))
        for entity, lines in self.lines.items():
            values = np.tile(np.array([v for _, v in lines], dtype=np.float64), 2)
            scalars = self.rr.Scalars.columns(scalars=values).partition([len(lines)] * 2)
            self.rec.send_columns(entity, indexes=times, columns=scalars)

    def write(self, batch: Batch) -> None:
        rr, rec = self.rr, self.rec
        for stream, block in batch.steps.items():
            if block.count:
                self._write_steps(stream, block)
        self._write_lines(batch)
        for block in batch.vectors:
            n = block.count
            times = self._time_columns(
                block.steps[:n], block.episodes[:n], block.sim_times[:n], block.log_ns[:n]
            )
            if self.vectors:
                import pyarrow as pa

                # A fresh, aligned copy: Rerun aliases buffers, and arrow aborts the process on a float32
                # buffer at the records' unaligned offsets (ascontiguousarray would not copy a single row).
                matrix = np.array(block.values[:n], dtype=np.float32, copy=True)
                offsets = np.arange(0, matrix.size + 1, matrix.shape[1], dtype=np.int32)
                values = pa.ListArray.from_arrays(pa.array(offsets), pa.array(matrix.ravel()))
                rec.send_columns(
                    vector_entity(block.name), indexes=times, columns=rr.AnyValues.columns(values=values)
                )
            norms = np.linalg.norm(block.values[:n].astype(np.float64), axis=1)  # a fresh array
            norms = rr.Scalars.columns(scalars=norms)
            rec.send_columns(norm_entity(block.name), indexes=times, columns=norms)
        for step, episode, sim_time, log_ns, kind, message in batch.events:
            rec.set_time("step", sequence=step)
            rec.set_time("episode", sequence=episode)
            rec.set_time("sim_time", duration=sim_time)
            rec.set_time("wall_time", timestamp=np.datetime64(log_ns, "ns"))
            rec.log(EVENTS_ENTITY, rr.TextLog(f"{kind}: {message}", level=rr.TextLogLevel.WARN))
        rec.flush()

    def finish(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


__all__ = [
    "EVENTS_ENTITY",
    "METADATA_ENTITY",
    "PALETTE",
    "RerunSink",
    "blueprint",
    "field_entity",
    "metadata_markdown",
    "norm_entity",
    "other_plots",
    "plot_view",
    "series_colours",
    "vector_entity",
]
