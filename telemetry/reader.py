"""Reading recordings back: metadata, step streams, vectors and events, plus salvage and recovery.

The reader walks the MCAP file's top-level records itself (header, schemas, channels, metadata,
chunks and their message indexes) instead of relying on the summary, so a file whose writer was
killed - no summary, no footer - reads the same way: every complete chunk whose CRC checks is used,
and one warning says what was lost. Chunks are decompressed only when a stream inside them is read,
and step streams are stored in chunks apart from vectors, so reading scalars never pays for weights.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import warnings
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry.errors import (
    CorruptRecordingError,
    ForeignRecordingError,
    NotARecordingError,
    RecordingError,
    RecordingExistsError,
    RecordingNotFoundError,
    TruncatedRecordingError,
    UnsupportedVersionError,
)
from telemetry.recorder import EVENTS_TOPIC, FORMAT_VERSION, PROFILE, step_topic, vector_topic
from telemetry.wire import FieldSpec, StepCodec, decode_event, decode_vector_head, vector_payload_offset

MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 7, 9, 12, 15
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class RecordingWarning(UserWarning):
    """A recording was readable only in part (e.g. its writer was killed)."""


def _read_string(buf: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n].decode("utf-8"), pos + 4 + n


def _read_bytes4(buf: bytes, pos: int) -> tuple[bytes, int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    return buf[pos + 4 : pos + 4 + n], pos + 4 + n


def _read_map(buf: bytes, pos: int) -> tuple[dict[str, str], int]:
    (n,) = struct.unpack_from("<I", buf, pos)
    end, pos, out = pos + 4 + n, pos + 4, {}
    while pos < end:
        key, pos = _read_string(buf, pos)
        value, pos = _read_string(buf, pos)
        out[key] = value
    return out, pos


@dataclass
class _Chunk:
    offset: int  # of the chunk record's opcode
    length: int  # of the record body
    start_time: int
    end_time: int
    channels: set[int] | None = None  # from the message indexes that follow; None if they were lost


@dataclass
class _Layout:
    """What a walk over the top-level records found."""

    profile: str = ""
    schemas: dict[int, tuple[str, str, bytes]] = field(default_factory=dict)  # id -> name, encoding, data
    channels: dict[int, tuple[str, int, str, dict[str, str]]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[tuple[str, str, bytes]] = field(default_factory=list)
    chunks: list[_Chunk] = field(default_factory=list)
    complete: bool = False  # a footer was reached
    end_of_data: int = 0  # byte offset where the readable part ends


def _parse_schema(body: bytes, layout: _Layout) -> None:
    (sid,) = struct.unpack_from("<H", body, 0)
    name, pos = _read_string(body, 2)
    encoding, pos = _read_string(body, pos)
    data, _ = _read_bytes4(body, pos)
    layout.schemas[sid] = (name, encoding, data)


def _parse_channel(body: bytes, layout: _Layout) -> None:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, pos = _read_string(body, 4)
    encoding, pos = _read_string(body, pos)
    meta, _ = _read_map(body, pos)
    layout.channels[cid] = (topic, sid, encoding, meta)


def _walk(f, size: int) -> _Layout:
    """Walk the top-level records, stopping cleanly where the file is cut short."""
    layout = _Layout()
    f.seek(len(MAGIC))
    pos = len(MAGIC)
    last_chunk: _Chunk | None = None
    while pos + 9 <= size:
        head = f.read(9)
        opcode, length = head[0], _U64.unpack_from(head, 1)[0]
        body_start = pos + 9
        if body_start + length > size:
            break  # truncated record: the readable part ends here
        if opcode == _OP_CHUNK:
            fields = f.read(28)
            start, end = struct.unpack_from("<QQ", fields, 0)
            last_chunk = _Chunk(pos, length, start, end)
            layout.chunks.append(last_chunk)
            f.seek(body_start + length)
        elif opcode == _OP_MESSAGE_INDEX:
            body = f.read(length)
            if last_chunk is not None:
                last_chunk.channels = (last_chunk.channels or set()) | {struct.unpack_from("<H", body)[0]}
        elif opcode in (_OP_HEADER, _OP_SCHEMA, _OP_CHANNEL, _OP_METADATA, _OP_ATTACHMENT):
            body = f.read(length)
            if opcode == _OP_HEADER:
                layout.profile, _ = _read_string(body, 0)
            elif opcode == _OP_SCHEMA:
                _parse_schema(body, layout)
            elif opcode == _OP_CHANNEL:
                _parse_channel(body, layout)
            elif opcode == _OP_METADATA:
                name, p = _read_string(body, 0)
                layout.metadata[name], _ = _read_map(body, p)
            else:
                p = 16
                name, p = _read_string(body, p)
                media_type, p = _read_string(body, p)
                (n,) = _U64.unpack_from(body, p)
                layout.attachments.append((name, media_type, body[p + 8 : p + 8 + n]))
        elif opcode == _OP_FOOTER:
            layout.complete = True
            pos = body_start + length
            break
        else:
            if opcode == _OP_DATA_END:
                last_chunk = None
            f.seek(body_start + length)
        pos = body_start + length
    layout.end_of_data = pos
    return layout


def _chunk_records(f, chunk: _Chunk, path: Path) -> bytes:
    """Decompressed records of one chunk, CRC-checked."""
    f.seek(chunk.offset + 9)
    body = f.read(chunk.length)
    try:
        uncompressed_size, crc = struct.unpack_from("<QI", body, 16)
        compression, pos = _read_string(body, 28)
        (n,) = _U64.unpack_from(body, pos)
        data = body[pos + 8 : pos + 8 + n]
        if compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(data)
        elif compression:
            raise ValueError(f"unsupported chunk compression {compression!r}")
    except Exception as exc:
        raise CorruptRecordingError(
            path, f"chunk at byte {chunk.offset} is damaged: it cannot be decompressed ({exc})"
        ) from None
    if crc != 0 and zlib.crc32(data) != crc:
        raise CorruptRecordingError(path, f"chunk at byte {chunk.offset} is damaged: it fails its CRC check")
    return data


def _messages(data: bytes, wanted: set[int] | None, layout: _Layout | None = None):
    """Yield ``(channel_id, log_time, payload memoryview)`` of the wanted channels in a chunk
    (``wanted=None``: every channel)."""
    view = memoryview(data)
    pos, size = 0, len(data)
    while pos + 9 <= size:
        opcode = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        body = pos + 9
        if opcode == _OP_MESSAGE:
            cid, _seq, log_time, _pub = _MSG_HEAD.unpack_from(data, body)
            if wanted is None or cid in wanted:
                yield cid, log_time, view[body + 22 : body + length]
        elif layout is not None and opcode == _OP_SCHEMA:
            _parse_schema(bytes(view[body : body + length]), layout)
        elif layout is not None and opcode == _OP_CHANNEL:
            _parse_channel(bytes(view[body : body + length]), layout)
        pos = body + length


def _check_path(path: Path) -> None:
    if not path.exists():
        raise RecordingNotFoundError(path, "no such file")
    if path.is_dir():
        raise RecordingNotFoundError(path, "is a directory, not a recording")
    if not path.is_file():
        raise RecordingNotFoundError(path, "is not a regular file")
    size = path.stat().st_size
    if size == 0:
        raise NotARecordingError(path, "is empty")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise NotARecordingError(path, "is not an MCAP file (bad magic bytes)")


class Recording:
    """A recording opened for reading; see :func:`open_recording`.

    Attributes:
        path: the MCAP file.
        run_id, seed, config, format_version: from the run metadata.
        metadata: the run metadata record, JSON fields decoded.
        layouts: per vector stream, the layout recorded with it (names, shapes, order...).
        step_streams: per step stream, its fields (:class:`FieldSpec`).
        vector_streams: per vector stream, its dimension.
        salvaged: True if the file had no footer and only its complete chunks were read.
    """

    def __init__(self, path: str | Path, *, salvage: bool = True) -> None:
        self.path = Path(path)
        _check_path(self.path)
        self._file = open(self.path, "rb")  # noqa: SIM115 (closed by close())
        try:
            self._open(salvage)
        except BaseException:
            self._file.close()
            raise

    def _open(self, salvage: bool) -> None:
        size = self.path.stat().st_size
        try:
            layout = _walk(self._file, size)
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            raise CorruptRecordingError(self.path, f"malformed MCAP record ({exc})") from None
        self._layout = layout
        run = layout.metadata.get("rl_landscape.run")
        if run is None:
            if layout.profile != PROFILE and (layout.complete or layout.end_of_data > 4096):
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
        if self.salvaged:
            if not salvage:
                raise TruncatedRecordingError(
                    self.path, "has no footer (its writer did not finish); pass salvage=True"
                )
            self._salvage_chunks()
        try:
            self.metadata: dict[str, Any] = dict(run)
            for key in ("config", "versions", "step_streams", "vector_streams"):
                self.metadata[key] = json.loads(run[key])
        except (KeyError, json.JSONDecodeError) as exc:
            raise CorruptRecordingError(self.path, f"run metadata is malformed ({exc})") from None
        self.run_id: str = run["run_id"]
        self.seed = int(run["seed"]) if run.get("seed") else None
        self.config: dict[str, Any] = self.metadata["config"]
        self.format_version = version
        self.step_streams = {
            name: [FieldSpec(f["name"], tuple(f["shape"]), f["dtype"]) for f in specs]
            for name, specs in self.metadata["step_streams"].items()
        }
        self.vector_streams: dict[str, int] = {k: int(v) for k, v in self.metadata["vector_streams"].items()}
        self.layouts = {}
        for name in self.vector_streams:
            entry = layout.metadata.get(f"rl_landscape.layout.{name}")
            self.layouts[name] = json.loads(entry["layout"]) if entry else {"dim": self.vector_streams[name]}
        self._codecs = {name: StepCodec(name, specs) for name, specs in self.step_streams.items()}
        self._topic_ids = {topic: cid for cid, (topic, *_rest) in layout.channels.items()}
        self._cache: dict[str, Any] = {}

    def _salvage_chunks(self) -> None:
        """Keep only complete, CRC-valid chunks of a file without footer; warn once."""
        good, bad = [], 0
        for chunk in self._layout.chunks:
            try:
                data = _chunk_records(self._file, chunk, self.path)
            except CorruptRecordingError:
                bad += 1
                continue
            # Without a summary, schemas and channels are only found inside the chunks.
            seen = {cid for cid, _, _ in _messages(data, None, self._layout)}
            if chunk.channels is None:
                chunk.channels = seen
            good.append(chunk)
        self._layout.chunks = good
        self.bad_chunks = bad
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
            raise KeyError(f"{self.path}: no topic {topic!r} (topics: {sorted(self._topic_ids)})") from None

    def _iter_payloads(self, topic: str):
        if topic not in self._topic_ids and self.salvaged:
            return  # declared in the metadata, but no complete chunk of it survived
        cid = self._channel_id(topic)
        for chunk in self._layout.chunks:
            if chunk.channels is not None and cid not in chunk.channels:
                continue
            data = _chunk_records(self._file, chunk, self.path)
            for _, log_time, payload in _messages(data, {cid}):
                yield log_time, payload

    @property
    def topics(self) -> dict[str, dict[str, Any]]:
        """Topic -> schema name, encoding and channel metadata."""
        out = {}
        for topic, sid, encoding, meta in self._layout.channels.values():
            schema = self._layout.schemas.get(sid, ("", "", b""))
            out[topic] = {"schema": schema[0], "encoding": encoding, "metadata": meta}
        return out

    def message_counts(self) -> dict[str, int]:
        """Messages per topic (reads every chunk's records, not the payloads' contents)."""
        counts = dict.fromkeys(self._topic_ids, 0)
        names = {cid: topic for topic, cid in self._topic_ids.items()}
        every = set(names)
        for chunk in self._layout.chunks:
            for cid, _, _ in _messages(_chunk_records(self._file, chunk, self.path), every):
                counts[names[cid]] += 1
        return counts

    def verify(self) -> int:
        """Decompress and CRC-check every chunk; returns how many there are."""
        for chunk in self._layout.chunks:
            _chunk_records(self._file, chunk, self.path)
        return len(self._layout.chunks)

    def attachment(self, name: str) -> bytes:
        for att_name, _media, data in self._layout.attachments:
            if att_name == name:
                return data
        raise KeyError(f"{self.path}: no attachment {name!r}")

    # --- step streams ---------------------------------------------------------------------------

    def scalars(self, stream: str) -> dict[str, np.ndarray]:
        """All records of a step stream as arrays: ``step``, ``episode``, ``sim_time``, ``wall_time``
        and every field (shape (N,) or (N, n)). Bit-exact."""
        key = "steps:" + stream
        if key not in self._cache:
            if stream not in self._codecs:
                raise KeyError(f"{self.path}: no step stream {stream!r} (streams: {sorted(self._codecs)})")
            codec = self._codecs[stream]
            parts = [bytes(payload) for _, payload in self._iter_payloads(step_topic(stream))]
            try:
                records = codec.decode(b"".join(parts), len(parts))
            except ValueError as exc:
                raise CorruptRecordingError(self.path, str(exc)) from None
            out = {name: np.array(records[name]).astype(np.int64) for name in ("step", "episode")}
            out.update({name: np.array(records[name]) for name in ("sim_time", "wall_time")})
            for spec in codec.fields:
                values = np.array(records[spec.name])
                out[spec.name] = values.astype(bool) if spec.dtype == "bool" else values
            self._cache[key] = out
        return {k: v.copy() for k, v in self._cache[key].items()}

    def events(self) -> list[dict[str, Any]]:
        """Recorded events (e.g. ``diverged``), in order."""
        out = []
        for _, payload in self._iter_payloads(EVENTS_TOPIC):
            step, episode, sim_time, wall_time, kind, message = decode_event(bytes(payload))
            out.append(
                dict(
                    step=step,
                    episode=episode,
                    sim_time=sim_time,
                    wall_time=wall_time,
                    kind=kind,
                    message=message,
                )
            )
        return out

    # --- vectors ------------------------------------------------------------------------------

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
        if name not in self.vector_streams:
            raise KeyError(f"{self.path}: no vector stream {name!r} (streams: {sorted(self.vector_streams)})")
        if stride < 1 or batch_size < 1:
            raise ValueError("stride and batch_size must be positive")
        dim = self.vector_streams[name]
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
        for batch in self.iter_vectors(name, batch_size=2**62, steps=steps, episodes=episodes, stride=stride):
            return batch  # a single batch: one copy out of the chunks
        return np.zeros(0, np.int64), np.zeros((0, self.vector_streams[name]), np.float32)

    def vector_timelines(self, name: str) -> dict[str, np.ndarray]:
        """``step``, ``episode``, ``sim_time``, ``wall_time`` of every record of a vector stream."""
        heads = [decode_vector_head(payload) for _, payload in self._iter_payloads(vector_topic(name))]
        cols = np.array(heads, dtype=np.float64).reshape(-1, 4)
        return {
            "step": cols[:, 0].astype(np.int64),
            "episode": cols[:, 1].astype(np.int64),
            "sim_time": cols[:, 2],
            "wall_time": cols[:, 3],
        }


def open_recording(path: str | Path, *, salvage: bool = True) -> Recording:
    """Open an rl-landscape MCAP recording.

    Raises a :class:`RecordingError` subclass naming the file and the problem for anything that is not
    a readable recording. A file without footer (writer killed) is read from its complete chunks with
    one :class:`RecordingWarning`, unless ``salvage=False``.
    """
    return Recording(path, salvage=salvage)


@dataclass
class RecoveryReport:
    chunks_kept: int
    chunks_dropped: int
    messages: int
    bytes_lost: int


def recover_recording(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    """Write a complete, indexed MCAP file from the readable part of ``src``.

    Keeps the header, schemas, channels, metadata, attachments and every complete chunk whose CRC
    checks, chunk by chunk. ``dst`` is written to a temporary file and renamed at the end, so an
    existing ``dst`` (with ``overwrite``) is replaced only by a complete file.
    """
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    _check_path(src)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingExistsError(dst, "is the input file; write the recovered copy elsewhere")
    if dst.exists() and not overwrite:
        raise RecordingExistsError(dst, "already exists; refusing to overwrite (use --force)")
    if dst.is_dir():
        raise RecordingExistsError(dst, "is a directory")
    with warnings.catch_warnings():  # refuse what is not our recording before writing anything
        warnings.simplefilter("ignore", RecordingWarning)
        Recording(src).close()
    dst.parent.mkdir(parents=True, exist_ok=True)
    kept = dropped = messages = 0
    with open(src, "rb") as f:
        try:
            layout = _walk(f, src.stat().st_size)
        except (struct.error, UnicodeDecodeError, ValueError) as exc:
            raise CorruptRecordingError(src, f"malformed MCAP record ({exc})") from None
        chunk_data = []
        for chunk in layout.chunks:
            try:
                data = _chunk_records(f, chunk, src)
            except CorruptRecordingError:
                dropped += 1
                continue
            # Scanning also picks up schemas/channels written inside chunks.
            chunk_data.append(list(_messages(data, None, layout)))
            kept += 1
        fd, tmp = tempfile.mkstemp(prefix=dst.name + ".", suffix=".partial", dir=dst.parent)
        try:
            with os.fdopen(fd, "wb") as out:
                writer = Writer(out, compression=CompressionType.ZSTD, enable_crcs=True)
                writer.start(profile=layout.profile, library="rl-landscape recover")
                schema_ids = {
                    sid: writer.register_schema(name, enc, data)
                    for sid, (name, enc, data) in layout.schemas.items()
                }
                channel_ids = {
                    cid: writer.register_channel(topic, enc, schema_ids.get(sid, 0), meta)
                    for cid, (topic, sid, enc, meta) in layout.channels.items()
                }
                for name, meta in layout.metadata.items():
                    writer.add_metadata(name, meta)
                for name, media_type, data in layout.attachments:
                    writer.add_attachment(0, 0, name, media_type, data)
                for records in chunk_data:
                    for cid, log_time, payload in records:
                        if cid in channel_ids:
                            writer.add_message(channel_ids[cid], log_time, bytes(payload), log_time)
                            messages += 1
                    writer.flush()  # one output chunk per input chunk keeps streams apart
                writer.finish()
            os.replace(tmp, dst)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    return RecoveryReport(kept, dropped, messages, src.stat().st_size - layout.end_of_data)


__all__ = [
    "Recording",
    "RecordingError",
    "RecordingWarning",
    "RecoveryReport",
    "open_recording",
    "recover_recording",
]
