"""The Rerun sink: the run as a ``.rrd`` (and optionally a live viewer), and how it is presented.

Entity paths (see "Rerun .rrd" in docs/recording-format.md): ``<stream>/<field>`` scalars,
``vectors/<name>`` the raw vector, ``vectors/<name>/norm`` its L2 norm, ``events`` and
``run/metadata``. :func:`blueprint` and :func:`metadata_markdown` are the default presentation.
``rerun`` is imported only when a sink is made.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from telemetry.files import open_new
from telemetry.sinks import Batch, RunSpec, Sink

EVENTS_ENTITY = "events"
METADATA_ENTITY = "run/metadata"
#: The timeline the viewer opens on.
DEFAULT_TIMELINE = "step"


def field_entity(stream: str, field: str) -> str:
    return f"{stream}/{field}"


def vector_entity(name: str) -> str:
    return f"vectors/{name}"


def norm_entity(name: str) -> str:
    return f"{vector_entity(name)}/norm"


def metadata_markdown(run: RunSpec) -> str:
    """The run's id, seed and config as the markdown document logged at ``run/metadata``."""
    lines = [f"# Run `{run.run_id}`", "", f"seed: {run.seed}", "", "## Config", "", "```json"]
    lines += [json.dumps(run.config, indent=2, sort_keys=True, default=str), "```"]
    return "\n".join(lines)


def blueprint(run: RunSpec):
    """The default Rerun layout: one time-series plot per field of each step stream and per vector
    norm, and a tab with the run's metadata and events."""
    import rerun.blueprint as rrb

    views = []
    for stream, codec in run.step_codecs.items():
        for spec in codec.fields:
            views.append(
                rrb.TimeSeriesView(origin=field_entity(stream, spec.name), name=f"{stream}: {spec.name}")
            )
    for name in run.vector_dims:
        views.append(rrb.TimeSeriesView(origin=norm_entity(name), name=f"‖{name}‖"))
    return rrb.Blueprint(
        rrb.Tabs(
            rrb.Grid(*views, name="Training"),
            rrb.Vertical(
                rrb.TextDocumentView(origin=METADATA_ENTITY),
                rrb.TextLogView(origin=EVENTS_ENTITY),
                name="Run",
            ),
        ),
        rrb.TimePanel(timeline=DEFAULT_TIMELINE),
        collapse_panels=False,
    )


class RerunSink(Sink):
    """Writes the ``.rrd`` (and streams to ``live_url``, a Rerun gRPC URL, if given)."""

    name = "rrd"

    def __init__(
        self, path: Path, run: RunSpec, *, overwrite: bool, queue_size: int, live_url: str | None = None
    ) -> None:
        super().__init__(path, queue_size)
        import rerun as rr

        self.rr = rr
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
        for stream, codec in run.step_codecs.items():
            for spec in codec.fields:
                if spec.shape:
                    names = [f"{spec.name}[{i}]" for i in range(spec.width)]
                    self.rec.log(field_entity(stream, spec.name), rr.SeriesLines(names=names), static=True)

    def _time_columns(self, steps, episodes, sim_times, log_ns):
        rr = self.rr
        return [
            rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
            rr.TimeColumn("episode", sequence=np.asarray(episodes, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(sim_times, dtype=np.float64)),
            rr.TimeColumn("wall_time", timestamp=np.asarray(log_ns, dtype=np.int64).astype("datetime64[ns]")),
        ]

    def write(self, batch: Batch) -> None:
        rr, rec = self.rr, self.rec
        for stream, block in batch.steps.items():
            n = block.count
            if n == 0:
                continue
            c = block.columns
            times = self._time_columns(c["step"][:n], c["episode"][:n], c["sim_time"][:n], block.log_time[:n])
            for spec in block.codec.fields:
                values = np.asarray(c[spec.name][:n], dtype=np.float64)  # a fresh copy: Rerun aliases buffers
                scalars = rr.Scalars.columns(scalars=values.ravel())
                if spec.shape:
                    scalars = scalars.partition(np.full(n, spec.width))
                rec.send_columns(field_entity(stream, spec.name), indexes=times, columns=scalars)
        if batch.vectors:
            import pyarrow as pa
        for block in batch.vectors:
            n = block.count
            # A fresh, aligned copy: Rerun aliases buffers, and arrow aborts the process on a float32
            # buffer at the records' unaligned offsets (ascontiguousarray would not copy a single row).
            matrix = np.array(block.values[:n], dtype=np.float32, copy=True)
            offsets = np.arange(0, matrix.size + 1, matrix.shape[1], dtype=np.int32)
            values = pa.ListArray.from_arrays(pa.array(offsets), pa.array(matrix.ravel()))
            times = self._time_columns(
                block.steps[:n], block.episodes[:n], block.sim_times[:n], block.log_ns[:n]
            )
            rec.send_columns(
                vector_entity(block.name), indexes=times, columns=rr.AnyValues.columns(values=values)
            )
            norms = np.linalg.norm(matrix.astype(np.float64), axis=1)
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
    "RerunSink",
    "blueprint",
    "field_entity",
    "metadata_markdown",
    "norm_entity",
    "vector_entity",
]
