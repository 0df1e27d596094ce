"""Protobuf schemas and hand-written wire encoding for the recorded streams.

Every message we write is valid protobuf for the schema registered beside it, so Foxglove,
``rerun mcap convert`` and ``google.protobuf`` decode it. We write the wire bytes ourselves
(``SerializeToString`` of a 5,000-float message is ~50x slower): every field of a step record has a
fixed width, so a block of records is one numpy structured array and encodes in a single
``tobytes()``; a vector message is a short header plus ``values.astype('<f4').tobytes()``.

Field numbers 1-4 of every message are the timelines: ``step`` (fixed64), ``episode`` (fixed32),
``sim_time`` (double, s), ``wall_time`` (double, s since the Unix epoch).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from google.protobuf import descriptor_pb2

PACKAGE = "rl_landscape"
TIMELINE_FIELDS = ("step", "episode", "sim_time", "wall_time")
#: dtype name -> (protobuf type, wire type, numpy little-endian dtype)
FIELD_TYPES = {
    "float64": (descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE, 1, "<f8"),
    "float32": (descriptor_pb2.FieldDescriptorProto.TYPE_FLOAT, 5, "<f4"),
    "int64": (descriptor_pb2.FieldDescriptorProto.TYPE_SFIXED64, 1, "<i8"),
    "bool": (descriptor_pb2.FieldDescriptorProto.TYPE_BOOL, 0, "u1"),
}
_FDP = descriptor_pb2.FieldDescriptorProto


def varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer."""
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def _tag(number: int, wire_type: int) -> bytes:
    return varint((number << 3) | wire_type)


@dataclass(frozen=True)
class FieldSpec:
    """One named field of a step stream: a scalar (``shape == ()``) or a fixed-length array."""

    name: str
    shape: tuple[int, ...] = ()
    dtype: str = "float64"

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or self.name in TIMELINE_FIELDS:
            raise ValueError(f"field name {self.name!r} must be an identifier other than {TIMELINE_FIELDS}")
        if self.dtype not in FIELD_TYPES:
            raise ValueError(f"field {self.name!r}: dtype must be one of {sorted(FIELD_TYPES)}")
        if len(self.shape) > 1 or (self.shape and self.shape[0] < 1):
            raise ValueError(f"field {self.name!r}: shape must be () or (n,) with n >= 1")
        if self.shape and self.dtype == "bool":
            raise ValueError(f"field {self.name!r}: bool fields must be scalars")

    @property
    def width(self) -> int:
        return self.shape[0] if self.shape else 1


def _message_name(stream: str) -> str:
    return "".join(part.capitalize() for part in stream.replace("-", "_").split("_")) + "Record"


def _file_descriptor_set(message: descriptor_pb2.DescriptorProto) -> bytes:
    fds = descriptor_pb2.FileDescriptorSet()
    f = fds.file.add()
    f.name = f"{PACKAGE}/{message.name}.proto"
    f.package = PACKAGE
    f.syntax = "proto3"
    f.message_type.add().CopyFrom(message)
    return fds.SerializeToString()


def _timeline_descriptor(name: str) -> descriptor_pb2.DescriptorProto:
    msg = descriptor_pb2.DescriptorProto(name=name)
    for number, (fname, ftype) in enumerate(
        [
            ("step", _FDP.TYPE_FIXED64),
            ("episode", _FDP.TYPE_FIXED32),
            ("sim_time", _FDP.TYPE_DOUBLE),
            ("wall_time", _FDP.TYPE_DOUBLE),
        ],
        start=1,
    ):
        msg.field.add(name=fname, number=number, type=ftype, label=_FDP.LABEL_OPTIONAL)
    return msg


class StepCodec:
    """Schema and fixed-width encoder/decoder for one step stream of named fields."""

    def __init__(self, stream: str, fields: list[FieldSpec]) -> None:
        if not fields:
            raise ValueError(f"stream {stream!r} needs at least one field")
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"stream {stream!r} has duplicate field names")
        self.stream = stream
        self.fields = list(fields)
        self.message_name = f"{PACKAGE}.{_message_name(stream)}"
        descriptor = _timeline_descriptor(_message_name(stream))
        names, formats, self._tags = [], [], {}
        for number, (fname, fmt, wire) in enumerate(
            [("step", "<u8", 1), ("episode", "<u4", 5), ("sim_time", "<f8", 1), ("wall_time", "<f8", 1)],
            start=1,
        ):
            self._add(names, formats, fname, _tag(number, wire), fmt, None)
        for number, spec in enumerate(self.fields, start=5):
            ptype, wire, fmt = FIELD_TYPES[spec.dtype]
            label = _FDP.LABEL_REPEATED if spec.shape else _FDP.LABEL_OPTIONAL
            descriptor.field.add(name=spec.name, number=number, type=ptype, label=label)
            if spec.shape:  # proto3 packs repeated scalars: tag, byte length, values
                nbytes = np.dtype(fmt).itemsize * spec.width
                self._add(names, formats, spec.name, _tag(number, 2) + varint(nbytes), fmt, spec.width)
            else:
                self._add(names, formats, spec.name, _tag(number, wire), fmt, None)
        self.dtype = np.dtype({"names": names, "formats": formats})  # packed, no padding
        self.record_size = self.dtype.itemsize
        self.schema = _file_descriptor_set(descriptor)

    def _add(self, names, formats, fname, tag, fmt, width):
        names.append(f"_tag_{fname}")
        formats.append((np.uint8, len(tag)) if len(tag) > 1 else np.uint8)
        self._tags[f"_tag_{fname}"] = np.frombuffer(tag, dtype=np.uint8)
        names.append(fname)
        formats.append((fmt, width) if width else fmt)

    def encode(self, columns: dict[str, np.ndarray], count: int) -> np.ndarray:
        """Encode ``count`` records from per-field columns (timelines included): a structured array
        whose rows are the protobuf messages' bytes."""
        records = np.empty(count, dtype=self.dtype)
        for name, tag in self._tags.items():
            records[name] = tag if len(tag) > 1 else tag[0]
        for name in (*TIMELINE_FIELDS, *(f.name for f in self.fields)):
            records[name] = columns[name][:count]
        return records

    def decode(self, payload: bytes | memoryview, count: int) -> np.ndarray:
        """Decode ``count`` concatenated records; raises ValueError if they were not written by us."""
        if len(payload) != count * self.record_size:
            raise ValueError(f"stream {self.stream!r}: records are not {self.record_size} bytes each")
        records = np.frombuffer(payload, dtype=self.dtype, count=count)
        self.check_tags(records)
        return records

    def check_tags(self, records: np.ndarray) -> None:
        """Raise ValueError unless every record's field tags are the ones this codec writes."""
        for name, tag in self._tags.items():
            if not np.all(records[name] == (tag if len(tag) > 1 else tag[0])):
                raise ValueError(f"stream {self.stream!r}: unexpected protobuf layout in field {name[5:]!r}")


VECTOR_MESSAGE = f"{PACKAGE}.VectorRecord"
_vector_descriptor = _timeline_descriptor("VectorRecord")
_vector_descriptor.field.add(name="values", number=5, type=_FDP.TYPE_FLOAT, label=_FDP.LABEL_REPEATED)
VECTOR_SCHEMA = _file_descriptor_set(_vector_descriptor)
_VECTOR_HEAD = struct.Struct("<BQBIBdBd")  # four tagged timeline fields
_VECTOR_TAGS = (_tag(1, 1)[0], _tag(2, 5)[0], _tag(3, 1)[0], _tag(4, 1)[0])
VALUES_TAG = _tag(5, 2)


def encode_vector(step: int, episode: int, sim_time: float, wall_time: float, values: np.ndarray) -> bytes:
    """One VectorRecord: the timelines and ``values`` as packed little-endian float32."""
    payload = np.ascontiguousarray(values, dtype="<f4").tobytes()
    t1, t2, t3, t4 = _VECTOR_TAGS
    head = _VECTOR_HEAD.pack(t1, step, t2, episode, t3, sim_time, t4, wall_time)
    return head + VALUES_TAG + varint(len(payload)) + payload


def vector_record_dtype(dim: int) -> np.dtype:
    """The packed structured dtype of one VectorRecord of ``dim`` float32 values (wire bytes)."""
    length = varint(4 * dim)
    return np.dtype(
        [
            ("t1", "u1"),
            ("step", "<u8"),
            ("t2", "u1"),
            ("episode", "<u4"),
            ("t3", "u1"),
            ("sim_time", "<f8"),
            ("t4", "u1"),
            ("wall_time", "<f8"),
            ("values_tag", "u1", (len(VALUES_TAG) + len(length),)),
            ("values", "<f4", (dim,)),
        ]
    )


def fill_vector_records(records: np.ndarray, steps, episodes, sim_times, wall_times) -> None:
    """Write the tags and timelines of VectorRecords (``records`` of :func:`vector_record_dtype`)
    whose ``values`` are already in place."""
    dim = records.dtype["values"].shape[0]
    for name, tag in zip(("t1", "t2", "t3", "t4"), _VECTOR_TAGS):
        records[name] = tag
    records["values_tag"] = np.frombuffer(VALUES_TAG + varint(4 * dim), dtype=np.uint8)
    records["step"], records["episode"] = steps, episodes
    records["sim_time"], records["wall_time"] = sim_times, wall_times


def vector_records(
    steps: np.ndarray,
    episodes: np.ndarray,
    sim_times: np.ndarray,
    wall_times: np.ndarray,
    matrix,
) -> np.ndarray:
    """Many VectorRecords at once (``matrix``: rows of equal length, e.g. a list of arrays),
    byte-identical to :func:`encode_vector`."""
    records = np.empty(len(matrix), dtype=vector_record_dtype(len(matrix[0])))
    records["values"] = matrix
    fill_vector_records(records, steps, episodes, sim_times, wall_times)
    return records


def vector_payload_offset(dim: int) -> int:
    """Byte offset of the float32 values inside a VectorRecord of ``dim`` values."""
    return _VECTOR_HEAD.size + len(VALUES_TAG) + len(varint(4 * dim))


def decode_vector_head(data: bytes) -> tuple[int, int, float, float]:
    """The four timelines of a VectorRecord written by :func:`encode_vector`."""
    t1, step, t2, episode, t3, sim_time, t4, wall_time = _VECTOR_HEAD.unpack_from(data)
    if (t1, t2, t3, t4) != _VECTOR_TAGS:
        raise ValueError("unexpected protobuf layout in a vector record")
    return step, episode, sim_time, wall_time


EVENT_MESSAGE = f"{PACKAGE}.EventRecord"
_event_descriptor = _timeline_descriptor("EventRecord")
_event_descriptor.field.add(name="kind", number=5, type=_FDP.TYPE_STRING, label=_FDP.LABEL_OPTIONAL)
_event_descriptor.field.add(name="message", number=6, type=_FDP.TYPE_STRING, label=_FDP.LABEL_OPTIONAL)
EVENT_SCHEMA = _file_descriptor_set(_event_descriptor)


def encode_event(
    step: int, episode: int, sim_time: float, wall_time: float, kind: str, message: str
) -> bytes:
    t1, t2, t3, t4 = _VECTOR_TAGS
    out = _VECTOR_HEAD.pack(t1, step, t2, episode, t3, sim_time, t4, wall_time)
    for number, text in ((5, kind), (6, message)):
        raw = text.encode("utf-8")
        out += _tag(number, 2) + varint(len(raw)) + raw
    return out


def decode_event(data: bytes) -> tuple[int, int, float, float, str, str]:
    step, episode, sim_time, wall_time = decode_vector_head(data)
    pos, texts = _VECTOR_HEAD.size, {}
    while pos < len(data):
        key, pos = _read_varint(data, pos)
        length, pos = _read_varint(data, pos)
        texts[key >> 3] = data[pos : pos + length].decode("utf-8")
        pos += length
    return step, episode, sim_time, wall_time, texts.get(5, ""), texts.get(6, "")


def _read_varint(data: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
