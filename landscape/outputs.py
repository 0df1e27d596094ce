"""Writing an analysis's files: each one appears whole or not at all (an interrupted write leaves the
previous file, or none)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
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


#: Where ``rerun --web-viewer`` serves the viewer by default (its ``--web-viewer-port``).
WEB_VIEWER_URL = "http://127.0.0.1:9090"


def size_text(nbytes: int) -> str:
    """Bytes in the decimal units ``du -h --si`` and file browsers use (kB, MB, GB)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.3g} {unit}"
    return f"{nbytes} B"


def written_summary(paths: Path | Iterable[Path]) -> str:
    """One line: what a command wrote and its size by kind. A folder: every file in it
    (``wrote 7 files in runs/study: 234 MB (.mcap 229 MB, .rrd 4.63 MB, .md 5.1 kB)``); a list of files:
    their names (``wrote a.rrd, a.npz: 746 kB (.rrd 502 kB, .npz 244 kB)``)."""
    if isinstance(paths, Path):
        files = sorted(p for p in paths.rglob("*") if p.is_file())
        what = f"{len(files)} files in {paths}"
    else:
        files = [Path(p) for p in paths if Path(p).is_file()]
        what = ", ".join(str(p) for p in files)
    kinds: Counter[str] = Counter()
    for p in files:
        kinds[p.suffix or p.name] += p.stat().st_size
    by_kind = ", ".join(f"{k} {size_text(n)}" for k, n in kinds.most_common())
    return f"wrote {what}: {size_text(sum(kinds.values()))} ({by_kind})"
