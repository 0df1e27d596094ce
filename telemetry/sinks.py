"""Writer threads ("sinks") and what the recorder hands them; the MCAP sink.

A sink is given everything it needs up front - the path, a :class:`RunSpec` describing the run
(ids, config, declared streams, the run metadata record) - and then one :class:`Batch` per hand-off
through its bounded queue. It never sees the :class:`~telemetry.recorder.Recorder` and never calls
back into it; a failure is kept in :attr:`Sink.error` for the producer to raise.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry.files import open_new
from telemetry.format import (
    CONFIG_ATTACHMENT,
    CONFIG_MEDIA_TYPE,
    EVENTS_TOPIC,
    PROFILE,
    RUN_METADATA,
    chunk_compressed,
    layout_metadata,
    sequence,
    step_topic,
    vector_topic,
)
from telemetry.layout import RunViews
from telemetry.mcap_writer import ChunkedMcapWriter, message_dtype
from telemetry.provenance import package_versions
from telemetry.wire import (
    EVENT_MESSAGE,
    EVENT_SCHEMA,
    VECTOR_MESSAGE,
    VECTOR_SCHEMA,
    StepCodec,
    encode_event,
    fill_vector_records,
    vector_record_dtype,
)


@dataclass(frozen=True)
class RunSpec:
    """What a sink is told about the run before its first batch (fixed once the recorder starts).

    Attributes:
        run_id: the run's id (also the Rerun recording id).
        seed: the run's seed, or None.
        config: every hyperparameter of the run (JSON-serialisable).
        application_id: the Rerun application id.
        step_codecs: per step stream, in declaration order, its codec (fields, schema, encoder).
        vector_dims: per vector stream, in declaration order, its number of float32 values.
        vector_layouts: per vector stream, what the flat vector holds.
        metadata: the ``rl_landscape.run`` metadata record (see :func:`telemetry.provenance.run_metadata`).
        attachments: files for the MCAP, name -> (media type, data).
        views: how the ``.rrd`` presents the run (:class:`telemetry.layout.RunViews`), or None for
            the generic default.
    """

    run_id: str
    seed: int | None
    config: Mapping[str, Any]
    application_id: str
    step_codecs: Mapping[str, StepCodec]
    vector_dims: Mapping[str, int]
    vector_layouts: Mapping[str, Mapping[str, Any]]
    metadata: Mapping[str, str]
    attachments: Mapping[str, tuple[str, bytes]] = field(default_factory=dict)  # name -> (media type, data)
    views: RunViews | None = None


@dataclass
class StepBlock:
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


class VectorBlock:
    """Up to ``capacity`` vectors of one stream, copied straight into the MCAP message records of
    one chunk (the values' only copy on the training thread); the MCAP sink fills in the headers."""

    def __init__(self, name: str, dim: int, capacity: int) -> None:
        self.name, self.capacity, self.count = name, capacity, 0
        self.records = np.empty(capacity, message_dtype(vector_record_dtype(dim)))
        self.values = self.records["data"]["values"]  # (capacity, dim) view into the records
        self.steps = np.empty(capacity, np.uint64)
        self.episodes = np.empty(capacity, np.uint32)
        self.sim_times = np.empty(capacity, np.float64)
        self.log_ns = np.empty(capacity, np.int64)


#: One event as the recorder keeps it: step, episode, sim_time, log time (ns), kind, message.
Event = tuple[int, int, float, int, str, str]


@dataclass
class Batch:
    """What one hand-off carries to the sinks. Arrays are never touched again by the producer."""

    steps: dict[str, StepBlock]
    vectors: list[VectorBlock]
    events: list[Event]


class Sink:
    """A writer thread fed by a bounded queue of :class:`Batch` es (``None`` stops it).

    Subclasses write one batch in :meth:`write` and finish their file in :meth:`finish`, which runs
    once the queue is stopped, also after a failure. The first exception is kept in :attr:`error`;
    the thread then keeps draining the queue so that the producer never blocks on a dead writer.
    """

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

    def write(self, batch: Batch) -> None:
        raise NotImplementedError

    def finish(self) -> None:
        raise NotImplementedError


class McapSink(Sink):
    """Writes the MCAP archive: header, schemas, channels, metadata and the config attachment at
    once (flushed, so a killed run keeps them), then one chunk per stream and batch."""

    name = "mcap"

    def __init__(self, path: Path, run: RunSpec, *, overwrite: bool, queue_size: int) -> None:
        super().__init__(path, queue_size)
        self.file = open_new(path, overwrite)
        self.writer = ChunkedMcapWriter(
            self.file, profile=PROFILE, library=f"rl-landscape {package_versions().get('rl-landscape', '')}"
        )
        self.channels: dict[str, int] = {}
        for stream, codec in run.step_codecs.items():
            sid = self.writer.register_schema(codec.message_name, "protobuf", codec.schema)
            self.channels[step_topic(stream)] = self.writer.register_channel(
                step_topic(stream), "protobuf", sid, {"kind": "steps", "stream": stream}
            )
        vector_sid = self.writer.register_schema(VECTOR_MESSAGE, "protobuf", VECTOR_SCHEMA)
        for name, dim in run.vector_dims.items():
            self.channels[vector_topic(name)] = self.writer.register_channel(
                vector_topic(name), "protobuf", vector_sid, {"kind": "vector", "name": name, "dim": str(dim)}
            )
        event_sid = self.writer.register_schema(EVENT_MESSAGE, "protobuf", EVENT_SCHEMA)
        self.channels[EVENTS_TOPIC] = self.writer.register_channel(
            EVENTS_TOPIC, "protobuf", event_sid, {"kind": "events"}
        )
        self.writer.add_metadata(RUN_METADATA, dict(run.metadata))
        for name, layout in run.vector_layouts.items():
            self.writer.add_metadata(layout_metadata(name), {"name": name, "layout": json.dumps(layout)})
        now = time.time_ns()
        config = json.dumps(run.config, indent=2, sort_keys=True, default=str).encode()
        self.writer.add_attachment(now, now, CONFIG_ATTACHMENT, CONFIG_MEDIA_TYPE, config)
        for name, (media_type, data) in run.attachments.items():
            self.writer.add_attachment(now, now, name, media_type, data)
        self.writer.flush()  # header, schemas and metadata reach the disk first: a killed run keeps them

    def _add_chunk(self, topic: str, log_times: np.ndarray, steps: np.ndarray, payloads: np.ndarray) -> None:
        self.writer.add_chunk(
            self.channels[topic], log_times, sequence(steps), payloads, compress=chunk_compressed(topic)
        )

    def write(self, batch: Batch) -> None:
        # One chunk per stream and batch: a chunk never mixes small streams with bulky vectors, so
        # readers of scalars skip the vector chunks entirely instead of decompressing them.
        for stream, block in batch.steps.items():
            n = block.count
            if n:
                records = block.codec.encode(block.columns, n)
                self._add_chunk(step_topic(stream), block.log_time[:n], block.columns["step"][:n], records)
        for step, episode, sim_time, log_ns, kind, message in batch.events:
            data = encode_event(step, episode, sim_time, log_ns / 1e9, kind, message)
            payload = np.frombuffer(data, dtype=f"V{len(data)}")
            self._add_chunk(EVENTS_TOPIC, np.array([log_ns]), np.array([step]), payload)
        for block in batch.vectors:
            n = block.count
            records = block.records[:n]
            steps = block.steps[:n]
            fill_vector_records(
                records["data"], steps, block.episodes[:n], block.sim_times[:n], block.log_ns[:n] / 1e9
            )
            records["log_time"] = block.log_ns[:n]
            records["sequence"] = sequence(steps)
            topic = vector_topic(block.name)  # stored uncompressed (each chunk names its compression)
            self.writer.add_message_records(self.channels[topic], records, compress=chunk_compressed(topic))
        self.writer.flush()

    def finish(self) -> None:
        try:
            self.writer.finish()
        finally:
            self.file.close()


__all__ = ["Batch", "Event", "McapSink", "RunSpec", "Sink", "StepBlock", "VectorBlock"]
