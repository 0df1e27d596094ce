"""Reading recordings back: metadata, step streams, vectors and events.

A recording is read from its top-level records (see :mod:`telemetry.scan`), not from its summary,
so a file whose writer was killed - no summary, no footer - reads the same way: every complete
chunk whose CRC checks is used, and one warning says what was lost. Chunks are decompressed only
when a stream inside them is read, and step streams are stored in chunks apart from vectors, so
reading scalars never pays for weights.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from telemetry import metadata
from telemetry.errors import (
    CorruptRecordingError,
    ForeignRecordingError,
    StreamNotFoundError,
    TruncatedRecordingError,
    UnsupportedVersionError,
)
from telemetry.format import (
    EVENTS_TOPIC,
    FORMAT_VERSION,
    PROFILE,
    RUN_METADATA,
    layout_metadata,
    step_topic,
    vector_topic,
)
from telemetry.scan import (
    MESSAGE_HEAD,
    RECORD_HEAD,
    ChunkRef,
    check_file,
    iter_messages,
    message_runs,
    read_chunk,
    single_run,
    visit_chunks,
    walk,
)
from telemetry.wire import FieldSpec, StepCodec, decode_event, decode_vector_head, vector_payload_offset

#: A file with another profile and no run metadata is called foreign (not ours) once this many bytes
#: of it are readable: a shorter one is an rl-landscape file cut inside its header.
FOREIGN_AFTER_BYTES = 4096
_EVENT_KEYS = ("step", "episode", "sim_time", "wall_time", "kind", "message")  # decode_event's order
#: A batch size no stream reaches: :meth:`Recording.vectors` takes the whole stream as one batch.
_ONE_BATCH = 2**62
#: How many row selections :meth:`Recording.take` keeps (each a few thousand rows).
_TAKE_CACHE = 16


class RecordingWarning(UserWarning):
    """A recording was readable only in part (e.g. its writer was killed)."""


class Recording:
    """A recording opened for reading; see :func:`open_recording`.

    Lookups of a stream, topic or attachment the recording does not hold raise
    :class:`StreamNotFoundError`, which names the ones it does hold.

    Attributes:
        path: the MCAP file.
        run_id, seed, config, format_version: from the run metadata.
        metadata: the run metadata record, JSON fields decoded.
        layouts: per vector stream, the layout recorded with it (names, shapes, order...).
        step_streams: per step stream, its fields (:class:`FieldSpec`).
        vector_streams: per vector stream, its dimension.
        salvaged: True if the file had no footer and only its complete chunks were read.
        bad_chunks: chunks left out because they fail their CRC (salvaged files only; 0 otherwise,
            where a damaged chunk raises :class:`CorruptRecordingError` when it is read).
        lost_bytes: trailing bytes that could not be read (0 for a complete file).
    """

    def __init__(self, path: str | Path, *, salvage: bool = True, verified: dict | None = None) -> None:
        self.path = Path(path)
        self._verified = verified
        check_file(self.path)
        self._file = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        try:
            self._open(salvage)
        except BaseException:
            self._file.close()
            raise

    def _open(self, salvage: bool) -> None:
        size = self.path.stat().st_size
        layout = self._layout = walk(self._file, self.path)
        run = layout.metadata.get(RUN_METADATA)
        if run is None:
            if layout.profile != PROFILE and (layout.complete or layout.end_of_data > FOREIGN_AFTER_BYTES):
                raise ForeignRecordingError(
                    self.path,
                    f"is an MCAP file but not an rl-landscape recording (profile {layout.profile!r})",
                )
            raise CorruptRecordingError(self.path, "truncated before its run metadata: nothing to read")
        try:
            version = int(run.get("format_version", "0"))
        except ValueError:
            version = -1
        if version > FORMAT_VERSION:
            raise UnsupportedVersionError(
                self.path,
                f"format version {version} is newer than this package reads ({FORMAT_VERSION}); upgrade",
            )
        if version < 1:
            raise CorruptRecordingError(self.path, f"bad format version {run.get('format_version')!r}")
        self.salvaged = not layout.complete
        self.lost_bytes = size - layout.end_of_data
        self.bad_chunks = 0
        if self.salvaged:
            if not salvage:
                raise TruncatedRecordingError(
                    self.path, "has no footer (its writer did not finish); pass salvage=True"
                )
            self._salvage_chunks()
        try:
            self._read_run_metadata(run, layout)
        except KeyError as exc:
            raise CorruptRecordingError(self.path, f"run metadata is malformed (no {exc})") from None
        except ValueError as exc:  # metadata.MetadataError, and FieldSpec's own checks
            raise CorruptRecordingError(self.path, f"run metadata is malformed ({exc})") from None
        self.format_version = version
        self._codecs = {name: StepCodec(name, specs) for name, specs in self.step_streams.items()}
        self._topic_ids = {channel.topic: cid for cid, channel in layout.channels.items()}
        self._cache: dict[Any, Any] = {}
        self._takes: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {}

    def _read_run_metadata(self, run: dict[str, str], layout) -> None:
        """The run record and the layouts, parsed within :mod:`telemetry.metadata`'s limits and
        checked for type and range before anything reads them."""
        self.metadata: dict[str, Any] = dict(run)
        for key in ("config", "versions", "step_streams", "vector_streams"):
            self.metadata[key] = metadata.parse_json(run[key], key)
        self.run_id: str = metadata.name(run["run_id"], "run_id")
        self.seed = (
            metadata.count(run["seed"], "seed", low=-(2**63), high=2**64 - 1) if run.get("seed") else None
        )
        self.config: dict[str, Any] = metadata.config(self.metadata["config"])
        metadata.mapping(self.metadata["versions"], "versions")
        self.step_streams = {
            name: [FieldSpec(f["name"], tuple(f.get("shape", [])), f.get("dtype", "float64")) for f in specs]
            for name, specs in metadata.step_streams(self.metadata["step_streams"]).items()
        }
        self.vector_streams: dict[str, int] = metadata.vector_streams(self.metadata["vector_streams"])
        self.layouts = {}
        for name, dim in self.vector_streams.items():
            entry = layout.metadata.get(layout_metadata(name))
            if entry is None:
                self.layouts[name] = {"dim": dim}
                continue
            what = f"layout of {name!r}"
            self.layouts[name] = metadata.layout(metadata.parse_json(entry["layout"], what), name, dim)

    def _salvage_chunks(self) -> None:
        """Keep only complete, CRC-valid chunks of a file without footer; warn once."""
        memo = self._verified if self._verified is not None else {}

        def key(chunk: ChunkRef) -> tuple[int, ...]:
            return (chunk.offset, chunk.length, chunk.start_time, chunk.end_time, chunk.uncompressed_size,
                    chunk.crc)  # fmt: skip

        def keep(chunk: ChunkRef, data: bytes) -> None:
            # Without a summary, schemas and channels may be found only inside the chunks.
            declared = len(self._layout.schemas) + len(self._layout.channels)
            runs = message_runs(data, self._layout)
            seen = {run.channel_id for run in runs}
            if chunk.channels is None:
                chunk.channels = seen
            for cid in list(chunk.counts):  # the index's counts, held to the records themselves
                if chunk.counts[cid] != sum(run.count for run in runs if run.channel_id == cid):
                    del chunk.counts[cid]
            declares = len(self._layout.schemas) + len(self._layout.channels) > declared
            memo[key(chunk)] = (chunk.channels, dict(chunk.counts), declares)  # known whole from now on

        fresh = []
        for chunk in self._layout.chunks:
            known = memo.get(key(chunk))
            if known is None:
                fresh.append(chunk)
                continue
            chunk.channels, chunk.counts = known[0], dict(known[1])
            if known[2]:  # schemas or channels declared inside it: read them again
                visit_chunks(self._file, [chunk], self.path, lambda c, d: message_runs(d, self._layout))
        self.bad_chunks = visit_chunks(self._file, fresh, self.path, keep)
        good = self._layout.chunks = [c for c in self._layout.chunks if key(c) in memo]
        bad = self.bad_chunks
        warnings.warn(
            f"{self.path}: no footer (the writer did not finish); salvaged {len(good)} complete chunks"
            + (f", skipped {bad} that fail their CRC" if bad else "")
            + f", {self.lost_bytes} trailing bytes unreadable",
            RecordingWarning,
            stacklevel=3,
        )

    # --- context manager ---------------------------------------------------------------------

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # --- low level ----------------------------------------------------------------------------

    def _channel_id(self, topic: str) -> int:
        try:
            return self._topic_ids[topic]
        except KeyError:
            raise StreamNotFoundError(self.path, "topic", topic, self._topic_ids) from None

    def _iter_payloads(self, topic: str):
        if topic not in self._topic_ids and self.salvaged:
            return  # declared in the metadata, but no complete chunk of it survived
        cid = self._channel_id(topic)
        for chunk in self._layout.chunks:
            if chunk.channels is not None and cid not in chunk.channels:
                continue
            data = read_chunk(self._file, chunk, self.path)
            for _, log_time, payload in iter_messages(data, {cid}):
                yield log_time, payload

    @property
    def topics(self) -> dict[str, dict[str, Any]]:
        """Topic -> schema name, encoding and channel metadata."""
        out = {}
        for channel in self._layout.channels.values():
            schema = self._layout.schemas.get(channel.schema_id)
            out[channel.topic] = {
                "schema": schema.name if schema is not None else "",
                "encoding": channel.message_encoding,
                "metadata": channel.metadata,
            }
        return out

    def message_counts(self) -> dict[str, int]:
        """Messages per topic: from the chunks' message indexes, or where they are lost (a salvaged
        file) from every chunk's records."""
        indexed = {topic: self._indexed_count(topic) for topic in self._topic_ids}
        if all(count is not None for count in indexed.values()):
            return indexed
        counts = dict.fromkeys(self._topic_ids, 0)
        names = {cid: topic for topic, cid in self._topic_ids.items()}
        every = set(names)
        for chunk in self._layout.chunks:
            for cid, _, _ in iter_messages(read_chunk(self._file, chunk, self.path), every):
                counts[names[cid]] += 1
        return counts

    def verify(self) -> int:
        """Decompress and CRC-check every chunk; returns how many there are."""
        for chunk in self._layout.chunks:
            read_chunk(self._file, chunk, self.path)
        return len(self._layout.chunks)

    @property
    def attachment_names(self) -> list[str]:
        """The names of the file's attachments, in file order (``config.json``, programs, ...)."""
        return [a.name for a in self._layout.attachments]

    def attachment(self, name: str) -> bytes:
        """The data of the attachment called ``name`` (e.g. ``config.json``)."""
        for attachment in self._layout.attachments:
            if attachment.name == name:
                return attachment.data
        held = [a.name for a in self._layout.attachments]
        raise StreamNotFoundError(self.path, "attachment", name, held)

    # --- step streams ---------------------------------------------------------------------------

    def _codec(self, stream: str) -> StepCodec:
        if stream not in self._codecs:
            raise StreamNotFoundError(self.path, "step stream", stream, self._codecs)
        return self._codecs[stream]

    def _decoded_chunks(self, stream: str, wanted=None) -> Iterator[tuple[int, np.ndarray]]:
        """The records of a step stream, one chunk at a time, with the index of the chunk's first
        record: a structured array over that chunk's decompressed bytes (one ``frombuffer`` where the
        chunk is our writer's single run of records), its tags checked. Only one chunk is held at a
        time. ``wanted(first, count)``: whether a chunk whose message index states its ``count`` of
        records from ``first`` is needed; one that is not is skipped without being decompressed (a
        decompressed one must hold the count its index states)."""
        codec = self._codec(stream)
        topic = step_topic(stream)
        if topic not in self._topic_ids and self.salvaged:
            return
        cid = self._channel_id(topic)
        record_bytes = RECORD_HEAD.size + MESSAGE_HEAD.size + codec.dtype.itemsize
        first = 0
        for chunk in self._layout.chunks:
            if chunk.channels is not None and cid not in chunk.channels:
                continue
            stated = chunk.counts.get(cid)
            # skipped unread only where the chunk's stated size is exactly that many of our records
            sized = stated is not None and chunk.uncompressed_size == stated * record_bytes
            if wanted is not None and sized and not wanted(first, stated):
                first += stated
                continue
            data = read_chunk(self._file, chunk, self.path)
            run = single_run(data, cid, codec.dtype)
            try:
                if run is not None:
                    payload = run
                    codec.check_tags(payload)
                else:  # several channels or record sizes in one chunk: message by message
                    parts = [bytes(p) for _, _, p in iter_messages(data, {cid})]
                    payload = codec.decode(b"".join(parts), len(parts))
            except ValueError as exc:
                raise CorruptRecordingError(self.path, str(exc)) from None
            if stated is not None and len(payload) != stated:
                raise CorruptRecordingError(
                    self.path, f"a chunk of {stream!r} holds {len(payload)} records, its index says {stated}"
                )
            if len(payload):  # a chunk of other channels, where the indexes do not say whose it is
                yield first, payload
                first += len(payload)

    def _columns(self, stream: str, records: np.ndarray, fields: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Copies of ``fields`` of decoded ``records`` as :meth:`scalars` gives them."""
        dtypes = {spec.name: spec.dtype for spec in self._codec(stream).fields}
        out = {}
        for name in fields:
            values = records[name]
            if name in ("step", "episode"):
                out[name] = values.astype(np.int64)
            elif dtypes.get(name) == "bool":
                out[name] = values.astype(bool)
            else:
                out[name] = np.array(values)
        return out

    def step_fields(self, stream: str) -> tuple[str, ...]:
        """The columns of a step stream: the four timelines, then its fields."""
        return (
            "step",
            "episode",
            "sim_time",
            "wall_time",
            *(spec.name for spec in self._codec(stream).fields),
        )

    def _fields(self, stream: str, fields) -> tuple[str, ...]:
        known = self.step_fields(stream)
        if fields is None:
            return known
        fields = tuple(fields)
        for name in fields:
            if name not in known:
                raise StreamNotFoundError(self.path, f"field of step stream {stream!r}", name, known)
        return fields

    def iter_scalars(self, stream: str, fields=None) -> Iterator[dict[str, np.ndarray]]:
        """A step stream chunk by chunk: for each chunk, ``fields`` (default all, see :meth:`scalars`)
        of its records as arrays. Memory: one chunk (at most a few MB) besides what is kept."""
        fields = self._fields(stream, fields)
        for _, records in self._decoded_chunks(stream):
            yield self._columns(stream, records, fields)

    def scalars(self, stream: str, fields=None) -> dict[str, np.ndarray]:
        """All records of a step stream as arrays: ``step``, ``episode``, ``sim_time``, ``wall_time``
        and every field (shape (N,) or (N, n)), or only ``fields``. Bit-exact. The whole stream is
        held: for long runs read only the fields needed, or use :meth:`iter_scalars` / :meth:`take`."""
        fields = self._fields(stream, fields)
        return self._stacked(stream, list(self.iter_scalars(stream, fields)), fields)

    def _stacked(self, stream: str, parts: list[dict[str, np.ndarray]], fields) -> dict[str, np.ndarray]:
        """The columns of ``parts`` (of :meth:`_columns`) end to end; empty columns of the right
        dtypes and shapes for no parts."""
        empty = self._columns(stream, np.zeros(0, self._codec(stream).dtype), fields)
        return {name: np.concatenate([empty[name], *(p[name] for p in parts)]) for name in fields}

    def _indexed_count(self, topic: str) -> int | None:
        """Messages on ``topic`` as the chunks' message indexes say (None where one is lost: in a
        salvaged file, the kept chunks are whole, and each states its count in the index after it
        unless the file ends first)."""
        cid = self._topic_ids.get(topic)
        if cid is None:
            return 0
        chunks = [c for c in self._layout.chunks if c.channels is None or cid in c.channels]
        if not all(cid in c.counts for c in chunks):
            return None
        return sum(c.counts[cid] for c in chunks)

    def vector_count(self, name: str) -> int | None:
        """Records of a vector stream as the file's indexes say, without reading them (None: a
        salvaged file, whose readers keep their memory budget while reading instead)."""
        self._vector_dim(name)
        return None if self.salvaged else self._indexed_count(vector_topic(name))

    def num_records(self, stream: str) -> int:
        """Records in a step stream: from the chunks' message indexes where they are complete (a count
        beyond the records makes :meth:`take` refuse the file), else counted in one pass."""
        key = ("count", stream)
        if key not in self._cache:
            self._codec(stream)
            count = self._indexed_count(step_topic(stream))
            self._cache[key] = (
                sum(len(r) for _, r in self._decoded_chunks(stream)) if count is None else count
            )
        return self._cache[key]

    def take(self, stream: str, rows) -> dict[str, np.ndarray]:
        """Every column of the step stream's records at ``rows`` (sorted indices from 0), in one
        streaming pass. What was taken is kept (a few selections of a few thousand rows): rows that
        an earlier selection holds are read from it, so that taking the union of what an analysis
        will need first makes every later selection free."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or (len(rows) and (rows[0] < 0 or np.any(np.diff(rows) < 0))):
            raise ValueError("rows must be sorted indices from 0")
        kept = self._takes.setdefault(stream, [])
        for held, columns in kept:
            at = np.searchsorted(held, rows)
            if np.all(at < len(held)) and np.array_equal(held[at], rows):
                return {name: values[at] for name, values in columns.items()}
        fields = self.step_fields(stream)
        picked, offset = [], 0

        def wanted(first: int, count: int) -> bool:  # a chunk holding none of the rows is not read
            lo, hi = np.searchsorted(rows, [first, first + count])
            return bool(hi > lo)

        for offset, records in self._decoded_chunks(stream, wanted):
            lo, hi = np.searchsorted(rows, [offset, offset + len(records)])
            if hi > lo:
                picked.append(self._columns(stream, records[rows[lo:hi] - offset], fields))
            offset += len(records)
            if hi == len(rows):
                break
        if len(rows) and rows[-1] >= offset:
            raise CorruptRecordingError(
                self.path,
                f"step stream {stream!r} holds {self.num_records(stream)} records, row {rows[-1]} was asked",
            )
        columns = self._stacked(stream, picked, fields)
        kept.append((rows.copy(), columns))
        del kept[:-_TAKE_CACHE]
        return {name: values.copy() for name, values in columns.items()}

    def events(self) -> list[dict[str, Any]]:
        """Recorded events (e.g. ``diverged``), in order: dicts of ``step``, ``episode``,
        ``sim_time``, ``wall_time``, ``kind`` and ``message``."""
        payloads = self._iter_payloads(EVENTS_TOPIC)
        return [dict(zip(_EVENT_KEYS, decode_event(bytes(payload)), strict=True)) for _, payload in payloads]

    # --- vectors ------------------------------------------------------------------------------

    def _vector_dim(self, name: str) -> int:
        try:
            return self.vector_streams[name]
        except KeyError:
            raise StreamNotFoundError(self.path, "vector stream", name, self.vector_streams) from None

    def iter_vectors(
        self,
        name: str,
        *,
        batch_size: int = 256,
        steps: tuple[int, int] | None = None,
        episodes: tuple[int, int] | None = None,
        stride: int = 1,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(steps, matrix)`` batches of a vector stream, at most ``batch_size`` rows each,
        without holding the whole stream in memory. ``steps``/``episodes`` are inclusive ranges;
        ``stride`` keeps every k-th of the records that pass them."""
        dim = self._vector_dim(name)
        if stride < 1 or batch_size < 1:
            raise ValueError("stride and batch_size must be positive")
        offset = vector_payload_offset(dim)
        expected = offset + 4 * dim
        kept, rows, row_steps = 0, [], []
        for _, payload in self._iter_payloads(vector_topic(name)):
            if len(payload) != expected:
                raise CorruptRecordingError(self.path, f"vector {name!r}: record of {len(payload)} bytes")
            step, episode, _, _ = decode_vector_head(payload)
            if steps is not None and not steps[0] <= step <= steps[1]:
                continue
            if episodes is not None and not episodes[0] <= episode <= episodes[1]:
                continue
            kept += 1
            if (kept - 1) % stride:
                continue
            rows.append(np.frombuffer(payload, dtype=np.float32, count=dim, offset=offset))
            row_steps.append(step)
            if len(rows) == batch_size:
                yield np.array(row_steps, dtype=np.int64), np.stack(rows)  # stack copies out of the chunk
                rows, row_steps = [], []
        if rows:
            yield np.array(row_steps, dtype=np.int64), np.stack(rows)

    def vectors(
        self,
        name: str,
        *,
        steps: tuple[int, int] | None = None,
        episodes: tuple[int, int] | None = None,
        stride: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """A vector stream as ``(steps, matrix)``: int64 steps (N,), float32 matrix (N, D), bit-exact."""
        only = self.iter_vectors(name, batch_size=_ONE_BATCH, steps=steps, episodes=episodes, stride=stride)
        for batch in only:
            return batch  # a single batch: one copy out of the chunks
        return np.zeros(0, np.int64), np.zeros((0, self.vector_streams[name]), np.float32)

    def vector_timelines(self, name: str) -> dict[str, np.ndarray]:
        """``step``, ``episode``, ``sim_time``, ``wall_time`` of every record of a vector stream."""
        dim = self._vector_dim(name)
        expected = vector_payload_offset(dim) + 4 * dim
        heads = []
        for _, payload in self._iter_payloads(vector_topic(name)):
            if len(payload) != expected:
                raise CorruptRecordingError(self.path, f"vector {name!r}: record of {len(payload)} bytes")
            heads.append(decode_vector_head(payload))
        cols = np.array(heads, dtype=np.float64).reshape(-1, 4)
        return {
            "step": cols[:, 0].astype(np.int64),
            "episode": cols[:, 1].astype(np.int64),
            "sim_time": cols[:, 2],
            "wall_time": cols[:, 3],
        }


def open_recording(path: str | Path, *, salvage: bool = True, verified: dict | None = None) -> Recording:
    """Open an rl-landscape MCAP recording.

    Raises a :class:`RecordingError` subclass naming the file and the problem for anything that is not
    a readable recording. A file without footer (writer killed, or still being written) is read from
    its complete chunks with one :class:`RecordingWarning`, unless ``salvage=False``. ``verified``: a
    dict kept between opens of a file that grows (a watcher's): the chunks found whole there are not
    decompressed again to be checked (a chunk is known by its place, size and times).
    """
    return Recording(path, salvage=salvage, verified=verified)


__all__ = ["FOREIGN_AFTER_BYTES", "Recording", "RecordingWarning", "open_recording"]
