"""Where a run came from: package versions, the git commit, and the run metadata record built from them."""

from __future__ import annotations

import functools
import json
import platform
import subprocess
import time
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from telemetry.format import FORMAT_VERSION
from telemetry.wire import FieldSpec

#: The packages whose versions every recording keeps (those missing here are left out).
PACKAGES = ("rl-landscape", "numpy", "torch", "rerun-sdk", "mcap", "protobuf", "gymnasium", "scikit-learn")


@functools.lru_cache(maxsize=1)
def package_versions() -> dict[str, str]:
    """Installed versions of the packages a recording depends on (without importing them)."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            continue
    return versions


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """The commit of the source tree this package runs from, if it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def run_metadata(
    *,
    run_id: str,
    seed: int | None,
    config: Mapping[str, Any],
    weights_every: int,
    application_id: str,
    step_streams: Mapping[str, list[FieldSpec]],
    vector_dims: Mapping[str, int],
    extra: Mapping[str, str],
) -> dict[str, str]:
    """The ``rl_landscape.run`` metadata record (every value a string; see docs/recording-format.md),
    stamped with the current time, the package versions and the git commit."""
    streams = {
        name: [{"name": f.name, "shape": list(f.shape), "dtype": f.dtype} for f in fields]
        for name, fields in step_streams.items()
    }
    return {
        "format_version": str(FORMAT_VERSION),
        "run_id": run_id,
        "seed": "" if seed is None else str(seed),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_commit": git_commit() or "",
        "versions": json.dumps(dict(package_versions()), sort_keys=True),
        "config": json.dumps(config, sort_keys=True, default=str),
        "weights_every": str(weights_every),
        "application_id": application_id,
        "step_streams": json.dumps(streams),
        "vector_streams": json.dumps(dict(vector_dims)),
        **extra,
    }


__all__ = ["PACKAGES", "git_commit", "package_versions", "run_metadata"]
