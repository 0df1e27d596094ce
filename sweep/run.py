"""Run a sweep on Ray: one task per trial (train one configuration with one seed, then analyse it).

Layout of the output folder ``DIR``::

    DIR/manifest.json           one record per trial, replaced atomically as each trial finishes
    DIR/sweep.md                a row per configuration: outcomes, indices with 95 % bootstrap CIs
    DIR/<trial-id>/run.mcap     the run (+ run.rrd), as `landscape train` writes it
    DIR/<trial-id>/run.analysis.rrd, .npz, .md    as `landscape analyze` writes them
    DIR/<trial-id>/attempts     one line per attempt (so attempts are counted across worker deaths)
    DIR/<trial-id>/partial-N/   files an earlier, unfinished attempt left (its MCAP recovered beside)

DIR must be on a file system every worker sees (always true on the local cluster).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from landscape_args import UsageError
from sweep.config import Sweep, Trial
from telemetry.files import replaced_whole

MANIFEST = "manifest.json"
REPORT = "sweep.md"
#: Object store of the local cluster: trials pass only small records, so a small one that always fits
#: in /dev/shm (Ray falls back to slow disk, with a warning, when /dev/shm is smaller than asked).
OBJECT_STORE_BYTES = 128 * 2**20
#: The landscape indices the report and the manifest carry, per network.
INDICES = ("sharpness", "anisotropy", "basin_fraction")
#: How often the driver wakes to refresh the bar while no trial finishes.
POLL_S = 0.5
#: ``crash_first_attempt`` kills the worker at this step of the first attempt.
CRASH_AT_STEP = 20
INSTALL_HINT = 'landscape sweep needs Ray: pip install "rl-landscape[ray]"'


@dataclass
class SweepResult:
    """Where a sweep went and how its trials ended (the manifest's records, by trial id)."""

    out: Path
    records: dict[str, dict]
    ran: list[str]  # the trials this invocation ran (the others were finished before --resume)
    seconds: float


# --------------------------------------------------------------------------------------------------
# One trial (runs in a Ray worker; also callable in-process)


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


def _set_aside(trial_dir: Path, attempt: int) -> Path | None:
    """Move what an unfinished attempt left into ``partial-<attempt>/`` and recover its MCAP there
    (a killed writer leaves no footer), so a retry never overwrites it."""
    leftovers = [p for p in trial_dir.iterdir() if p.is_file() and p.name != "attempts"]
    if not leftovers:
        return None
    from telemetry.recovery import recover_recording

    partial = trial_dir / f"partial-{attempt}"
    partial.mkdir(exist_ok=True)
    for path in leftovers:
        os.replace(path, partial / path.name)
    if (partial / "run.mcap").exists():
        with contextlib.suppress(Exception):  # nothing recoverable (e.g. killed before the header)
            recover_recording(partial / "run.mcap", partial / "run.recovered.mcap")
    return partial


def run_trial(spec: dict) -> dict:
    """Train and analyse one trial into ``spec["dir"]``; returns its manifest record. A failure in the
    trial's own code is returned as ``status: failed`` with its reason (Ray does not retry those)."""
    import torch
    from threadpoolctl import threadpool_limits

    from agents.config import ADHDPConfig
    from agents.train import AgentSpec, train_agents
    from analysis.run import AnalysisOptions, analyse_file

    trial_dir = Path(spec["dir"])
    trial_dir.mkdir(parents=True, exist_ok=True)
    with open(trial_dir / "attempts", "a") as log:  # appended before any work: counts killed attempts
        log.write(f"{time.time():.3f} pid {os.getpid()}\n")
    attempts = len((trial_dir / "attempts").read_text().splitlines())
    record = {"id": spec["id"], "attempts": attempts, "started": time.time(), "pid": os.getpid()}
    partial = _set_aside(trial_dir, attempts - 1)
    if partial is not None:
        record["partial"] = partial.name
    # The CPUs the task declared, not the machine's: torch, and the BLAS that numpy, scipy and
    # scikit-learn call (its idle threads spin, so two trials with two threads each on two cores run
    # at a third of their speed).
    torch.set_num_threads(spec["cpus"])
    threadpool_limits(spec["cpus"])
    mcap = trial_dir / "run.mcap"
    on_step = None
    if spec.get("crash_first_attempt") and attempts == 1:  # fault injection (tests): a worker death

        def on_step(step: int) -> None:
            if step == CRASH_AT_STEP:
                os.kill(os.getpid(), signal.SIGKILL)

    try:
        t0 = time.perf_counter()
        (summary,) = train_agents(
            [AgentSpec(ADHDPConfig(**spec["config"]), spec["seed"], mcap)],
            episodes=spec["train"]["episodes"],
            steps=spec["train"]["steps"],
            weights_every=spec["train"]["weights_every"],
            rrd=spec["train"]["rrd"],
            progress=False,
            on_step=on_step,
        )
        t1 = time.perf_counter()
        result, analysis_rrd = analyse_file(mcap, options=AnalysisOptions(**spec["analysis"]))
        t2 = time.perf_counter()
    except Exception as exc:  # the trial's own failure: recorded, the sweep goes on
        return record | {
            "status": "failed",
            "reason": f"{type(exc).__name__}: {exc}",
            "finished": time.time(),
        }
    indices = {
        network: {k: _number(getattr(result, f"{network}_indices").get(k)) for k in INDICES}
        for network in ("critic", "actor")
    }
    paths = [mcap, analysis_rrd, analysis_rrd.with_suffix(".npz"), analysis_rrd.with_suffix(".md")]
    if spec["train"]["rrd"]:
        paths.insert(1, mcap.with_suffix(".rrd"))
    return record | {
        "status": "finished",
        "diverged": summary.diverged,
        "finished": time.time(),
        "timings": {"train_s": t1 - t0, "analysis_s": t2 - t1},
        "summary": {
            "episodes": summary.episodes,
            "steps": summary.steps,
            "final_attitude_error": _number(summary.final_attitude_error),
            "saturation_fraction": _number(summary.saturation_fraction),
            "mean_abs_td": _number(summary.mean_abs_td),
        },
        "indices": indices,
        "paths": [str(p.relative_to(trial_dir.parent)) for p in paths],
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


def _prepare_out(sweep: Sweep, out: Path, resume: bool, force: bool) -> dict:
    """The manifest to continue from: refuses a changed sweep file (unless ``force``) and a finished
    or foreign folder; ``force`` removes the previous sweep's trial folders first."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: exists and is not a directory")
    manifest = read_manifest(out) if out.exists() else None
    if manifest is not None and force:
        for trial_id in manifest["trials"]:
            if trial_id and "/" not in trial_id and (out / trial_id).is_dir():
                shutil.rmtree(out / trial_id)
        for name in (MANIFEST, REPORT):
            (out / name).unlink(missing_ok=True)
        manifest = None
    elif manifest is not None:
        if manifest.get("sweep_hash") != sweep.hash:
            raise UsageError(
                f"{out}: holds a different sweep (the sweep file changed); use another --out, or --force "
                "to delete it and start over"
            )
        if not resume:
            raise UsageError(f"{out}: holds this sweep already; --resume finishes it, --force starts over")
    elif out.exists() and any(out.iterdir()) and not force:
        raise UsageError(f"{out}: not empty and not a sweep folder; refusing to write into it (use --force)")
    out.mkdir(parents=True, exist_ok=True)
    return manifest or {"sweep_hash": sweep.hash, "sweep": sweep.canonical, "trials": {}}


def _start_ray(address: str | None, num_cpus: int | None):
    """Join ``address``, or start a local cluster on loopback sized to the machine (torn down by the
    caller). Returns the ray module."""
    try:
        import ray
    except ImportError:
        raise UsageError(INSTALL_HINT) from None
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage reports leave the machine
    common = dict(log_to_driver=False, configure_logging=True, logging_level="warning")
    if address is not None:
        ray.init(address=address, **common)
    else:
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            object_store_memory=OBJECT_STORE_BYTES,
            **common,
        )
    return ray


def run_sweep(
    sweep: Sweep,
    out: Path,
    *,
    address: str | None = None,
    resume: bool = False,
    force: bool = False,
    max_parallel: int | None = None,
    num_cpus: int | None = None,
    progress: bool = True,
    crash_first_attempt: bool = False,
) -> SweepResult:
    """Run every trial of ``sweep`` not yet finished in ``out`` as Ray tasks, write the manifest as
    they finish and the report at the end. ``num_cpus`` sizes a local cluster (default: the
    machine's); ``crash_first_attempt`` makes each trial's first attempt kill its worker (tests)."""
    t_start = time.perf_counter()
    manifest = _prepare_out(sweep, out, resume, force)
    ray = _start_ray(address, num_cpus)
    try:
        todo = []
        for trial in sweep.trials:
            record = manifest["trials"].get(trial.id)
            if record is None or verify_trial(out, record) is not None:
                todo.append(trial)
                manifest["trials"][trial.id] = _pending(trial, record)
        write_manifest(out, manifest)
        _run_tasks(ray, sweep, out, manifest, todo, max_parallel, progress, crash_first_attempt)
    finally:
        if address is None:
            ray.shutdown()
    from sweep.report import report

    with replaced_whole(out / REPORT) as tmp:
        tmp.write_text(report(sweep, manifest["trials"]))
    return SweepResult(out, manifest["trials"], [t.id for t in todo], time.perf_counter() - t_start)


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


def _run_tasks(ray, sweep, out, manifest, todo, max_parallel, progress, crash_first_attempt) -> None:
    from tqdm import tqdm

    cpus = sweep.resources.cpus_per_trial
    remote = ray.remote(num_cpus=cpus, max_retries=sweep.resources.max_retries)(run_trial)
    slots = max_parallel or max(1, int(ray.cluster_resources().get("CPU", 1)) // cpus)
    queue = list(todo)
    running: dict = {}  # object ref -> trial
    failed = 0
    bar = tqdm(total=len(todo), unit="trial", desc="sweep", disable=not progress, file=sys.stderr)
    try:
        while queue or running:
            while queue and len(running) < slots:
                trial = queue.pop(0)
                spec = trial_spec(sweep, trial, out) | {"crash_first_attempt": crash_first_attempt}
                running[remote.remote(spec)] = trial
                manifest["trials"][trial.id]["status"] = "running"
            bar.set_postfix_str(f"running {len(running)}, failed {failed}")
            done, _ = ray.wait(list(running), num_returns=1, timeout=POLL_S)
            for ref in done:
                trial = running.pop(ref)
                record = _outcome(ray, ref, out / trial.id)
                manifest["trials"][trial.id].update(record)
                failed += record["status"] == "failed"
                write_manifest(out, manifest)
                bar.update(1)
        bar.set_postfix_str(f"running 0, failed {failed}")
    finally:
        bar.close()


def _outcome(ray, ref, trial_dir: Path) -> dict:
    """The trial's record; a worker that died on every attempt is a failure with Ray's reason."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        log = trial_dir / "attempts"
        attempts = len(log.read_text().splitlines()) if log.exists() else 0
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return {"status": "failed", "reason": f"{type(exc).__name__}: {reason}", "attempts": attempts}


__all__ = ["SweepResult", "read_manifest", "run_sweep", "run_trial", "trial_spec", "verify_trial"]
