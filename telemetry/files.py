"""The one rule for output files: never replace an existing file unless asked to."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from telemetry.errors import RecordingExistsError


def refuse_existing(path: str | Path, overwrite: bool) -> Path:
    """Raise :class:`RecordingExistsError` if ``path`` exists and ``overwrite`` is false, or if it is
    a directory (which is never replaced); returns ``path`` as a ``Path``."""
    path = Path(path)
    if path.is_dir():
        raise RecordingExistsError(path, "is a directory")
    if path.exists() and not overwrite:
        raise RecordingExistsError(path, "already exists; refusing to overwrite (use --force)")
    return path


def open_new(path: str | Path, overwrite: bool) -> BinaryIO:
    """Open ``path`` for writing under :func:`refuse_existing`'s rule, creating its folder. Without
    ``overwrite`` the file is created exclusively, so one that appears after the check is not
    replaced either."""
    path = refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        return open(path, "wb" if overwrite else "xb")
    except (FileExistsError, IsADirectoryError):  # created since the check: the same rule, again
        refuse_existing(path, overwrite)
        raise


@contextlib.contextmanager
def replaced_whole(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to: renamed to ``path`` when the block ends, removed
    if it raises, so ``path`` is only ever replaced by a complete file. (The rule for an existing
    ``path`` is the caller's: see :func:`refuse_existing`.)"""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".partial", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


__all__ = ["open_new", "refuse_existing", "replaced_whole"]
