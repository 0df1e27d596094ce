"""Low-level reading of MCAP files: the top-level records, chunks with their CRC, and messages.

:func:`walk` reads the top-level records itself (header, schemas, channels, metadata, attachments,
chunk heads and their message indexes) instead of relying on the summary, so a file whose writer
was killed - no summary, no footer - reads the same way up to where it was cut. Chunks are read
only when asked for (:func:`read_chunk`, which checks their CRC).

Header, schema, channel, metadata, attachment and chunk records are parsed with ``mcap``'s own
record classes (``mcap.records``), through a :class:`RecordBody` stream that refuses to read past a
record's end. The records a file holds thousands of are read with named ``struct`` layouts
instead: chunk heads and message indexes while walking (the record classes made opening a file of
10,000 chunks 2.5 times slower), and the message records inside a decompressed chunk - the hot path
of every read - where ``mcap.records.Message.read`` would also copy every payload
(:func:`iter_messages`, :func:`message_runs`).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Header, Metadata, Schema

from telemetry.errors import CorruptRecordingError, NotARecordingError, RecordingNotFoundError
from telemetry.format import MAGIC

#: In front of every record: its opcode (uint8) and the length of its body (uint64).
RECORD_HEAD = struct.Struct("<BQ")
#: The fixed start of a Message record's body: channel id, sequence, log time, publish time; the
#: payload follows.
MESSAGE_HEAD = struct.Struct("<HIQQ")
#: The start of a Chunk record's body: the first and last message's log time.
CHUNK_TIMES = struct.Struct("<QQ")
#: Then its uncompressed size and CRC.
CHUNK_SIZE_CRC = struct.Struct("<QI")
#: The start of a MessageIndex record's body: its channel id.
MESSAGE_INDEX_CHANNEL = struct.Struct("<H")
#: Then the byte length of its (log time, offset) entries.
MESSAGE_INDEX_ENTRIES = struct.Struct("<I")
# mcap's opcodes as plain ints, for the comparisons made once per record: comparing with an IntEnum
# member costs about seven times as much.
_HEADER, _FOOTER, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _ATTACHMENT, _METADATA, _DATA_END = (
    int(op)
    for op in (
        Opcode.HEADER,
        Opcode.FOOTER,
        Opcode.MESSAGE,
        Opcode.CHUNK,
        Opcode.MESSAGE_INDEX,
        Opcode.ATTACHMENT,
        Opcode.METADATA,
        Opcode.DATA_END,
    )
)
_SCHEMA_OR_CHANNEL = frozenset({int(Opcode.SCHEMA), int(Opcode.CHANNEL)})
_PARSED = _SCHEMA_OR_CHANNEL | {_HEADER, _METADATA, _ATTACHMENT}  # top-level records walk() reads
#: The largest header, metadata, schema, channel or attachment record read (a program with its
#: buffers is at most 256 MiB of JSON).
MAX_PARSED_RECORD = 512 * 2**20
#: The most bytes a chunk may decompress to (ours hold a few MB; a single vector of a network of
#: 250 million float32 weights fits).
MAX_CHUNK_BYTES = 2**30
#: What a malformed record raises while it is parsed.
_MALFORMED = (struct.error, UnicodeDecodeError, ValueError, McapError)


class RecordBody(ReadDataStream):
    """``mcap``'s ``ReadDataStream`` over one record's body of ``length`` bytes: reading a field
    that runs past the body's end (a damaged length) raises ``ValueError`` instead of reading on."""

    def __init__(self, stream: BinaryIO, length: int) -> None:
        super().__init__(stream)
        self.length = length

    def read(self, length: int) -> bytes:
        if self.count + length > self.length:
            raise ValueError(f"a field of {length} bytes runs past the end of its record")
        data = super().read(length)
        if len(data) != length:
            raise ValueError("the file ends inside a record")
        return data


@dataclass
class ChunkRef:
    """Where a Chunk record is, and what its head and message indexes say."""

    offset: int  # of the chunk record's opcode
    length: int  # of the record body
    start_time: int
    end_time: int
    uncompressed_size: int = -1  # as the chunk's head states it (-1: not read)
    crc: int = 0
    channels: set[int] | None = None  # from the message indexes that follow; None if they were lost
    counts: dict[int, int] = field(default_factory=dict)  # messages per channel, as the indexes say


@dataclass
class Layout:
    """What a :func:`walk` over the top-level records found."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: list[ChunkRef] = field(default_factory=list)
    complete: bool = False  # a footer was reached
    end_of_data: int = 0  # byte offset where the readable part ends

    @property
    def profile(self) -> str:
        return self.header.profile if self.header is not None else ""

    def add(self, opcode: int, body: RecordBody) -> None:
        """Parse a Schema or Channel record (found at the top level or inside a chunk) into the layout;
        other records are ignored."""
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(body)
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(body)
            self.channels[channel.id] = channel


def check_file(path: Path) -> None:
    """Raise unless ``path`` is a non-empty regular file that starts like an MCAP file."""
    if not path.exists():
        raise RecordingNotFoundError(path, "no such file")
    if path.is_dir():
        raise RecordingNotFoundError(path, "is a directory, not a recording")
    if not path.is_file():
        raise RecordingNotFoundError(path, "is not a regular file")
    if path.stat().st_size == 0:
        raise NotARecordingError(path, "is empty")
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise NotARecordingError(path, "is not an MCAP file (bad magic bytes)")


def walk(f: BinaryIO, path: Path) -> Layout:
    """Walk the top-level records of the MCAP file ``f`` (opened from ``path``), stopping cleanly where
    the file is cut short. Raises :class:`CorruptRecordingError` for a record that cannot be parsed."""
    try:
        return _walk(f, os.fstat(f.fileno()).st_size)
    except _MALFORMED as exc:
        raise CorruptRecordingError(path, f"malformed MCAP record ({exc})") from None


def _walk(f: BinaryIO, size: int) -> Layout:
    # Chunk heads and message indexes with struct layouts, the summary skipped, the few other
    # records with mcap's classes (see the module docstring).
    layout = Layout()
    pos = len(MAGIC)
    f.seek(pos)
    last_chunk: ChunkRef | None = None
    while pos + RECORD_HEAD.size <= size:
        opcode, length = RECORD_HEAD.unpack(f.read(RECORD_HEAD.size))
        end = pos + RECORD_HEAD.size + length
        if end > size:
            break  # truncated record: the readable part ends here
        if opcode == _CHUNK:
            if length < CHUNK_TIMES.size:
                raise ValueError(f"chunk record of {length} bytes")
            start_time, end_time = CHUNK_TIMES.unpack(f.read(CHUNK_TIMES.size))
            last_chunk = ChunkRef(pos, length, start_time, end_time)
            if length >= CHUNK_TIMES.size + CHUNK_SIZE_CRC.size:
                last_chunk.uncompressed_size, last_chunk.crc = CHUNK_SIZE_CRC.unpack(
                    f.read(CHUNK_SIZE_CRC.size)
                )
            layout.chunks.append(last_chunk)
            f.seek(end)
        elif opcode == _MESSAGE_INDEX:
            body = f.read(length)  # 16 bytes per message: cheaper to read than to seek past
            if last_chunk is not None:
                (channel_id,) = MESSAGE_INDEX_CHANNEL.unpack_from(body)
                last_chunk.channels = (last_chunk.channels or set()) | {channel_id}
                # channel id (2 bytes), the entries' byte length (4), then 16 bytes per message: a
                # count only where the stated length is the record's and a whole number of entries
                entries = MESSAGE_INDEX_ENTRIES.unpack_from(body, 2)[0] if length >= 6 else -1
                if entries == length - 6 and entries % 16 == 0:
                    last_chunk.counts[channel_id] = entries // 16
        elif opcode == _FOOTER:
            layout.complete = True
            f.seek(end)
            pos = end + len(MAGIC) if f.read(len(MAGIC)) == MAGIC else end  # the closing magic
            break
        elif opcode in _PARSED:
            if length > MAX_PARSED_RECORD:
                raise ValueError(
                    f"a record of {length:,} bytes at byte {pos} (at most {MAX_PARSED_RECORD:,})"
                )
            body = RecordBody(f, length)
            if opcode == _HEADER:
                layout.header = Header.read(body)
            elif opcode == _METADATA:
                record = Metadata.read(body)
                layout.metadata[record.name] = record.metadata
            elif opcode == _ATTACHMENT:
                layout.attachments.append(Attachment.read(body))
            else:
                layout.add(opcode, body)
            f.seek(end)  # records may carry fields this reader does not know
        else:  # data end, and the summary (chunk indexes, statistics, ...): not needed
            if opcode == _DATA_END:
                last_chunk = None
            f.seek(end)
        pos = end
    layout.end_of_data = pos
    return layout


def read_chunk(f: BinaryIO, chunk: ChunkRef, path: Path) -> bytes:
    """The decompressed records of one chunk, CRC-checked; :class:`CorruptRecordingError` if it is
    damaged."""
    f.seek(chunk.offset + RECORD_HEAD.size)
    try:
        record = Chunk.read(RecordBody(f, chunk.length))
        data = record.data
        if record.uncompressed_size > MAX_CHUNK_BYTES:
            raise ValueError(
                f"it claims {record.uncompressed_size:,} bytes uncompressed (at most {MAX_CHUNK_BYTES:,})"
            )
        if record.compression == "zstd":
            import zstandard

            # the frame's own content size is what the decompressor allocates: it must be the chunk's
            declared = zstandard.frame_content_size(data)
            if declared not in (-1, record.uncompressed_size):
                raise ValueError(
                    f"its zstd frame holds {declared:,} bytes, the chunk says {record.uncompressed_size:,}"
                )
            data = zstandard.ZstdDecompressor().decompress(data, max_output_size=record.uncompressed_size)
        elif record.compression == "lz4":
            import lz4.frame

            declared = lz4.frame.get_frame_info(data).get("content_size", 0)
            if declared not in (0, record.uncompressed_size):
                raise ValueError(
                    f"its lz4 frame holds {declared:,} bytes, the chunk says {record.uncompressed_size:,}"
                )
            data = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=record.uncompressed_size)
        elif record.compression:
            raise ValueError(f"unsupported chunk compression {record.compression!r}")
        if record.compression and len(data) != record.uncompressed_size:
            raise ValueError(f"it holds {len(data):,} bytes, the chunk says {record.uncompressed_size:,}")
    except Exception as exc:
        raise CorruptRecordingError(
            path, f"chunk at byte {chunk.offset} is damaged: it cannot be decompressed ({exc})"
        ) from None
    if record.uncompressed_crc != 0 and zlib.crc32(data) != record.uncompressed_crc:
        raise CorruptRecordingError(path, f"chunk at byte {chunk.offset} is damaged: it fails its CRC check")
    return data


def visit_chunks(
    f: BinaryIO, chunks: list[ChunkRef], path: Path, visit: Callable[[ChunkRef, bytes], None]
) -> int:
    """Call ``visit(chunk, records)`` for every chunk that decodes and passes its CRC, in order, with
    one chunk's records in memory at a time; returns how many chunks were skipped as damaged."""
    damaged = 0
    for chunk in chunks:
        try:
            data = read_chunk(f, chunk, path)
        except CorruptRecordingError:
            damaged += 1
            continue
        visit(chunk, data)
        del data  # let this chunk go before the next one is read
    return damaged


def iter_messages(data: bytes, wanted: set[int] | None) -> Iterator[tuple[int, int, memoryview]]:
    """Yield ``(channel_id, log_time, payload)`` of the messages of the wanted channels in a chunk's
    records (``wanted=None``: every channel); payloads are views into ``data``."""
    view = memoryview(data)
    record_head, message_head = RECORD_HEAD.unpack_from, MESSAGE_HEAD.unpack_from
    head_size, payload_start = RECORD_HEAD.size, RECORD_HEAD.size + MESSAGE_HEAD.size
    pos, size = 0, len(data)
    while pos + head_size <= size:
        opcode, length = record_head(data, pos)
        if opcode == _MESSAGE:
            channel_id, _sequence, log_time, _publish_time = message_head(data, pos + head_size)
            if wanted is None or channel_id in wanted:
                yield channel_id, log_time, view[pos + payload_start : pos + head_size + length]
        pos += head_size + length


def single_run(data: bytes, channel_id: int, payload: np.dtype) -> np.ndarray | None:
    """The payloads of a chunk's records as one structured array (a view into ``data``) where the
    chunk is our writer's single run of Message records of ``channel_id`` with fixed-size payloads of
    ``payload``'s layout; None where it is anything else (read it with :func:`iter_messages`)."""
    head = [("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
            ("log_time", "<u8"), ("publish_time", "<u8")]  # RECORD_HEAD, then MESSAGE_HEAD  # fmt: skip
    framed = np.dtype([*head, ("payload", payload)])
    if not data or len(data) % framed.itemsize:
        return None
    frames = np.frombuffer(data, dtype=framed)
    body = framed.itemsize - RECORD_HEAD.size
    if (
        (frames["opcode"] == _MESSAGE).all()
        and (frames["length"] == body).all()
        and (frames["channel"] == channel_id).all()
    ):
        return frames["payload"]
    return None


@dataclass
class MessageRun:
    """Adjacent Message records of one channel and one record size inside a chunk's records."""

    channel_id: int
    offset: int  # of the first record in the chunk's records
    count: int
    record_size: int  # record head included


def message_runs(data: bytes, layout: Layout) -> list[MessageRun]:
    """Split a chunk's records into runs of messages of one channel and size (our chunks are one
    run each); schemas and channels found among them are added to ``layout``."""
    runs: list[MessageRun] = []
    run: MessageRun | None = None
    record_head, message_head = RECORD_HEAD.unpack_from, MESSAGE_HEAD.unpack_from
    head_size = RECORD_HEAD.size
    pos, size = 0, len(data)
    while pos + head_size <= size:
        opcode, length = record_head(data, pos)
        record_size = head_size + length
        if opcode == _MESSAGE:
            channel_id = message_head(data, pos + head_size)[0]
            if run is not None and channel_id == run.channel_id and record_size == run.record_size:
                run.count += 1
            else:
                run = MessageRun(channel_id, pos, 1, record_size)
                runs.append(run)
        else:
            run = None  # a run is of adjacent messages
            if opcode in _SCHEMA_OR_CHANNEL:
                body = data[pos + head_size : pos + record_size]
                layout.add(opcode, RecordBody(io.BytesIO(body), length))
        pos += record_size
    return runs


__all__ = [
    "CHUNK_TIMES",
    "MESSAGE_HEAD",
    "MESSAGE_INDEX_CHANNEL",
    "RECORD_HEAD",
    "ChunkRef",
    "Layout",
    "MessageRun",
    "RecordBody",
    "check_file",
    "iter_messages",
    "message_runs",
    "read_chunk",
    "single_run",
    "visit_chunks",
    "walk",
]
