"""A chunk-at-a-time MCAP writer for fixed-size records.

The ``mcap`` package's ``Writer`` builds every message through several Python calls;
at one record per training step plus weight vectors that CPU time holds the GIL against the training
thread. Our records have a fixed size per channel, so a whole chunk of message records - opcode,
length, channel, sequence, times and payload - is one numpy structured array.
Chunk records are framed here too (a struct header in front of the records' own memory, so a 4 MB
vector chunk is written without a copy); everything else (header, schemas, channels, metadata,
attachments, summary records, footer) is written with the ``mcap`` package's own record classes,
and the files are checked by third-party readers in the tests (``mcap``'s reader with CRCs on,
``rerun mcap convert``).
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from telemetry.format import MAGIC

_MESSAGE_HEAD = [
    ("opcode", "u1"),
    ("length", "<u8"),
    ("channel", "<u2"),
    ("sequence", "<u4"),
    ("log_time", "<u8"),
    ("publish_time", "<u8"),
]
_MESSAGE_HEAD_SIZE = 31  # bytes of the fields above
_RECORD_HEAD_SIZE = 9  # opcode and length, in front of every record's body
# Message index record up to its entries: opcode, length, channel, byte length of the entries
_MESSAGE_INDEX = struct.Struct("<BQHI")
# Chunk record up to its compression string: opcode, length, start, end, uncompressed size, CRC,
# len(compression); the compression string and the records' byte length (uint64) follow
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_RECORDS_LENGTH = struct.Struct("<Q")
# Footer record up to its CRC, which covers the summary and these bytes: opcode, length, summary
# start, summary offset start; then the CRC (uint32)
_FOOTER_HEAD = struct.Struct("<BQQQ")
_FOOTER_LENGTH = _FOOTER_HEAD.size - _RECORD_HEAD_SIZE + 4


def message_dtype(payload: np.dtype) -> np.dtype:
    """One MCAP Message record (opcode, length, channel, sequence, times) around a fixed-size payload."""
    return np.dtype([*_MESSAGE_HEAD, ("data", payload)])


class ChunkedMcapWriter:
    """Writes an MCAP file whose chunks each hold one channel's fixed-size records.

    Schemas and channels are written in the data section ahead of the chunks (so a file cut short
    still names its channels); ``finish()`` writes the summary (schemas, channels, statistics, chunk,
    metadata and attachment indexes, summary offsets) and the footer.
    """

    def __init__(self, stream: BinaryIO, *, profile: str, library: str, zstd_level: int = 3) -> None:
        self._stream = stream
        self._compressor = zstandard.ZstdCompressor(level=zstd_level)
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._message_counts: dict[int, int] = defaultdict(int)
        self._start_time: int | None = None
        self._end_time = 0
        self._offset = 0
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def _write(self, data: bytes) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def _write_record(self, record) -> int:
        """Write one record through mcap's own serialiser; returns its offset and length."""
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        offset = self._offset
        self._write(data)
        return offset, len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._write_record(self._schemas[sid])
        return sid

    def register_channel(self, topic: str, encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = Channel(
            id=cid, topic=topic, message_encoding=encoding, schema_id=schema_id, metadata=dict(metadata)
        )
        self._write_record(self._channels[cid])
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(
        self, create_time: int, log_time: int, name: str, media_type: str, data: bytes
    ) -> None:
        described = dict(create_time=create_time, log_time=log_time, name=name, media_type=media_type)
        offset, length = self._write_record(Attachment(**described, data=data))
        self._attachment_indexes.append(
            AttachmentIndex(offset=offset, length=length, data_size=len(data), **described)
        )

    def add_chunk(
        self,
        channel_id: int,
        log_times: np.ndarray,
        sequences: np.ndarray,
        payloads: np.ndarray,
        *,
        compress: bool = True,
    ) -> None:
        """Write one chunk of ``len(log_times)`` messages of ``channel_id``.

        ``payloads`` is an array of ``N`` fixed-size records (any dtype whose itemsize is the
        message size, e.g. a structured array or ``V{size}``).
        """
        n = len(log_times)
        if n == 0:
            return
        size = payloads.dtype.itemsize
        records = np.empty(n, dtype=message_dtype(np.dtype(f"V{size}")))
        records["log_time"] = log_times
        records["sequence"] = sequences
        records["data"] = payloads.view(f"V{size}").reshape(n)
        self.add_message_records(channel_id, records, compress=compress)

    def add_message_records(self, channel_id: int, records: np.ndarray, *, compress: bool = True) -> None:
        """Write one chunk from message records built in place (an array of :func:`message_dtype`
        whose ``log_time``, ``sequence`` and ``data`` are filled): the chunk's bytes are the array's
        own memory, so an uncompressed chunk is written without a copy."""
        n = len(records)
        if n == 0:
            return
        records["opcode"] = Opcode.MESSAGE
        records["length"] = _MESSAGE_HEAD_SIZE - _RECORD_HEAD_SIZE + records.dtype["data"].itemsize
        records["channel"] = channel_id
        log_times = records["log_time"]
        records["publish_time"] = log_times
        data = np.ascontiguousarray(records).view(np.uint8)
        start, end = int(log_times.min()), int(log_times.max())
        compression = b"zstd" if compress else b""
        body = self._compressor.compress(data) if compress else data
        # The Chunk record (MCAP spec): start, end, uncompressed size and CRC, compression, records.
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK,
            _CHUNK_HEAD.size - _RECORD_HEAD_SIZE + len(compression) + _RECORDS_LENGTH.size + len(body),
            start,
            end,
            len(data),
            zlib.crc32(data),
            len(compression),
        )
        chunk_offset = self._offset
        self._write(head + compression + _RECORDS_LENGTH.pack(len(body)))
        self._write(body)
        chunk_length = self._offset - chunk_offset
        # Message index: (log time, offset of the record inside the chunk) per message.
        index = np.empty((n, 2), dtype="<u8")
        index[:, 0] = log_times
        index[:, 1] = np.arange(n, dtype=np.uint64) * records.dtype.itemsize
        index_body = index.tobytes()
        index_offset = self._offset
        self._write(
            _MESSAGE_INDEX.pack(
                Opcode.MESSAGE_INDEX,
                _MESSAGE_INDEX.size - _RECORD_HEAD_SIZE + len(index_body),
                channel_id,
                len(index_body),
            )
            + index_body
        )
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets={channel_id: index_offset},
                message_index_length=self._offset - index_offset,
                compression=compression.decode(),
                compressed_size=len(body),
                uncompressed_size=len(data),
            )
        )
        self._message_counts[channel_id] += n
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)

    def flush(self) -> None:
        self._stream.flush()

    def finish(self) -> None:
        """Write the data end, the summary section and the footer."""
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._offset
        builder = RecordBuilder()
        offsets = []

        def group(opcode: Opcode, records) -> None:
            begin = builder.count
            for record in records:
                record.write(builder)
            if builder.count > begin:
                offsets.append(
                    SummaryOffset(
                        group_opcode=opcode,
                        group_start=summary_start + begin,
                        group_length=builder.count - begin,
                    )
                )

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        statistics = Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0,
            message_end_time=self._end_time,
            channel_message_counts=dict(self._message_counts),
        )
        group(Opcode.STATISTICS, [statistics])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        footer_head = _FOOTER_HEAD.pack(Opcode.FOOTER, _FOOTER_LENGTH, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))
        self._write(summary)
        self._write_record(
            Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc)
        )
        self._write(MAGIC)
        self._stream.flush()
