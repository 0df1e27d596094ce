"""Errors raised for bad recordings: each names the file and what is wrong with it, in one line."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path


def first_line(exc: BaseException) -> str:
    """An exception's message as one line (its first), or its type's name when it has none."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


class RecordingError(Exception):
    """Base class: a recording that cannot be read (or written) as asked."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class RecordingNotFoundError(RecordingError):
    """The path does not exist or is not a regular file."""


class NotARecordingError(RecordingError):
    """The file is empty or is not an MCAP file at all."""


class CorruptRecordingError(RecordingError):
    """An MCAP file whose data fails its checks (CRC mismatch, truncated record, bad layout)."""


class TruncatedRecordingError(CorruptRecordingError):
    """A file without summary and footer (its writer was killed), opened with ``salvage=False``."""


class ForeignRecordingError(RecordingError):
    """A valid MCAP file that was not written by rl-landscape (no run metadata or our schemas)."""


class UnsupportedVersionError(RecordingError):
    """A recording of a newer format version than this package reads."""


class RecordingExistsError(RecordingError):
    """Refusing to overwrite an existing file (pass overwrite/--force to replace it)."""


class RecorderError(RecordingError):
    """Writing failed in a writer thread; raised in the training thread."""


class StreamNotFoundError(RecordingError):
    """A lookup of a stream, topic or attachment that the recording does not hold.

    Attributes:
        kind: what was looked up (e.g. ``"step stream"``, ``"topic"``, ``"attachment"``).
        name: the name asked for.
        available: the names of that kind that the recording does hold, sorted.
    """

    def __init__(self, path: str | Path, kind: str, name: str, available: Iterable[str]) -> None:
        self.kind, self.name, self.available = kind, name, sorted(available)
        held = ", ".join(repr(n) for n in self.available) or "none"
        super().__init__(path, f"no {kind} {name!r} (it has: {held})")
