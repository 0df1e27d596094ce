"""Run a sweep: trials (one configuration with one seed each) trained in lockstep groups, one task
per group (train the group's agents with one ``train_agents`` call, then analyse each), on Ray or in
processes of this machine (:mod:`landscape.executors`).

Layout of the output folder ``DIR``::

    DIR/manifest.json           one record per trial, replaced atomically as each trial finishes
    DIR/sweep.md                a row per configuration: outcomes, indices with 95 % bootstrap CIs
    DIR/sweep.rrd               a tab per configuration and a comparison (mean ± 95 % bootstrap band)
    DIR/<trial-id>/run.mcap     the run (+ run.rrd), as `landscape train` writes it
    DIR/<trial-id>/run.analysis.rrd, .npz, .md    as `landscape analyze` writes them
    DIR/<trial-id>/attempts     one line per attempt (so attempts are counted across worker deaths)
    DIR/<trial-id>/lock         locked (``flock``) by the process training and analysing the trial
    DIR/<trial-id>/partial/attempt-N.mcap   the recording of the last unfinished attempt (N), made
                                complete (recovered; ``attempt-N.torn.mcap`` where it could not be)

A group is up to ``[resources] lockstep`` trials that can share a lockstep (the same network size and
torque limit; the training settings are the sweep's), fewer where that keeps every worker busy
(:func:`lockstep_size`). Each trial's files and numbers are those it gets trained alone; its manifest
record names the trials it shared its lockstep with (``lockstep_with``). A worker killed mid-group
retries the whole group. A retried trial keeps one partial recording, that of its most recent
unfinished attempt (:func:`_set_aside`: recovered, the torn original and the attempt's other files
removed, an older partial replaced); its record's ``partial`` says where it is and which attempt it
came from.

While a process writes a trial's folder it holds an exclusive ``flock`` on ``lock`` there (the kernel
releases it when that process ends, killed or not): ``--resume`` and ``--force`` refuse a folder in
which a trial is still being written (a worker of an existing cluster, ``--address``, can go on with
its task after its driver died; a local cluster's processes end with their driver).

DIR must be on a file system every worker sees (always true on the local cluster).
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import os
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from landscape.args import UsageError, usable_cpus
from landscape.executors import LocalPool, RayPool, WorkerLost
from landscape.planner import group_size, lockstep_groups, lockstep_key
from landscape.ray_cluster import install_hint
from landscape.sweep_file import Sweep, Trial
from telemetry.errors import first_line
from telemetry.files import replaced_whole

MANIFEST = "manifest.json"
REPORT = "sweep.md"
#: The landscape indices the report and the manifest carry, per network.
INDICES = ("sharpness", "anisotropy", "basin_fraction")
#: How often the driver wakes to refresh the bar while no trial finishes.
POLL_S = 0.5
#: ``crash_first_attempt`` kills the worker once this many steps of a group's first attempt are done.
CRASH_AT_STEP = 20
INSTALL_HINT = install_hint("landscape sweep")
#: The file in a trial's folder that the process writing the folder holds locked.
LOCK = "lock"


@dataclass
class SweepResult:
    """Where a sweep went and how its trials ended (the manifest's records, by trial id)."""

    out: Path
    records: dict[str, dict]
    ran: list[str]  # the trials this invocation ran (the others were finished before --resume)
    seconds: float


# --------------------------------------------------------------------------------------------------
# Lockstep groups


def lockstep_size(sweep: Sweep, trials: int, slots: int) -> int:
    """How many trials one task trains in lockstep (:func:`landscape.planner.group_size`): at most
    ``[resources] lockstep`` (default: the measured best, :data:`landscape.sweep_file.LOCKSTEP`)."""
    return group_size(trials, slots, sweep.resources.lockstep)


def trial_groups(trials: list[Trial], size: int) -> list[list[Trial]]:
    """``trials`` in lockstep groups of at most ``size`` (:func:`landscape.planner.lockstep_groups`),
    in the sweep's order: each learner's trials of one network size and torque limit apart."""
    keys = [lockstep_key(trial.configuration.config) for trial in trials]
    return [[trials[i] for i in group] for group in lockstep_groups(keys, size=size)]


# --------------------------------------------------------------------------------------------------
# One group of trials (runs in a worker: Ray's or a local process; also callable in-process)


def trial_spec(sweep: Sweep, trial: Trial, out: Path) -> dict:
    """Everything a worker needs for ``trial``, as plain data."""
    return {
        "id": trial.id,
        "dir": str(out / trial.id),
        "config": trial.configuration.config.to_dict(),
        "seed": trial.seed,
        "train": asdict(sweep.train) | {"weights_every": sweep.train.stride},
        "analysis": asdict(sweep.analysis),
        "cpus": sweep.resources.cpus_per_trial,
    }


#: A trial's folder of the partial recording its last unfinished attempt left (:func:`_set_aside`).
PARTIAL = "partial"


def _set_aside(trial_dir: Path, attempt: int) -> dict | None:
    """Keep the recording an unfinished attempt (number ``attempt``) left as
    ``partial/attempt-<attempt>.mcap``, complete (a killed writer leaves no footer: it is recovered,
    and the torn file removed; where it cannot be, the torn file is kept as ``attempt-N.torn.mcap``),
    in place of any older partial; the attempt's other files (its .rrd, a half-written analysis) are
    removed, so that a retry starts clean. Returns the partial's record (:func:`_partial_record`; the
    older one's where this attempt left no recording, or an empty one), None if there is none."""
    leftovers = [p for p in trial_dir.iterdir() if p.is_file() and p.name not in ("attempts", LOCK)]
    mcap, reason = trial_dir / "run.mcap", None
    if mcap.is_file() and mcap.stat().st_size > 0:  # an empty one holds nothing: removed
        partial = trial_dir / PARTIAL
        partial.mkdir(exist_ok=True)
        kept, reason = _salvage(mcap, partial / f"attempt-{attempt}.mcap")
        if kept is None:  # nothing to recover from: kept as it is
            kept = partial / f"attempt-{attempt}.torn.mcap"
            os.replace(mcap, kept)
        for path in partial.iterdir():  # an older attempt's partial (or a recovery killed midway)
            if path.is_dir():
                shutil.rmtree(path)
            elif path != kept:
                path.unlink()
        for old in trial_dir.glob(f"{PARTIAL}-*"):  # the earlier layout: one partial-N/ per attempt
            if old.is_dir():
                shutil.rmtree(old)
    for path in leftovers:
        path.unlink(missing_ok=True)
    record = _partial_record(trial_dir)
    if record is not None and reason is not None:  # this attempt's, kept torn
        record["reason"] = f"not recovered: {reason}"
    return record


def _salvage(mcap: Path, dst: Path) -> tuple[Path | None, str | None]:
    """``mcap`` as a complete recording at ``dst`` (moved if it is complete already, recovered and then
    removed if not); ``(dst, None)``, or ``(None, why)`` with ``mcap`` left in place where it cannot be
    (e.g. killed before its header was written)."""
    from telemetry import open_recording
    from telemetry.recovery import recover_recording

    try:
        with open_recording(mcap, salvage=False):
            pass
    except Exception:  # torn (no footer), as a killed writer leaves it: recovered
        try:
            recover_recording(mcap, dst, overwrite=True)
        except Exception as exc:
            return None, first_line(exc)
        mcap.unlink()
    else:  # finished (the attempt was killed in its analysis): as it is
        os.replace(mcap, dst)
    return dst, None


def _partial_record(trial_dir: Path) -> dict | None:
    """Where ``trial_dir``'s partial recording is (relative to the sweep's folder), the attempt it came
    from and whether it is a complete recording (False: kept torn); None if it has none."""
    for path in sorted((trial_dir / PARTIAL).glob("attempt-*.mcap")):
        number = path.name.removeprefix("attempt-").split(".")[0]
        if number.isdigit():
            return {
                "path": f"{trial_dir.name}/{PARTIAL}/{path.name}",
                "attempt": int(number),
                "complete": not path.name.endswith(".torn.mcap"),
            }
    return None


def run_trial(spec: dict) -> dict:
    """Train and analyse one trial alone; its manifest record (see :func:`run_group`)."""
    (record,) = run_group([spec])
    return record


def run_group(specs: list[dict]) -> list[dict]:
    """Train the trials ``specs`` (:func:`trial_spec`, one training and analysis setting) in one
    lockstep, each into its ``dir``, then analyse each; returns their manifest records, in order. A
    failure in the trials' own code is returned as ``status: failed`` with its reason (the executor does not
    retry those): in training, for every trial of the group; in an analysis, for that trial only. Each
    trial's folder is locked (:func:`trial_lock`) from before its attempt is counted until its record
    is returned; a folder locked by another process fails the whole group, untouched."""
    ids = [spec["id"] for spec in specs]
    with contextlib.ExitStack() as locks:
        try:
            for spec in specs:
                locks.enter_context(trial_lock(Path(spec["dir"])))
        except TrialBusy as exc:  # left as it is: its other writer goes on
            return [
                {"id": spec["id"], "attempts": _attempts(Path(spec["dir"])), "lockstep_with": ids}
                | _failure(exc)
                for spec in specs
            ]
        return _run_locked(specs, ids)


def _run_locked(specs: list[dict], ids: list[str]) -> list[dict]:
    """:func:`run_group`, its trials' folders locked."""
    from agents.config import ADHDPConfig
    from agents.train import AgentSpec
    from analysis.executor import hold_threads

    first = specs[0]
    records = [_start_attempt(spec) | {"lockstep_with": ids} for spec in specs]
    hold_threads(first["cpus"])  # the CPUs the task declared, not the machine's
    mcaps = [Path(spec["dir"]) / "run.mcap" for spec in specs]
    agents = [
        AgentSpec(ADHDPConfig(**spec["config"]), spec["seed"], mcap) for spec, mcap in zip(specs, mcaps)
    ]
    on_step = None
    # fault injection (tests): a worker death in the group's first attempt
    if any(spec.get("crash_first_attempt") for spec in specs) and min(r["attempts"] for r in records) == 1:

        def on_step(step: int) -> None:
            if step >= CRASH_AT_STEP:
                os.kill(os.getpid(), signal.SIGKILL)

    try:
        t0 = time.perf_counter()
        summaries = train_lockstep(agents, first["train"], on_step=on_step)
        train_s = time.perf_counter() - t0
    except Exception as exc:  # the trials' own failure: recorded, the sweep goes on
        return [record | _failure(exc) for record in records]
    return [
        record | _analysed(spec, mcap, summary, train_s)
        for record, spec, mcap, summary in zip(records, specs, mcaps, summaries)
    ]


def train_lockstep(agents: list, train: dict, **options) -> list:
    """``train_agents`` of ``agents`` (:class:`agents.train.AgentSpec`) in one lockstep, with a trial
    spec's ``train`` settings and ``options`` (more of its keywords), each spacecraft stepped as it is
    stepped alone (``per_row``: the simulator's batched numpy path sums in another order, the last bit
    apart, and training carries that on), so each trial's numbers are those it gets alone (the
    learner's rows are independent already; tests/test_sweep.py checks the whole)."""
    from agents.train import train_agents

    return train_agents(
        agents,
        episodes=train["episodes"],
        steps=train["steps"],
        weights_every=train["weights_every"],
        rrd=train["rrd"],
        progress=False,
        per_row=True,
        **options,
    )


class TrialBusy(RuntimeError):
    """A trial's folder is locked by another process (:func:`trial_lock`)."""


@contextlib.contextmanager
def trial_lock(trial_dir: Path):
    """Hold the exclusive lock of ``trial_dir`` (created if need be) while writing it, with this
    process's id in the lock file; :class:`TrialBusy` if another process holds it."""
    trial_dir.mkdir(parents=True, exist_ok=True)
    with open(trial_dir / LOCK, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise TrialBusy(f"{trial_dir}: {_holder(lock)} is writing it") from None
        lock.truncate(0)
        lock.write(f"{os.getpid()}\n")
        lock.flush()
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def trial_writer(trial_dir: Path) -> str | None:
    """Who holds ``trial_dir``'s lock (:func:`trial_lock`), e.g. ``process 1234``, or None if nobody
    does. Creates nothing."""
    try:
        with open(trial_dir / LOCK) as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                return _holder(lock)
            fcntl.flock(lock, fcntl.LOCK_UN)
    except FileNotFoundError:
        pass
    return None


def _holder(lock) -> str:
    lock.seek(0)
    pid = lock.read().strip()
    return f"process {pid}" if pid.isdigit() else "another process"


def _start_attempt(spec: dict) -> dict:
    """Count this attempt in the trial's ``attempts`` log (appended before any work, so killed
    attempts count too) and set aside what an earlier one left; the record so far."""
    trial_dir = Path(spec["dir"])
    trial_dir.mkdir(parents=True, exist_ok=True)
    with open(trial_dir / "attempts", "a") as log:
        log.write(f"{time.time():.3f} pid {os.getpid()}\n")
    attempts = _attempts(trial_dir)
    record = {"id": spec["id"], "attempts": attempts, "started": time.time(), "pid": os.getpid()}
    partial = _set_aside(trial_dir, attempts - 1)
    if partial is not None:
        record["partial"] = partial
    return record


def _failure(exc: Exception) -> dict:
    return {"status": "failed", "reason": f"{type(exc).__name__}: {exc}", "finished": time.time()}


def _analysed(spec: dict, mcap: Path, summary, train_s: float) -> dict:
    """Analyse one trained trial; the rest of its record (or its failure)."""
    from analysis.run import AnalysisOptions
    from landscape.analyze import analyse_file

    try:
        t0 = time.perf_counter()
        result, analysis_rrd = analyse_file(mcap, options=AnalysisOptions(**spec["analysis"]))
        analysis_s = time.perf_counter() - t0
    except Exception as exc:  # this trial's failure: the group's other trials go on
        return _failure(exc)
    indices = {
        network: {k: _number(getattr(result, f"{network}_indices").get(k)) for k in INDICES}
        for network in ("critic", "actor")
    }
    paths = [mcap, analysis_rrd, analysis_rrd.with_suffix(".npz"), analysis_rrd.with_suffix(".md")]
    if spec["train"]["rrd"]:
        paths.insert(1, mcap.with_suffix(".rrd"))
    return {
        "status": "finished",
        "diverged": summary.diverged,
        "finished": time.time(),
        # train_s: the group's training (shared by its lockstep); analysis_s: this trial's own
        "timings": {"train_s": train_s, "analysis_s": analysis_s},
        "summary": {
            "episodes": summary.episodes,
            "steps": summary.steps,
            "final_attitude_error_deg": _number(summary.final_attitude_error_deg),
            "saturation_fraction": _number(summary.saturation_fraction),
            "mean_abs_td": _number(summary.mean_abs_td),
        },
        "indices": indices,
        "paths": [str(p.relative_to(mcap.parent.parent)) for p in paths],
    }


def _number(x) -> float | None:
    """A JSON-safe index: None for anything that is not a finite number (e.g. a flat anisotropy)."""
    if isinstance(x, (int, float)) and x == x and abs(x) != float("inf"):
        return float(x)
    return None


# --------------------------------------------------------------------------------------------------
# The manifest


def read_manifest(out: Path) -> dict | None:
    path = out / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest["trials"], dict):  # a manifest without trials is not ours
            raise TypeError("trials is not a table")
    except (ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{path}: not a sweep manifest ({exc}); move it away or use --force") from None
    return manifest


def write_manifest(out: Path, manifest: dict) -> None:
    """Replace the manifest whole (temp file + rename): a killed driver leaves the previous one."""
    with replaced_whole(out / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True))


def verify_trial(out: Path, record: dict) -> str | None:
    """Why a trial recorded as finished must re-run (a file missing or unreadable), or None."""
    import numpy as np

    from telemetry import open_recording

    if record.get("status") != "finished":
        return f"status {record.get('status')}"
    for rel in record.get("paths", []):
        path = out / rel
        if not path.is_file():
            return f"{rel} missing"
        try:
            if path.suffix == ".mcap":
                with open_recording(path, salvage=False):
                    pass
            elif path.suffix == ".npz":
                with np.load(path) as npz:
                    if "critic_values" not in npz.files:
                        return f"{rel} has no critic landscape"
        except Exception as exc:
            return f"{rel} unreadable ({exc})"
    return None


# --------------------------------------------------------------------------------------------------
# The driver


def _check_out(sweep: Sweep, out: Path, resume: bool, force: bool) -> dict | None:
    """The manifest to continue from (None: start afresh); refuses a changed sweep file (unless
    ``force``: then the previous sweep is to be removed, :func:`_prepare_out`) and a finished or foreign
    folder. Changes nothing."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a directory")
    for trial_dir in sorted(out.iterdir()) if out.exists() else ():
        writer = trial_writer(trial_dir) if trial_dir.is_dir() else None
        if writer is not None:  # e.g. a worker that outlived its driver: leave the folder to it
            raise UsageError(
                f"{trial_dir}: still being written by {writer}; wait for it to end (or stop it), then run "
                "again"
            )
    manifest = read_manifest(out) if out.exists() else None
    if manifest is not None and not force:
        if manifest.get("sweep_hash") != sweep.hash:
            raise UsageError(
                f"{out}: holds a different sweep (the sweep file changed); use another --out, or --force "
                "to delete it and start over"
            )
        if not resume:
            raise UsageError(f"{out}: holds this sweep already; --resume finishes it, --force starts over")
    elif manifest is None and out.exists() and any(out.iterdir()) and not force:
        raise UsageError(f"{out}: not empty and not a sweep folder; refusing to write into it (use --force)")
    return manifest


def _prepare_out(sweep: Sweep, out: Path, previous: dict | None, force: bool) -> dict:
    """The manifest to continue from (:func:`_check_out`'s ``previous``), ``out`` created; ``force``
    removes the previous sweep's trial folders and files first."""
    if previous is not None and force:
        for trial_id in previous["trials"]:
            if trial_id and "/" not in trial_id and (out / trial_id).is_dir():
                shutil.rmtree(out / trial_id)
        from landscape.views.sweep import SWEEP_RRD

        for name in (MANIFEST, REPORT, SWEEP_RRD):
            (out / name).unlink(missing_ok=True)
        previous = None
    out.mkdir(parents=True, exist_ok=True)
    return previous or {"sweep_hash": sweep.hash, "sweep": sweep.canonical, "trials": {}}


def run_sweep(
    sweep: Sweep,
    out: Path,
    *,
    address: str | None = None,
    local: bool = False,
    resume: bool = False,
    force: bool = False,
    max_parallel: int | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    crash_first_attempt: bool = False,
) -> SweepResult:
    """Run every trial of ``sweep`` not yet finished in ``out`` as tasks of lockstep groups
    (:func:`trial_groups`) on an executor (:func:`executor`), write the manifest as they finish and the
    report at the end. ``num_cpus`` sizes a local cluster or pool (default: the machine's);
    ``crash_first_attempt`` makes each group's first attempt kill its worker (tests)."""
    t_start = time.perf_counter()
    previous = _check_out(sweep, out, resume, force)
    root = out.absolute()  # the workers' own working directory is not this process's
    # nothing written (or removed) until the executor is up
    with executor(sweep, address, local, num_cpus, max_parallel) as pool:
        manifest = _prepare_out(sweep, out, previous, force)
        todo = []
        for trial in sweep.trials:
            record = manifest["trials"].get(trial.id)
            if record is None or verify_trial(out, record) is not None:
                todo.append(trial)
                manifest["trials"][trial.id] = _pending(trial, record)
        write_manifest(out, manifest)
        _run_tasks(pool, sweep, root, manifest, todo, progress, crash_first_attempt)
    from landscape.reports.sweep import report
    from landscape.views.sweep import SWEEP_RRD, write_sweep_rrd

    markdown = report(sweep, manifest["trials"])
    with replaced_whole(out / REPORT) as tmp:
        tmp.write_text(markdown)
    # also when --resume found nothing to do: written whole, beside sweep.md
    write_sweep_rrd(out / SWEEP_RRD, sweep, manifest["trials"], out, markdown)
    return SweepResult(out, manifest["trials"], [t.id for t in todo], time.perf_counter() - t_start)


def executor(
    sweep: Sweep, address: str | None, local: bool, num_cpus: int | None, max_parallel: int | None
) -> LocalPool | RayPool:
    """Where the sweep's tasks run: Ray (the cluster at ``address``, or a local one for this sweep),
    or, with ``local`` or where Ray is not installed (a note says so), a pool of this machine's
    processes, ``num_cpus`` of them (default: the CPUs this process may use). Either retries a task
    whose worker dies ``[resources] max_retries`` times."""
    resources = sweep.resources
    if local and address is not None:
        raise UsageError("--local runs on this machine: leave out --address")
    if not local and address is None and importlib.util.find_spec("ray") is None:
        print(
            "Ray is not installed: the trials run in processes of this machine (pip install "
            '"rl-landscape[ray]" to run them on Ray)',
            file=sys.stderr,
        )
        local = True
    if not local:
        return RayPool(
            address,
            num_cpus,
            cpus=resources.cpus_per_trial,
            retries=resources.max_retries,
            max_parallel=max_parallel,
            hint=INSTALL_HINT,
        )
    slots = max(1, (num_cpus or usable_cpus()) // resources.cpus_per_trial)
    return LocalPool(
        min(slots, max_parallel or slots), threads=resources.cpus_per_trial, retries=resources.max_retries
    )


def _pending(trial: Trial, previous: dict | None) -> dict:
    c = trial.configuration
    record = {
        "id": trial.id,
        "configuration": c.id,
        "variant": c.variant,
        "overrides": dict(c.overrides),
        "config": c.config.to_dict(),
        "seed": trial.seed,
        "status": "pending",
        "attempts": 0,
    }
    if previous is not None:  # what the earlier run of this trial left, for the record
        record["previous"] = {k: previous.get(k) for k in ("status", "attempts", "reason") if k in previous}
    return record


def _run_tasks(pool, sweep, out, manifest, todo, progress, crash_first_attempt) -> None:
    from tqdm import tqdm

    queue = trial_groups(todo, lockstep_size(sweep, len(todo), pool.slots))
    running: dict = {}  # task -> its group of trials
    failed = 0
    bar = tqdm(total=len(todo), unit="trial", desc="sweep", disable=not progress, file=sys.stderr)
    try:
        while queue or running:
            while queue and len(running) < pool.slots:
                group = queue.pop(0)
                specs = [
                    trial_spec(sweep, t, out) | {"crash_first_attempt": crash_first_attempt} for t in group
                ]
                running[pool.submit(run_group, specs)] = group
                for trial in group:
                    manifest["trials"][trial.id]["status"] = "running"
            bar.set_postfix_str(f"running {sum(map(len, running.values()))}, failed {failed}")
            for task in pool.wait(list(running), timeout=POLL_S):
                group = running.pop(task)
                for trial, record in zip(group, _outcome(pool, task, out, group)):
                    manifest["trials"][trial.id].update(record)
                    failed += record["status"] == "failed"
                write_manifest(out, manifest)
                bar.update(len(group))
        bar.set_postfix_str(f"running 0, failed {failed}")
    finally:
        bar.close()


def _outcome(pool, task, out: Path, group: list[Trial]) -> list[dict]:
    """The group's records; a worker that died on every attempt (or a task that failed outside the
    trials' own code) fails each of its trials with the reason."""
    try:
        return pool.result(task)
    except Exception as exc:
        reason = str(exc) if isinstance(exc, WorkerLost) else f"{type(exc).__name__}: {first_line(exc)}"
        failure = {"status": "failed", "reason": reason}
        lockstep = [t.id for t in group]
        records = [failure | {"attempts": _attempts(out / t.id), "lockstep_with": lockstep} for t in group]
        for trial, record in zip(group, records):
            partial = _partial_record(out / trial.id)
            if partial is not None:
                record["partial"] = partial
        return records


def _attempts(trial_dir: Path) -> int:
    log = trial_dir / "attempts"
    return len(log.read_text().splitlines()) if log.exists() else 0


__all__ = [
    "SweepResult",
    "TrialBusy",
    "lockstep_size",
    "read_manifest",
    "run_group",
    "run_sweep",
    "run_trial",
    "train_lockstep",
    "trial_groups",
    "trial_lock",
    "trial_spec",
    "trial_writer",
    "verify_trial",
]
