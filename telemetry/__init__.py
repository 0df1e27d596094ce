"""Telemetry: record named step streams, vectors and events to MCAP and Rerun, and read them back.

telemetry knows nothing of RL algorithms; see ``docs/recording-format.md`` for the file format.
"""

from telemetry.errors import (
    CorruptRecordingError,
    ForeignRecordingError,
    NotARecordingError,
    RecorderError,
    RecordingError,
    RecordingExistsError,
    RecordingNotFoundError,
    TruncatedRecordingError,
    UnsupportedVersionError,
)
from telemetry.reader import Recording, RecordingWarning, RecoveryReport, open_recording, recover_recording
from telemetry.recorder import DEFAULT_WEIGHTS_EVERY, FORMAT_VERSION, Recorder, RecorderGroup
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
    "TruncatedRecordingError",
    "UnsupportedVersionError",
    "open_recording",
    "recover_recording",
]
