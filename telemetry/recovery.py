"""Recovery: a complete, indexed copy of the readable part of a broken recording (``landscape recover``).

The copy is written by the recorder's own :class:`~telemetry.mcap_writer.ChunkedMcapWriter`, so it
follows the documented format like a file the recorder finished itself: one output chunk per input
chunk (chunks stay one channel each), vector chunks uncompressed and step-stream and event chunks
zstd, every chunk with its CRC and message index, and a summary. It streams: one input chunk is
read, checked and written before the next, so memory stays near the size of one chunk whatever the
size of the file.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from telemetry.errors import RecordingExistsError
from telemetry.files import refuse_existing, replaced_whole
from telemetry.format import chunk_compressed
from telemetry.mcap_writer import ChunkedMcapWriter, message_dtype
from telemetry.recording import Recording, RecordingWarning
from telemetry.scan import (
    MESSAGE_HEAD,
    RECORD_HEAD,
    ChunkRef,
    Layout,
    check_file,
    message_runs,
    visit_chunks,
    walk,
)

#: The ``library`` named in the header of a recovered file.
LIBRARY = "rl-landscape recover"


@dataclass
class RecoveryReport:
    """What :func:`recover_recording` kept and lost.

    Attributes:
        chunks_kept: input chunks that decoded and passed their CRC (each is one output chunk).
        chunks_dropped: damaged chunks left out.
        messages: messages written.
        bytes_lost: trailing bytes of the input that could not be read (a record cut short).
    """

    chunks_kept: int
    chunks_dropped: int
    messages: int
    bytes_lost: int


class _Copy:
    """Copies the records of a walked file into a writer, mapping schema and channel ids."""

    def __init__(self, src: BinaryIO, path: Path, layout: Layout, writer: ChunkedMcapWriter) -> None:
        self.src, self.path, self.layout, self.writer = src, path, layout, writer
        self.schema_ids: dict[int, int] = {}  # input id -> output id
        self.channel_ids: dict[int, int] = {}
        self.kept = self.dropped = self.messages = 0

    def register(self) -> None:
        """Register the schemas and channels of the layout not registered yet (in order of id)."""
        for sid, schema in sorted(self.layout.schemas.items()):
            if sid not in self.schema_ids:
                self.schema_ids[sid] = self.writer.register_schema(schema.name, schema.encoding, schema.data)
        for cid, channel in sorted(self.layout.channels.items()):
            if cid not in self.channel_ids:
                self.channel_ids[cid] = self.writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    self.schema_ids.get(channel.schema_id, 0),
                    channel.metadata,
                )

    def header(self) -> None:
        """Schemas, channels, metadata and attachments, ahead of the chunks."""
        self.register()
        for name, meta in self.layout.metadata.items():
            self.writer.add_metadata(name, meta)
        for a in self.layout.attachments:
            self.writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)

    def chunks(self) -> None:
        """Every chunk that decodes and passes its CRC, one at a time."""
        self.dropped += visit_chunks(self.src, self.layout.chunks, self.path, self.chunk)

    def chunk(self, _ref: ChunkRef, data: bytes) -> None:
        """One output chunk per run of one channel's messages (our chunks are one run each)."""
        self.kept += 1
        runs = message_runs(data, self.layout)  # may find schemas and channels inside the chunk
        self.register()
        for run in runs:
            if run.channel_id not in self.channel_ids:
                continue  # a message of a channel the file never declares
            payload = np.dtype(f"V{run.record_size - RECORD_HEAD.size - MESSAGE_HEAD.size}")
            # A writable copy of this run's records, whose bytes become the output chunk's.
            records = np.frombuffer(data, message_dtype(payload), run.count, run.offset).copy()
            topic = self.layout.channels[run.channel_id].topic
            self.writer.add_message_records(
                self.channel_ids[run.channel_id], records, compress=chunk_compressed(topic)
            )
            self.messages += run.count


def recover_recording(src: str | Path, dst: str | Path, *, overwrite: bool = False) -> RecoveryReport:
    """Write a complete, indexed MCAP file from the readable part of ``src``.

    Keeps the header, schemas, channels, metadata, attachments and every complete chunk whose CRC
    checks, streaming chunk by chunk (see the module docstring for the format of the copy). ``dst``
    is refused if it exists, unless ``overwrite``; it is written to a temporary file and renamed at
    the end, so an existing ``dst`` is replaced only by a complete file.
    """
    src, dst = Path(src), Path(dst)
    check_file(src)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingExistsError(dst, "is the input file; write the recovered copy elsewhere")
    refuse_existing(dst, overwrite)
    with warnings.catch_warnings():  # refuse what is not our recording before writing anything
        warnings.simplefilter("ignore", RecordingWarning)
        Recording(src).close()
    with open(src, "rb") as f, replaced_whole(dst) as tmp, open(tmp, "wb") as out:
        layout = walk(f, src)
        writer = ChunkedMcapWriter(out, profile=layout.profile, library=LIBRARY)
        copy = _Copy(f, src, layout, writer)
        copy.header()
        copy.chunks()
        writer.finish()
    return RecoveryReport(copy.kept, copy.dropped, copy.messages, src.stat().st_size - layout.end_of_data)


__all__ = ["LIBRARY", "RecoveryReport", "recover_recording"]
