"""``landscape watch`` beside a training loop: a separate process at the lowest priority, one thread,
that only reads the recording (so a watcher that dies never harms it)."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

#: The watcher's niceness: it takes only the CPU that training leaves.
WATCH_NICE = 19
#: One thread for each numeric library in the watcher, so it never competes for more than one core.
_ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")}


def watch_arguments(watch: bool | Sequence[str]) -> list[str] | None:
    """The ``landscape watch`` arguments a ``watch=`` option asks for: None for False, none for
    True, else the given ones (e.g. ``["--spawn"]``)."""
    if watch is False or watch is None:
        return None
    if watch is True:
        return []
    if isinstance(watch, str) or not all(isinstance(a, str) for a in watch):
        raise TypeError(f"watch must be True, False or a list of `landscape watch` arguments, got {watch!r}")
    return list(watch)


def start_watcher(
    recording: str | Path,
    arguments: Sequence[str] = (),
    *,
    own_session: bool = False,
    log: Path | None = None,
) -> subprocess.Popen:
    """Start ``landscape watch RECORDING ARGUMENTS`` for the recording this process writes (it ends
    when this process is gone, or the recording finished). ``own_session``: not stopped by a Ctrl-C
    of this process's terminal (a user's loop: the watcher writes the final analysis of what was
    recorded); ``log``: its output there (else this process's)."""
    command = [sys.executable, "-m", "landscape", "watch", str(recording), "--writer-pid", str(os.getpid()),
               "--nice", str(WATCH_NICE), "--no-progress", *arguments]  # fmt: skip
    out = open(log, "w") if log is not None else None  # noqa: SIM115 (the child holds it)
    try:
        return subprocess.Popen(
            command,
            env={**os.environ, **_ONE_THREAD},
            stdout=out,
            stderr=subprocess.STDOUT if out is not None else None,
            stdin=subprocess.DEVNULL,
            start_new_session=own_session,
        )
    finally:
        if out is not None:
            out.close()
