"""The recorder: named step streams, named vectors and events, written to MCAP and Rerun.

The training thread only copies values into preallocated numpy blocks. Full blocks (or whatever
accumulated in the last second) go to one writer thread per file through a bounded queue; when a
queue is full the producer waits, so nothing is ever dropped. A writer's failure is raised in the
producer as :class:`RecorderError` at the next call. Every batch ends with a flush, so a SIGKILL
loses at most about ``flush_interval`` seconds. Closing (also on Ctrl-C, via the context manager)
finishes both files with their index and footer.

telemetry knows nothing of RL algorithms: it records fields and vectors by name.
"""

from __future__ import annotations

import functools
import json
import platform
import queue
import subprocess
import threading
import time
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import numpy as np

from telemetry.errors import RecorderError, RecordingExistsError
from telemetry.mcap_writer import ChunkedMcapWriter, message_dtype
from telemetry.wire import (
    EVENT_MESSAGE,
    EVENT_SCHEMA,
    TIMELINE_FIELDS,
    VECTOR_MESSAGE,
    VECTOR_SCHEMA,
    FieldSpec,
    StepCodec,
    encode_event,
    fill_vector_records,
    vector_record_dtype,
)

FORMAT_VERSION = 1
PROFILE = "rl-landscape"
APPLICATION_ID = "rl-landscape"
#: Default stride of vector records. A paper run (100 episodes × 5000 steps) then keeps 1,000 strided
#: records + 100 episode-end records of ~15k float32 (actor, critic, target critic) ≈ 65 MB.
DEFAULT_WEIGHTS_EVERY = 500
_PACKAGES = ("rl-landscape", "numpy", "torch", "rerun-sdk", "mcap", "protobuf", "gymnasium", "scikit-learn")


def step_topic(stream: str) -> str:
    return f"/{stream}"


def vector_topic(name: str) -> str:
    return f"/vectors/{name}"


EVENTS_TOPIC = "/events"


@functools.lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    """Installed versions of the packages a recording depends on (without importing them)."""
    versions = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            continue
    return versions


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def _open_exclusive(path: Path, overwrite: bool):
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return open(path, "wb" if overwrite else "xb")
    except FileExistsError:
        raise RecordingExistsError(path, "already exists; refusing to overwrite (use --force)") from None
    except IsADirectoryError:
        raise RecordingExistsError(path, "is a directory") from None


@dataclass
class _StepBlock:
    """Columns of up to ``rows`` records of one step stream (timelines included)."""

    codec: StepCodec
    rows: int
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    log_time: np.ndarray = field(init=False)
    count: int = 0

    def __post_init__(self) -> None:
        self.columns = {
            "step": np.empty(self.rows, np.uint64),
            "episode": np.empty(self.rows, np.uint32),
            "sim_time": np.empty(self.rows, np.float64),
            "wall_time": np.empty(self.rows, np.float64),
        }
        for spec in self.codec.fields:
            shape = (self.rows, *spec.shape)
            self.columns[spec.name] = np.empty(shape, np.bool_ if spec.dtype == "bool" else spec.dtype)
        self.log_time = np.empty(self.rows, np.int64)


class _VectorBlock:
    """Up to ``capacity`` vectors of one stream, copied straight into the MCAP message records of
    one chunk (the values' only copy on the training thread); the writer fills in the headers."""

    def __init__(self, name: str, dim: int, capacity: int) -> None:
        self.name, self.capacity, self.count = name, capacity, 0
        self.records = np.empty(capacity, message_dtype(vector_record_dtype(dim)))
        self.values = self.records["data"]["values"]  # (capacity, dim) view into the records
        self.steps = np.empty(capacity, np.uint64)
        self.episodes = np.empty(capacity, np.uint32)
        self.sim_times = np.empty(capacity, np.float64)
        self.log_ns = np.empty(capacity, np.int64)


@dataclass
class _Batch:
    """What one hand-off carries to the writers. Arrays are never touched again by the producer."""

    steps: dict[str, _StepBlock]
    vectors: list[_VectorBlock]
    events: list[tuple[int, int, float, int, str, str]]


class _Sink:
    """A writer thread fed by a bounded queue."""

    name = "sink"

    def __init__(self, path: Path, queue_size: int) -> None:
        self.path = path
        self.queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name=f"telemetry-{self.name}", daemon=True)

    def _run(self) -> None:
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    break
                self.write(item)
        except BaseException as exc:  # surfaced in the producer
            self.error = exc
            while True:  # keep draining so the producer never deadlocks on a dead writer
                if self.queue.get() is None:
                    break
        finally:
            try:
                self.finish()
            except BaseException as exc:
                self.error = self.error or exc

    def write(self, batch: _Batch) -> None:
        raise NotImplementedError

    def finish(self) -> None:
        raise NotImplementedError


class _McapSink(_Sink):
    name = "mcap"

    def __init__(self, path: Path, queue_size: int, recorder: Recorder, overwrite: bool) -> None:
        super().__init__(path, queue_size)
        self.file = _open_exclusive(path, overwrite)
        self.writer = ChunkedMcapWriter(
            self.file, profile=PROFILE, library=f"rl-landscape {package_versions().get('rl-landscape', '')}"
        )
        self.channels: dict[str, int] = {}
        for stream, codec in recorder.step_codecs.items():
            sid = self.writer.register_schema(codec.message_name, "protobuf", codec.schema)
            self.channels[stream] = self.writer.register_channel(
                step_topic(stream), "protobuf", sid, {"kind": "steps", "stream": stream}
            )
        vector_sid = self.writer.register_schema(VECTOR_MESSAGE, "protobuf", VECTOR_SCHEMA)
        for name, dim in recorder.vector_dims.items():
            self.channels["vector:" + name] = self.writer.register_channel(
                vector_topic(name), "protobuf", vector_sid, {"kind": "vector", "name": name, "dim": str(dim)}
            )
        event_sid = self.writer.register_schema(EVENT_MESSAGE, "protobuf", EVENT_SCHEMA)
        self.channels["events"] = self.writer.register_channel(
            EVENTS_TOPIC, "protobuf", event_sid, {"kind": "events"}
        )
        self.writer.add_metadata("rl_landscape.run", recorder.run_metadata())
        for name, layout in recorder.vector_layouts.items():
            self.writer.add_metadata(
                f"rl_landscape.layout.{name}", {"name": name, "layout": json.dumps(layout)}
            )
        now = time.time_ns()
        config = json.dumps(recorder.config, indent=2, sort_keys=True, default=str).encode()
        self.writer.add_attachment(now, now, "config.json", "application/json", config)
        self.writer.flush()  # header, schemas and metadata reach the disk first: a killed run keeps them

    def write(self, batch: _Batch) -> None:
        # One chunk per stream and batch: a chunk never mixes small streams with bulky vectors, so
        # readers of scalars skip the vector chunks entirely instead of decompressing them.
        for stream, block in batch.steps.items():
            n = block.count
            if n:
                records = block.codec.encode(block.columns, n)
                sequences = block.columns["step"][:n] & 0xFFFFFFFF
                self.writer.add_chunk(self.channels[stream], block.log_time[:n], sequences, records)
        for step, episode, sim_time, log_ns, kind, message in batch.events:
            data = encode_event(step, episode, sim_time, log_ns / 1e9, kind, message)
            payload = np.frombuffer(data, dtype=f"V{len(data)}")
            self.writer.add_chunk(
                self.channels["events"], np.array([log_ns]), np.array([step & 0xFFFFFFFF]), payload
            )
        for block in batch.vectors:
            n = block.count
            records = block.records[:n]
            steps = block.steps[:n]
            fill_vector_records(
                records["data"], steps, block.episodes[:n], block.sim_times[:n], block.log_ns[:n] / 1e9
            )
            records["log_time"] = block.log_ns[:n]
            records["sequence"] = steps & 0xFFFFFFFF
            # Trained float32 weights barely compress (~7 % with zstd) and zstd would halve the
            # write rate: vector chunks are stored uncompressed (each chunk names its compression).
            self.writer.add_message_records(self.channels["vector:" + block.name], records, compress=False)
        self.writer.flush()

    def finish(self) -> None:
        try:
            self.writer.finish()
        finally:
            self.file.close()


class _RrdSink(_Sink):
    name = "rrd"

    def __init__(self, path: Path, queue_size: int, recorder: Recorder, overwrite: bool) -> None:
        super().__init__(path, queue_size)
        import rerun as rr

        self.rr = rr
        _open_exclusive(path, overwrite).close()  # claim the path with the same no-overwrite rule
        self.rec = rr.RecordingStream(recorder.application_id, recording_id=recorder.run_id)
        if recorder.live_url:  # also stream to a running viewer (`rerun` or rr.spawn) while writing the file
            self.rec.set_sinks(
                rr.FileSink(str(path)), rr.GrpcSink(recorder.live_url), default_blueprint=recorder.blueprint()
            )
        else:
            self.rec.save(str(path), default_blueprint=recorder.blueprint())
        self.rec.log(
            "run/metadata",
            rr.TextDocument(recorder.metadata_markdown(), media_type=rr.MediaType.MARKDOWN),
            static=True,
        )
        for stream, codec in recorder.step_codecs.items():
            for spec in codec.fields:
                if spec.shape:
                    names = [f"{spec.name}[{i}]" for i in range(spec.width)]
                    self.rec.log(f"{stream}/{spec.name}", rr.SeriesLines(names=names), static=True)

    def _time_columns(self, steps, episodes, sim_times, log_ns):
        rr = self.rr
        return [
            rr.TimeColumn("step", sequence=np.asarray(steps, dtype=np.int64)),
            rr.TimeColumn("episode", sequence=np.asarray(episodes, dtype=np.int64)),
            rr.TimeColumn("sim_time", duration=np.asarray(sim_times, dtype=np.float64)),
            rr.TimeColumn("wall_time", timestamp=np.asarray(log_ns, dtype=np.int64).astype("datetime64[ns]")),
        ]

    def write(self, batch: _Batch) -> None:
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
                rec.send_columns(f"{stream}/{spec.name}", indexes=times, columns=scalars)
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
                f"vectors/{block.name}", indexes=times, columns=rr.AnyValues.columns(values=values)
            )
            norms = np.linalg.norm(matrix.astype(np.float64), axis=1)
            rec.send_columns(
                f"vectors/{block.name}/norm", indexes=times, columns=rr.Scalars.columns(scalars=norms)
            )
        for step, episode, sim_time, log_ns, kind, message in batch.events:
            rec.set_time("step", sequence=step)
            rec.set_time("episode", sequence=episode)
            rec.set_time("sim_time", duration=sim_time)
            rec.set_time("wall_time", timestamp=np.datetime64(log_ns, "ns"))
            rec.log("events", rr.TextLog(f"{kind}: {message}", level=rr.TextLogLevel.WARN))
        rec.flush()

    def finish(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


class Recorder:
    """Records one run to an MCAP archive (and optionally a Rerun ``.rrd``).

    Usage::

        with Recorder("runs/r.mcap", rrd_path="runs/r.rrd", config=cfg, seed=0) as rec:
            rec.add_step_stream("train", [FieldSpec("td_error"), FieldSpec("state", (7,))])
            rec.add_vector_stream("actor", dim, layout={...})
            rec.start()
            for step ...:
                rec.record_step("train", step, episode, sim_time, td_error=e, state=x)
                if rec.wants_vector(step, episode_end):
                    rec.record_vector("actor", step, episode, sim_time, weights)

    Args:
        path: the MCAP file to create. Existing files are refused unless ``overwrite``.
        rrd_path: the Rerun recording to create beside it, or None for MCAP only.
        run_id: the run's id (default: a new UUID); also the Rerun recording id.
        config: every hyperparameter of the run (JSON-serialisable); stored as metadata and as the
            ``config.json`` attachment.
        seed: the run's seed, stored in the metadata.
        weights_every: stride of vector records (see :meth:`wants_vector`).
        extra_metadata: more ``str -> str`` entries for the run metadata record.
        block_rows: records per step-stream block handed to the writers.
        queue_blocks: bound of each writer's queue, in blocks.
        flush_interval: seconds after which a partial block is handed off anyway.
        live_url: a Rerun gRPC URL (e.g. ``rerun+http://127.0.0.1:9876/proxy``) to stream the .rrd
            data to a live viewer as well.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rrd_path: str | Path | None = None,
        run_id: str | None = None,
        config: Mapping[str, Any] | None = None,
        seed: int | None = None,
        weights_every: int = DEFAULT_WEIGHTS_EVERY,
        application_id: str = APPLICATION_ID,
        extra_metadata: Mapping[str, str] | None = None,
        overwrite: bool = False,
        block_rows: int = 8192,
        queue_blocks: int = 8,
        flush_interval: float = 1.0,
        live_url: str | None = None,
    ) -> None:
        if int(weights_every) != weights_every or weights_every < 1:
            raise ValueError(f"weights_every must be a positive integer, got {weights_every!r}")
        self.path = Path(path)
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self.run_id = run_id or str(uuid.uuid4())
        self.config = dict(config or {})
        self.seed = seed
        self.weights_every = int(weights_every)
        self.application_id = application_id
        self.extra_metadata = {str(k): str(v) for k, v in (extra_metadata or {}).items()}
        self.overwrite = overwrite
        self.block_rows = block_rows
        self.queue_blocks = queue_blocks
        self.flush_interval = flush_interval
        self.live_url = live_url
        self.step_codecs: dict[str, StepCodec] = {}
        self.vector_dims: dict[str, int] = {}
        self.vector_layouts: dict[str, dict] = {}
        self._sinks: list[_Sink] = []
        self._blocks: dict[str, _StepBlock] = {}
        self._vector_blocks: dict[str, _VectorBlock] = {}  # the block each stream is filling
        self._full_vector_blocks: list[_VectorBlock] = []
        self._vector_capacity: dict[str, int] = {}  # grows while a stream fills its blocks
        self._vector_bytes = 0
        self._events: list = []
        self._started = False
        self._closed = False
        self.producer_wait_s = 0.0  # time the training thread spent waiting on full queues
        self.records_written = 0

    # --- declaration ---------------------------------------------------------------------------

    def add_step_stream(self, name: str, fields: Iterable[FieldSpec]) -> None:
        """Declare a stream of per-step records with the given named fields."""
        self._check_not_started()
        if name in self.step_codecs or not name.replace("-", "_").isidentifier():
            raise ValueError(f"step stream name {name!r} is taken or not an identifier")
        self.step_codecs[name] = StepCodec(name, list(fields))

    def add_vector_stream(self, name: str, dim: int, layout: Mapping[str, Any] | None = None) -> None:
        """Declare a vector stream of ``dim`` float32 values; ``layout`` says what is inside it."""
        self._check_not_started()
        if name in self.vector_dims or not name.replace("-", "_").isidentifier():
            raise ValueError(f"vector stream name {name!r} is taken or not an identifier")
        self.vector_dims[name] = int(dim)
        self.vector_layouts[name] = {"dim": int(dim), **dict(layout or {})}

    def _check_not_started(self) -> None:
        if self._started:
            raise RuntimeError("streams must be declared before start()")

    # --- metadata ------------------------------------------------------------------------------

    def run_metadata(self) -> dict[str, str]:
        streams = {
            name: [{"name": f.name, "shape": list(f.shape), "dtype": f.dtype} for f in codec.fields]
            for name, codec in self.step_codecs.items()
        }
        return {
            "format_version": str(FORMAT_VERSION),
            "run_id": self.run_id,
            "seed": "" if self.seed is None else str(self.seed),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "git_commit": git_commit() or "",
            "versions": json.dumps(dict(package_versions()), sort_keys=True),
            "config": json.dumps(self.config, sort_keys=True, default=str),
            "weights_every": str(self.weights_every),
            "application_id": self.application_id,
            "step_streams": json.dumps(streams),
            "vector_streams": json.dumps(self.vector_dims),
            **self.extra_metadata,
        }

    def metadata_markdown(self) -> str:
        lines = [f"# Run `{self.run_id}`", "", f"seed: {self.seed}", "", "## Config", "", "```json"]
        lines += [json.dumps(self.config, indent=2, sort_keys=True, default=str), "```"]
        return "\n".join(lines)

    def blueprint(self):
        """The default Rerun layout: one time-series plot per field of each step stream."""
        import rerun.blueprint as rrb

        views = []
        for stream, codec in self.step_codecs.items():
            for spec in codec.fields:
                views.append(
                    rrb.TimeSeriesView(origin=f"{stream}/{spec.name}", name=f"{stream}: {spec.name}")
                )
        for name in self.vector_dims:
            views.append(rrb.TimeSeriesView(origin=f"vectors/{name}/norm", name=f"‖{name}‖"))
        return rrb.Blueprint(
            rrb.Tabs(
                rrb.Grid(*views, name="Training"),
                rrb.Vertical(
                    rrb.TextDocumentView(origin="run/metadata"), rrb.TextLogView(origin="events"), name="Run"
                ),
            ),
            rrb.TimePanel(timeline="step"),
            collapse_panels=False,
        )

    # --- lifecycle -----------------------------------------------------------------------------

    def start(self) -> Recorder:
        """Create the files, write the metadata and start the writer threads."""
        if self._started:
            return self
        if not self.step_codecs and not self.vector_dims:
            raise ValueError("declare at least one stream before start()")
        for path in (self.path, self.rrd_path):
            if path is not None and path.exists() and not self.overwrite:
                raise RecordingExistsError(path, "already exists; refusing to overwrite (use --force)")
        self._sinks.append(_McapSink(self.path, self.queue_blocks, self, self.overwrite))
        if self.rrd_path is not None:
            try:
                self._sinks.append(_RrdSink(self.rrd_path, self.queue_blocks, self, self.overwrite))
            except BaseException:
                self._sinks[0].finish()
                raise
        for sink in self._sinks:
            sink.thread.start()
        self._blocks = {name: _StepBlock(codec, self.block_rows) for name, codec in self.step_codecs.items()}
        self._started = True
        self._t0_wall_ns = time.time_ns()
        self._t0_mono_ns = time.monotonic_ns()
        self._last_handoff_ns = self._t0_wall_ns  # on the recorder's clock (see _now_ns)
        return self

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _now_ns(self) -> int:
        # Wall-clock nanoseconds that never go backwards: anchored once, advanced by the monotonic clock.
        return self._t0_wall_ns + (time.monotonic_ns() - self._t0_mono_ns)

    # --- recording (training thread) -----------------------------------------------------------

    def wants_vector(self, step: int, episode_end: bool = False) -> bool:
        """True every ``weights_every`` steps and at each episode end."""
        return episode_end or step % self.weights_every == 0

    def record_step(self, stream: str, step: int, episode: int, sim_time: float, **values: Any) -> None:
        """Append one record to a step stream; every declared field must be given."""
        block = self._blocks[stream]
        row = block.count
        columns = block.columns
        now = self._now_ns()  # one clock read serves the timestamp and the flush deadline
        block.log_time[row] = now
        columns["step"][row] = step
        columns["episode"][row] = episode
        columns["sim_time"][row] = sim_time
        if len(values) != len(block.codec.fields):
            missing = {f.name for f in block.codec.fields} - set(values)
            raise ValueError(f"stream {stream!r}: missing fields {sorted(missing)} or unknown ones given")
        for name, value in values.items():
            columns[name][row] = value
        block.count = row + 1
        if block.count == block.rows or now - self._last_handoff_ns >= self.flush_interval * 1e9:
            self._handoff()

    def record_steps(
        self,
        stream: str,
        steps: np.ndarray,
        episodes: np.ndarray,
        sim_times: np.ndarray,
        log_times: np.ndarray,
        values: Mapping[str, np.ndarray],
    ) -> None:
        """Append many records at once (columns with a leading axis of N rows); ``log_times`` are the
        wall-clock nanoseconds at which each row was taken (see :meth:`now_ns`)."""
        block = self._blocks[stream]
        if set(values) != {f.name for f in block.codec.fields}:
            raise ValueError(
                f"stream {stream!r}: fields must be exactly {[f.name for f in block.codec.fields]}"
            )
        n, start = len(steps), 0
        while start < n:
            row = block.count
            take = min(n - start, block.rows - row)
            end = row + take
            columns = block.columns
            columns["step"][row:end] = steps[start : start + take]
            columns["episode"][row:end] = episodes[start : start + take]
            columns["sim_time"][row:end] = sim_times[start : start + take]
            block.log_time[row:end] = log_times[start : start + take]
            for name, value in values.items():
                columns[name][row:end] = value[start : start + take]
            block.count = end
            start += take
            if (
                block.count == block.rows
                or self._now_ns() - self._last_handoff_ns >= self.flush_interval * 1e9
            ):
                self._handoff()
                block = self._blocks[stream]

    def now_ns(self) -> int:
        """The recorder's clock: wall-clock nanoseconds that never go backwards."""
        return self._now_ns()

    #: Vector chunks are cut at about this many bytes, so reading one never inflates a huge buffer.
    vector_chunk_bytes = 4 * 2**20

    def record_vector(self, name: str, step: int, episode: int, sim_time: float, values: Any) -> None:
        """Record one vector (copied now, so the caller may keep mutating its buffer)."""
        dim = self.vector_dims[name]
        source = np.asarray(values)
        if source.size != dim:
            raise ValueError(f"vector {name!r} has {dim} values, got {source.size}")
        block = self._vector_blocks.get(name)
        if block is None:
            capacity = self._vector_capacity.get(name, 16)
            block = self._vector_blocks[name] = _VectorBlock(name, dim, capacity)
        i = block.count
        block.values[i] = source.reshape(-1)
        block.steps[i], block.episodes[i], block.sim_times[i] = step, episode, sim_time
        block.log_ns[i] = self._now_ns()
        block.count = i + 1
        if block.count == block.capacity:  # one full chunk; the next block of this stream is larger
            self._full_vector_blocks.append(self._vector_blocks.pop(name))
            self._vector_capacity[name] = min(
                2 * block.capacity, max(1, self.vector_chunk_bytes // (4 * dim))
            )
        self._vector_bytes += 4 * dim
        if self._vector_bytes >= 16 * 2**20:
            self._handoff()

    def event(self, kind: str, message: str, step: int, episode: int, sim_time: float) -> None:
        """Record an event (e.g. ``diverged``); it is handed to the writers at once."""
        self._events.append((int(step), int(episode), float(sim_time), self._now_ns(), kind, message))
        self._handoff()

    def check(self) -> None:
        """Raise :class:`RecorderError` if a writer thread has failed."""
        for sink in self._sinks:
            if sink.error is not None:
                raise RecorderError(sink.path, f"writing failed: {type(sink.error).__name__}: {sink.error}")

    def _take_batch(self) -> _Batch:
        """Everything recorded since the last hand-off; the producer starts on fresh blocks."""
        for block in self._blocks.values():  # the wall_time timeline, from the log times in one go
            np.divide(block.log_time[: block.count], 1e9, out=block.columns["wall_time"][: block.count])
        vectors = self._full_vector_blocks + [b for b in self._vector_blocks.values() if b.count]
        batch = _Batch(self._blocks, vectors, self._events)
        self.records_written += sum(b.count for b in self._blocks.values())
        self._blocks = {name: _StepBlock(codec, self.block_rows) for name, codec in self.step_codecs.items()}
        self._vector_blocks, self._full_vector_blocks = {}, []
        self._vector_bytes, self._events = 0, []
        return batch

    def _handoff(self) -> None:
        self.check()
        batch = self._take_batch()
        self._last_handoff_ns = self._now_ns()
        for sink in self._sinks:
            self._put(sink, batch)

    def _put(self, sink: _Sink, item: Any) -> None:
        try:
            sink.queue.put_nowait(item)
            return
        except queue.Full:
            pass
        start = time.perf_counter()
        while True:  # wait (never drop), but notice a writer that died meanwhile
            try:
                sink.queue.put(item, timeout=0.1)
                break
            except queue.Full:
                if not sink.thread.is_alive():
                    raise RecorderError(sink.path, "writer thread stopped unexpectedly") from None
        self.producer_wait_s += time.perf_counter() - start

    def close(self) -> None:
        """Hand off what is left, stop the writers and finish both files. Safe to call twice."""
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        try:
            batch = self._take_batch()
            if batch.vectors or batch.events or any(b.count for b in batch.steps.values()):
                for sink in self._sinks:
                    self._put(sink, batch)
        finally:
            for sink in self._sinks:
                self._put(sink, None)
            for sink in self._sinks:
                sink.thread.join()
        self.check()


class RecorderGroup:
    """Step records of several recorders taken in lockstep, buffered together.

    A lockstep producer (K agents, one row each per step) writes one row of K values per field
    with :meth:`record`; every ``rows`` steps (or ``flush_interval`` / 4 seconds) the group hands
    each recorder its column slice in one :meth:`Recorder.record_steps` call. The per-step cost is
    then one array assignment per field, whatever K is.
    """

    def __init__(self, recorders: list[Recorder], stream: str, rows: int = 512) -> None:
        self.recorders = list(recorders)
        self.stream = stream
        self.rows = rows
        codec = self.recorders[0].step_codecs[stream]
        self.fields = codec.fields
        k = len(self.recorders)
        self._columns = {
            f.name: np.empty((rows, k, *f.shape), np.bool_ if f.dtype == "bool" else f.dtype)
            for f in self.fields
        }
        self._steps = np.empty(rows, np.uint64)
        self._episodes = np.empty((rows, k), np.uint32)
        self._sim_times = np.empty((rows, k), np.float64)
        self._log_times = np.empty(rows, np.int64)
        self._count = 0
        self._interval = self.recorders[0].flush_interval / 4
        self._last = time.monotonic()

    def record(self, step: int, episodes: np.ndarray, sim_times: np.ndarray, **values: np.ndarray) -> None:
        """One lockstep row: ``values[name]`` has shape (K, *field shape)."""
        i = self._count
        self._steps[i] = step
        self._episodes[i] = episodes
        self._sim_times[i] = sim_times
        self._log_times[i] = self.recorders[0].now_ns()
        columns = self._columns
        for name, value in values.items():
            columns[name][i] = value
        self._count = i + 1
        if self._count == self.rows or time.monotonic() - self._last >= self._interval:
            self.flush()

    def flush(self) -> None:
        """Hand every recorder its rows so far."""
        n = self._count
        if n:
            steps, logs = self._steps[:n], self._log_times[:n]
            for k, rec in enumerate(self.recorders):
                rec.record_steps(
                    self.stream,
                    steps,
                    self._episodes[:n, k],
                    self._sim_times[:n, k],
                    logs,
                    {name: col[:n, k] for name, col in self._columns.items()},
                )
        self._count = 0
        self._last = time.monotonic()

    def remove(self, indices: list[int]) -> None:
        """Flush, then drop the recorders at ``indices`` (e.g. agents that finished)."""
        self.flush()
        keep = [i for i in range(len(self.recorders)) if i not in set(indices)]
        self.recorders = [self.recorders[i] for i in keep]
        self._columns = {name: np.ascontiguousarray(col[:, keep]) for name, col in self._columns.items()}
        self._episodes = np.ascontiguousarray(self._episodes[:, keep])
        self._sim_times = np.ascontiguousarray(self._sim_times[:, keep])


__all__ = [
    "APPLICATION_ID",
    "DEFAULT_WEIGHTS_EVERY",
    "EVENTS_TOPIC",
    "FORMAT_VERSION",
    "PROFILE",
    "TIMELINE_FIELDS",
    "FieldSpec",
    "Recorder",
    "RecorderGroup",
    "step_topic",
    "vector_topic",
]
