"""Telemetry: record named step streams, vectors and events to MCAP and Rerun, and read them back.

telemetry knows nothing of RL algorithms; see ``docs/recording-format.md`` for the file format.

Modules: :mod:`~telemetry.format` (the format's names and numbers, shared by writer and reader),
:mod:`~telemetry.wire` (protobuf schemas and wire encoding), :mod:`~telemetry.recorder` and
:mod:`~telemetry.group` (recording), :mod:`~telemetry.sinks` and :mod:`~telemetry.rerun_sink`
(the writer threads), :mod:`~telemetry.mcap_writer`, :mod:`~telemetry.provenance`,
:mod:`~telemetry.scan` (low-level MCAP reading), :mod:`~telemetry.recording` (reading),
:mod:`~telemetry.recovery` (``landscape recover``), :mod:`~telemetry.files`, :mod:`~telemetry.errors`.
"""

from telemetry.errors import (
    CorruptRecordingError,
    ForeignRecordingError,
    NotARecordingError,
    RecorderError,
    RecordingError,
    RecordingExistsError,
    RecordingNotFoundError,
    StreamNotFoundError,
    TruncatedRecordingError,
    UnsupportedVersionError,
)
from telemetry.files import refuse_existing
from telemetry.format import FORMAT_VERSION
from telemetry.group import RecorderGroup
from telemetry.recorder import DEFAULT_WEIGHTS_EVERY, Recorder
from telemetry.recording import Recording, RecordingWarning, open_recording
from telemetry.recovery import RecoveryReport, recover_recording
from telemetry.wire import FieldSpec

__all__ = [
    "DEFAULT_WEIGHTS_EVERY",
    "FORMAT_VERSION",
    "CorruptRecordingError",
    "FieldSpec",
    "ForeignRecordingError",
    "NotARecordingError",
    "Recorder",
    "RecorderError",
    "RecorderGroup",
    "Recording",
    "RecordingError",
    "RecordingExistsError",
    "RecordingNotFoundError",
    "RecordingWarning",
    "RecoveryReport",
    "StreamNotFoundError",
    "TruncatedRecordingError",
    "UnsupportedVersionError",
    "open_recording",
    "recover_recording",
    "refuse_existing",
]
