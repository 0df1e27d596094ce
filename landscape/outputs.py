"""Writing an analysis's files: each one appears whole or not at all (an interrupted write leaves the
previous file, or none)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from telemetry.files import replaced_whole


def write_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` as a compressed ``.npz`` at ``path`` (read it with ``np.load(path)``; no pickles)."""
    with replaced_whole(path) as tmp, tmp.open("wb") as f:
        np.savez_compressed(f, **arrays)


def write_text(path: str | Path, text: str) -> None:
    """``text`` as the file ``path`` (UTF-8)."""
    with replaced_whole(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
