"""Orchestration of a study: train in lockstep, analyse every run, write the study's two files.

The study folder is built as ``OUT.partial-*`` and moved into place only when complete, so a study
that fails or is interrupted never leaves a half-written folder, and ``--force`` replaces a previous
study only by a complete new one.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from agents.config import VARIANTS
from agents.train import format_summary, output_paths, train_agents
from analysis.run import AnalysisOptions, RunAnalysis, analyse
from landscape_args import UsageError
from telemetry import RecordingExistsError, open_recording

#: The quick look: long enough for the delayed actors to leave their 10,000-step freeze.
QUICK = {"episodes": 30, "steps": 2500}
STUDY_FILES = ("study.rrd", "report.md")
#: Where ``--spawn`` starts the live viewer (loopback only).
SPAWN_HOST, SPAWN_PORT = "127.0.0.1", 9876
#: How long ``--spawn`` waits for the viewer to accept connections.
SPAWN_TIMEOUT_S = 10.0
#: About this many strided checkpoints per run (plus one per episode end), at most every 500 steps.
CHECKPOINTS_PER_RUN, MAX_WEIGHTS_EVERY = 1000, 500


class ViewerError(UsageError):
    """``--spawn`` asked for a live viewer and none could start (e.g. no display)."""


@dataclass
class StudyRun:
    """One trained and analysed (variant, seed) of the study."""

    variant: str
    seed: int
    analysis: RunAnalysis


@dataclass
class StudyResult:
    out: Path
    runs: dict[str, list[StudyRun]]  # variant -> one per seed, in seed order
    episodes: int
    steps: int
    seeds: list[int]
    train_seconds: float
    analysis_seconds: float


def _listening(host: str, port: int, timeout: float) -> bool:
    """Whether something accepts TCP connections on host:port within ``timeout`` seconds."""
    import socket

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.2)
    return False


def previous_study(out: Path) -> bool:
    return out.exists() and (any((out / f).exists() for f in STUDY_FILES) or any(out.glob("*.mcap")))


def weights_every(episodes: int, steps: int) -> int:
    """The vector stride that gives about :data:`CHECKPOINTS_PER_RUN` strided checkpoints."""
    return max(1, min(MAX_WEIGHTS_EVERY, episodes * steps // CHECKPOINTS_PER_RUN))


def run_study(
    variants: list[str],
    seeds: list[int],
    *,
    episodes: int,
    steps: int,
    out: Path,
    analysis: AnalysisOptions | None = None,
    force: bool = False,
    spawn: bool = False,
    progress: bool = True,
) -> StudyResult:
    """Train, analyse and report into ``out``; returns where everything went."""
    if out.exists() and not out.is_dir():
        raise RecordingExistsError(out, "exists and is not a directory")
    if previous_study(out) and not force:
        raise RecordingExistsError(out, "holds a previous study; refusing to overwrite it (use --force)")
    live_url = _spawn_viewer() if spawn else None
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=out.name + ".partial-", dir=out.parent))
    try:
        options = analysis or AnalysisOptions()
        result = _build(variants, seeds, episodes, steps, work, out, options, progress, live_url)
        if out.exists():  # replace the previous study only now that the new one is complete
            old = out.with_name(out.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            work.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            work.rename(out)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result.out = out
    for runs in result.runs.values():
        for run in runs:
            run.analysis.recording_path = out / run.analysis.recording_path.name
    return result


def _spawn_viewer() -> str:
    """Start a Rerun viewer and return the gRPC URL to stream to."""
    import rerun as rr

    rr.init("rl-landscape")  # spawn() is a no-op until the SDK is initialised
    rr.spawn(connect=False, port=SPAWN_PORT)
    if not _listening(SPAWN_HOST, SPAWN_PORT, timeout=SPAWN_TIMEOUT_S):
        raise ViewerError(
            f"--spawn: no Rerun viewer came up on {SPAWN_HOST}:{SPAWN_PORT} (no display?); "
            "run without --spawn and open study.rrd afterwards"
        )
    return f"rerun+http://{SPAWN_HOST}:{SPAWN_PORT}/proxy"


def _build(
    variants, seeds, episodes, steps, work: Path, out: Path, options, progress, live_url
) -> StudyResult:
    from tqdm import tqdm

    from study.report import report
    from study.views import write_study_rrd

    agents = output_paths(work, [VARIANTS[v] for v in variants], seeds)
    print(
        f"[1/3] training {len(agents)} runs in lockstep ({len(variants)} variants × {len(seeds)} seeds, "
        f"{episodes} episodes × {steps} steps)",
        file=sys.stderr,
    )
    t0 = time.perf_counter()
    summaries = train_agents(
        agents,
        episodes=episodes,
        steps=steps,
        weights_every=weights_every(episodes, steps),
        progress=progress,
        live_url=live_url,
    )
    train_s = time.perf_counter() - t0
    print(format_summary(summaries).replace(str(work), str(out)), file=sys.stderr)
    print(f"[2/3] analysing {len(agents)} recordings", file=sys.stderr)
    t0 = time.perf_counter()
    runs: dict[str, list[StudyRun]] = {v: [] for v in variants}
    for agent in tqdm(agents, disable=not progress, file=sys.stderr, unit="run", desc="analysing"):
        with open_recording(agent.path) as rec:
            runs[agent.config.name].append(StudyRun(agent.config.name, agent.seed, analyse(rec, options)))
    analysis_s = time.perf_counter() - t0
    print("[3/3] writing study.rrd and report.md", file=sys.stderr)
    result = StudyResult(work, runs, episodes, steps, list(seeds), train_s, analysis_s)
    markdown = report(result)
    write_study_rrd(result, work / "study.rrd", markdown, live_url)
    (work / "report.md").write_text(markdown)
    return result
