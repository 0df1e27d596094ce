"""The recorder: named step streams, named vectors and events, written to MCAP and Rerun.

The training thread only copies values into preallocated numpy blocks. Full blocks (or whatever
accumulated in the last second) go to one writer thread per file (a sink, see
:mod:`telemetry.sinks` and :mod:`telemetry.rerun_sink`) through a bounded queue; when a queue is
full the producer waits, so nothing is ever dropped. A writer's failure is raised in the producer
as :class:`RecorderError` at the next call. Every batch ends with a flush, so a SIGKILL loses at
most about ``flush_interval`` seconds. Closing (also on Ctrl-C, via the context manager) finishes
both files with their index and footer.

telemetry knows nothing of RL algorithms: it records fields and vectors by name.
"""

from __future__ import annotations

import queue
import time
import uuid
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from telemetry.errors import RecorderError
from telemetry.files import refuse_existing
from telemetry.format import APPLICATION_ID, CONFIG_ATTACHMENT, STEP_CHUNK_ROWS, VECTOR_CHUNK_BYTES
from telemetry.layout import RunViews, check_views
from telemetry.provenance import run_metadata
from telemetry.rerun_sink import RerunSink
from telemetry.sinks import Batch, McapSink, RunSpec, Sink, StepBlock, VectorBlock
from telemetry.wire import FieldSpec, StepCodec

#: Default stride of vector records. A paper run (100 episodes × 5000 steps) then keeps 1,000 strided
#: records + 100 episode-end records of ~15k float32 (actor, critic, target critic) ≈ 65 MB.
DEFAULT_WEIGHTS_EVERY = 500
#: Vectors are handed to the writers at the latest once this many bytes of them have accumulated.
HANDOFF_VECTOR_BYTES = 16 * 2**20
#: Vectors in a stream's first block; each full block doubles the next, up to one vector chunk.
FIRST_VECTOR_BLOCK = 16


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
        path: the MCAP file to create (its folder too). An existing file is refused with
            :class:`RecordingExistsError` unless ``overwrite``.
        rrd_path: the Rerun recording to create beside it, or None for MCAP only. Same rule.
        run_id: the run's id (default: a new UUID); also the Rerun recording id.
        config: every hyperparameter of the run (JSON-serialisable); stored as metadata and as the
            ``config.json`` attachment.
        seed: the run's seed, stored in the metadata.
        weights_every: stride of vector records (see :meth:`wants_vector`); a positive integer,
            stored in the metadata.
        application_id: the Rerun application id of the ``.rrd`` (default ``rl-landscape``); also
            stored in the run metadata.
        extra_metadata: more ``str -> str`` entries for the run metadata record (they may replace
            the standard ones).
        overwrite: replace existing files at ``path`` / ``rrd_path`` instead of refusing them
            (the ``--force`` of the command line).
        block_rows: records per step-stream block handed to the writers, hence at most per
            step-stream chunk.
        queue_blocks: bound of each writer's queue, in hand-offs; when it is full the training
            thread waits (see :attr:`producer_wait_s`).
        flush_interval: seconds after which a partial block is handed off anyway: at most about
            this much is lost if the process is killed.
        live_url: a Rerun gRPC URL (e.g. ``rerun+http://127.0.0.1:9876/proxy``) to stream the .rrd
            data to a live viewer as well.
        views: how the .rrd presents the run (:class:`telemetry.layout.RunViews`: grouped plots,
            constant lines, series names); checked against the declared streams at :meth:`start`.
            Default: one row of plots per step stream.
        rrd_vectors: also write each raw weight vector to the ``.rrd`` (``vectors/<name>``, lossless).
            By default the ``.rrd`` holds what its views draw, each vector's L2 norm; the MCAP
            holds every vector either way.

    Attributes:
        producer_wait_s: seconds the training thread spent waiting on full writer queues.
        records_written: step records handed to the writers so far.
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
        block_rows: int = STEP_CHUNK_ROWS,
        queue_blocks: int = 8,
        flush_interval: float = 1.0,
        live_url: str | None = None,
        views: RunViews | None = None,
        rrd_vectors: bool = False,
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
        self.views = views
        self.rrd_vectors = bool(rrd_vectors)
        self.step_codecs: dict[str, StepCodec] = {}
        self.vector_dims: dict[str, int] = {}
        self.vector_layouts: dict[str, dict] = {}
        self.attachments: dict[str, tuple[str, bytes]] = {}  # name -> (media type, data)
        self._sinks: list[Sink] = []
        self._blocks: dict[str, StepBlock] = {}
        self._vector_blocks: dict[str, VectorBlock] = {}  # the block each stream is filling
        self._full_vector_blocks: list[VectorBlock] = []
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

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        """Attach a file to the MCAP (e.g. a network's program), written with the run metadata at
        :meth:`start` so that even a killed run keeps it. Names are unique; ``config.json`` is taken."""
        self._check_not_started()
        if name == CONFIG_ATTACHMENT or name in self.attachments:
            raise ValueError(f"attachment name {name!r} is taken")
        self.attachments[name] = (media_type, bytes(data))

    def _check_not_started(self) -> None:
        if self._started:
            raise RuntimeError("streams must be declared before start()")

    # --- lifecycle -----------------------------------------------------------------------------

    def _run_spec(self) -> RunSpec:
        fields = {name: codec.fields for name, codec in self.step_codecs.items()}
        metadata = run_metadata(
            run_id=self.run_id,
            seed=self.seed,
            config=self.config,
            weights_every=self.weights_every,
            application_id=self.application_id,
            step_streams=fields,
            vector_dims=self.vector_dims,
            extra=self.extra_metadata,
        )
        return RunSpec(
            run_id=self.run_id,
            seed=self.seed,
            config=self.config,
            application_id=self.application_id,
            step_codecs=dict(self.step_codecs),
            vector_dims=dict(self.vector_dims),
            vector_layouts=dict(self.vector_layouts),
            metadata=metadata,
            attachments=dict(self.attachments),
            views=self.views,
        )

    def start(self) -> Recorder:
        """Create the files, write the metadata and start the writer threads."""
        if self._started:
            return self
        if not self.step_codecs and not self.vector_dims:
            raise ValueError("declare at least one stream before start()")
        for path in (self.path, self.rrd_path):  # neither file is created if either is refused
            if path is not None:
                refuse_existing(path, self.overwrite)
        run = self._run_spec()
        if run.views is not None:
            check_views(run, run.views)  # a bad layout is refused before any file exists
        options = dict(overwrite=self.overwrite, queue_size=self.queue_blocks)
        self._sinks.append(McapSink(self.path, run, **options))
        if self.rrd_path is not None:
            try:
                sink = RerunSink(
                    self.rrd_path, run, live_url=self.live_url, vectors=self.rrd_vectors, **options
                )
                self._sinks.append(sink)
            except BaseException:
                self._sinks[0].finish()
                raise
        for sink in self._sinks:
            sink.thread.start()
        self._blocks = {name: StepBlock(codec, self.block_rows) for name, codec in self.step_codecs.items()}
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
    vector_chunk_bytes = VECTOR_CHUNK_BYTES

    def record_vector(self, name: str, step: int, episode: int, sim_time: float, values: Any) -> None:
        """Record one vector (copied now, so the caller may keep mutating its buffer)."""
        dim = self.vector_dims[name]
        source = np.asarray(values)
        if source.size != dim:
            raise ValueError(f"vector {name!r} has {dim} values, got {source.size}")
        block = self._vector_blocks.get(name)
        if block is None:
            capacity = self._vector_capacity.get(name, FIRST_VECTOR_BLOCK)
            block = self._vector_blocks[name] = VectorBlock(name, dim, capacity)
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
        if self._vector_bytes >= HANDOFF_VECTOR_BYTES:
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

    def _take_batch(self) -> Batch:
        """Everything recorded since the last hand-off; the producer starts on fresh blocks."""
        for block in self._blocks.values():  # the wall_time timeline, from the log times in one go
            np.divide(block.log_time[: block.count], 1e9, out=block.columns["wall_time"][: block.count])
        vectors = self._full_vector_blocks + [b for b in self._vector_blocks.values() if b.count]
        batch = Batch(self._blocks, vectors, self._events)
        self.records_written += sum(b.count for b in self._blocks.values())
        self._blocks = {name: StepBlock(codec, self.block_rows) for name, codec in self.step_codecs.items()}
        self._vector_blocks, self._full_vector_blocks = {}, []
        self._vector_bytes, self._events = 0, []
        return batch

    def _handoff(self) -> None:
        self.check()
        batch = self._take_batch()
        self._last_handoff_ns = self._now_ns()
        for sink in self._sinks:
            self._put(sink, batch)

    def _put(self, sink: Sink, item: Any) -> None:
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


__all__ = ["DEFAULT_WEIGHTS_EVERY", "FIRST_VECTOR_BLOCK", "HANDOFF_VECTOR_BYTES", "Recorder"]
