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
from collections.abc import Sequence
from pathlib import Path

from agents.config import VARIANTS
from agents.train import format_summary, output_paths, train_agents
from analysis.run import AnalysisOptions
from landscape.args import UsageError
from landscape.executors import LocalPool
from landscape.planner import checkpoint_stride, lockstep_groups, lockstep_key
from landscape.reports.study import report
from landscape.study_result import StudyResult, StudyRun
from landscape.study_workers import analyse_run, compile_learners, train_group, worker
from landscape.views.study import write_study_rrd
from telemetry import RecordingExistsError

#: What a study writes beside its runs.
STUDY_FILES = ("study.rrd", "report.md")
#: Where ``--spawn`` starts the live viewer (loopback only).
SPAWN_HOST, SPAWN_PORT = "127.0.0.1", 9876
#: How long ``--spawn`` waits for the viewer to accept connections.
SPAWN_TIMEOUT_S = 10.0


class ViewerError(UsageError):
    """``--spawn`` asked for a live viewer and none could start (e.g. no display)."""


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
    workers: int = 1,
    rrd: bool = False,
    watch: bool = False,
) -> StudyResult:
    """Train, analyse and report into ``out``; returns where everything went. ``workers``: processes
    that train lockstep groups and analyse in parallel (:func:`study_groups`; 1: all here). ``rrd``:
    also each run's own ``.rrd`` beside its MCAP (always with ``spawn``: the live stream is its copy).
    ``watch``: ``landscape watch`` on the first run while it trains (to the live viewer too), its live
    surfaces in ``out``/RUN.watch.rrd (the study's own analysis is the final one)."""
    if out.exists() and not out.is_dir():
        raise RecordingExistsError(out, "exists and is not a directory")
    if previous_study(out) and not force:
        raise RecordingExistsError(out, "holds a previous study; refusing to overwrite it (use --force)")
    live_url = spawn_viewer() if spawn else None
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=out.name + ".partial-", dir=out.parent))
    watcher = None
    try:
        if watch:
            from agents.watching import start_watcher

            first = output_paths(work, [VARIANTS[variants[0]]], seeds[:1])[0].path
            viewer = ["--connect", live_url] if live_url is not None else []
            watcher = start_watcher(first, ["--no-final", *viewer], log=first.with_suffix(".watch.log"))
        options = analysis or AnalysisOptions()
        result = _build(
            variants, seeds, episodes, steps, work, out, options, progress, live_url, workers, rrd or spawn
        )
        if watcher is not None:  # it reads the run's file in ``work``: let it finish before the rename
            watcher.wait()
        if out.exists():  # replace the previous study only now that the new one is complete
            old = out.with_name(out.name + ".old")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            work.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            work.rename(out)
    except BaseException:
        if watcher is not None:
            watcher.terminate()
            watcher.wait()
        shutil.rmtree(work, ignore_errors=True)
        raise
    result.out = out
    for runs in result.runs.values():
        for run in runs:
            run.analysis.recording_path = out / run.analysis.recording_path.name
    return result


def spawn_viewer(afterwards: str = "study.rrd") -> str:
    """Start a Rerun viewer and return the gRPC URL to stream to (``afterwards``: the file to open
    instead, named when none can start)."""
    import rerun as rr

    rr.init("rl-landscape")  # spawn() is a no-op until the SDK is initialised
    rr.spawn(connect=False, port=SPAWN_PORT)
    if not _listening(SPAWN_HOST, SPAWN_PORT, timeout=SPAWN_TIMEOUT_S):
        raise ViewerError(
            f"--spawn: no Rerun viewer came up on {SPAWN_HOST}:{SPAWN_PORT} (no display?); "
            f"run without --spawn and open {afterwards} afterwards"
        )
    return f"rerun+http://{SPAWN_HOST}:{SPAWN_PORT}/proxy"


def _build(
    variants, seeds, episodes, steps, work: Path, out: Path, options, progress, live_url, workers, rrd
) -> StudyResult:
    agents = output_paths(work, [VARIANTS[v] for v in variants], seeds)
    groups = study_groups(variants, seeds, workers)
    print(
        f"[1/3] training {len(agents)} runs in lockstep ({len(variants)} variants × {len(seeds)} seeds, "
        f"{episodes} episodes × {steps} steps"
        + (
            f"; {len(groups)} groups in parallel processes); [2/3] analysing each group's recordings as its "
            "training ends"
            if len(groups) > 1
            else ")"
        ),
        file=sys.stderr,
    )
    train = dict(
        episodes=episodes,
        steps=steps,
        weights_every=checkpoint_stride(episodes, steps),
        live_url=live_url,
        rrd=rrd,
    )
    if len(groups) == 1:
        analyses, train_s, analysis_s = _in_process(agents, train, options, progress, out)
    else:
        analyses, train_s, analysis_s = _in_processes(agents, groups, train, options, progress, out)
    runs: dict[str, list[StudyRun]] = {v: [] for v in variants}
    for agent, analysis in zip(agents, analyses):
        runs[agent.config.name].append(StudyRun(agent.config.name, agent.seed, analysis))
    print("[3/3] writing study.rrd and report.md", file=sys.stderr)
    result = StudyResult(work, runs, episodes, steps, list(seeds), train_s, analysis_s)
    markdown = report(result)
    write_study_rrd(result, work / "study.rrd", markdown, live_url)
    (work / "report.md").write_text(markdown)
    return result


def study_groups(variants: Sequence[str], seeds: Sequence[int], workers: int) -> list[list[int]]:
    """The study's runs (variant-major, as :func:`agents.train.output_paths` orders them) in at most
    ``workers`` lockstep groups (:func:`landscape.planner.lockstep_groups`), trained in parallel: run
    (variant i, seed j) goes to its learner's group (i + j) mod that learner's groups, so each group
    mixes variants and seeds and the long runs spread evenly. With fewer workers than learners, one
    process trains them all, each learner's lockstep in turn. Each group is one lockstep per learner;
    a run's training numbers do not depend on its group (the learner's rows are independent, and the
    compiled training pass steps each spacecraft as one alone); its greedy evaluation steps the
    group's spacecraft together (with numpy beyond two: the last bit can differ)."""
    keys = [lockstep_key(VARIANTS[v]) for v in variants for _ in seeds]
    if len(set(keys)) > workers:
        keys = [None] * len(keys)
    spread = [i + j for i in range(len(variants)) for j in range(len(seeds))]
    return lockstep_groups(keys, workers=workers, spread=spread)


def _in_process(agents, train: dict, options, progress: bool, out: Path):
    """Train all ``agents`` in one lockstep here, then analyse each recording in turn; returns the
    analyses (in ``agents``' order), the training's and the analysis' seconds."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    summaries = train_agents(agents, progress=progress, **train)
    train_s = time.perf_counter() - t0
    _print_summaries(summaries, agents, out)
    print(f"[2/3] analysing {len(agents)} recordings", file=sys.stderr)
    t0 = time.perf_counter()
    analyses = [
        analyse_run(agent.path, options)
        for agent in tqdm(agents, disable=not progress, file=sys.stderr, unit="run", desc="analysing")
    ]
    return analyses, train_s, time.perf_counter() - t0


def _in_processes(agents, groups: list[list[int]], train: dict, options, progress: bool, out: Path):
    """Train each group in its own process (one thread each), and analyse each group's recordings in
    the same pool as soon as that group's training ends, while the others still train. Returns what
    :func:`_in_process` returns; the analysis time is what remains after the last training ends. A
    Ctrl-C or SIGTERM here ends every worker's training as it ends a lone one (files complete)."""
    import multiprocessing

    from tqdm import tqdm

    from agents.train import learner_key, sigterm_as_interrupt

    t0 = time.perf_counter()  # training's time includes the compile, as in one process
    context = multiprocessing.get_context("spawn")  # no fork of a process with torch's threads
    messages = context.Queue()  # the workers' episode ends and the lines they print (see _worker)
    total_episodes = len(agents) * train["episodes"]
    bars = dict(disable=not progress, file=sys.stderr, dynamic_ncols=True)
    analysing = dict(bars, total=len(agents), unit="run", desc="analysing")
    summaries: list = [None] * len(agents)
    analyses: list = [None] * len(agents)
    train_s = 0.0
    bar = None
    pool = LocalPool(len(groups), initializer=worker, initargs=(messages,))
    try:
        with sigterm_as_interrupt():
            # Each learner's kernels compiled once, the learners side by side in the workers, before
            # any training, so that every worker then loads them from numba's cache. Each worker
            # times its own compile (not its start-up imports) and says so if it takes a while: the
            # notice is shown once, however many workers compile.
            kinds = {learner_key(a.config): a.config for a in agents}.values()
            compiling = [pool.submit(compile_learners, [c]) for c in kinds]
            shown: set[str] = set()
            while len(pool.wait(compiling, timeout=0.2)) < len(compiling):
                _drain(messages, None, training=False, once=shown)
            for task in compiling:
                pool.result(task)
            pending = {
                pool.submit(train_group, [agents[i] for i in group], train): ("train", group)
                for group in groups
            }
            # One bar at a time, every other line written above it (two bars at two positions tear
            # each other and those lines apart, in a terminal and more so in a log file): training's,
            # with the analyses done so far, then the analyses' once every group has trained.
            bar = tqdm(total=total_episodes, unit="episode", desc="training", **bars)
            analysed = 0
            while pending:
                done = pool.wait(list(pending), timeout=0.2)
                _drain(messages, bar, training=not train_s)
                for task in done:
                    kind, what = pending.pop(task)
                    if kind == "train":
                        for i, summary in zip(what, pool.result(task)):
                            summaries[i] = summary
                            pending[pool.submit(analyse_run, agents[i].path, options)] = ("analyse", i)
                        if all(s is not None for s in summaries):
                            train_s = time.perf_counter() - t0
                            _drain(messages, bar, training=True)
                            bar.update(bar.total - bar.n)  # done (a diverged run ends early)
                            bar.close()
                            bar = tqdm(initial=analysed, **analysing)
                    else:
                        analyses[what] = pool.result(task)
                        analysed += 1
                        if train_s:
                            bar.update(1)
                        else:
                            bar.set_postfix_str(f"analysed {analysed}/{len(agents)}")
            _drain(messages, bar, training=False)
    except BaseException:
        pool.close(terminate=True)  # each worker's training finishes its files, as Ctrl-C does
        _drain(messages, bar, training=False)  # what the workers said as they ended
        raise
    finally:
        if bar is not None:
            bar.close()
    pool.close(wait=False)  # every result is in: the workers exit while the study's files are written
    _print_summaries(summaries, agents, out)
    return analyses, train_s, time.perf_counter() - t0 - train_s


def _print_summaries(summaries, agents, out: Path) -> None:
    """The training table, with the study's final folder in place of the one being built."""
    print(format_summary(summaries).replace(str(agents[0].path.parent), str(out)), file=sys.stderr)


def _drain(queue, bar, training: bool, once: set[str] | None = None) -> None:
    """The workers' messages so far: episode ends onto the training ``bar`` (dropped once it is
    gone, ``training`` False), lines written above ``bar`` (or alone, where there is none; a line
    already in ``once`` is not written again)."""
    import queue as queues

    from tqdm import tqdm

    while True:
        try:
            message = queue.get_nowait()
        except queues.Empty:
            return
        if isinstance(message, str):
            if once is not None:
                if message in once:
                    continue
                once.add(message)
            tqdm.write(message, file=sys.stderr)
        elif training:
            bar.update(message)
