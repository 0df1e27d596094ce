"""What a sweep on Ray costs and gains: the same 8 trials run one after another in this process, and
as `landscape sweep` on a local Ray cluster with 1 and with 2 workers (CPUs), in one invocation.

The trials: 2 variants (target, stabilized) × 2 critic learning rates × 2 seeds, each trained for
``--episodes`` × ``--steps`` and analysed (21×21 grids, 512 samples, 128 probes), exactly as
``sweep.run.run_trial`` runs them in a worker. Prints, for each way of running them, the wall time
and the throughput in agent-steps per second (training steps of all trials / wall time, analysis
included), the scaling ratio 2 workers / 1 worker (issue #14's target: ≥ 1.7×) end to end and over the
trials' span (first start to last end, from the manifest: without Ray's start, its workers' imports
and its stop), Ray's fixed cost per
sweep (starting and stopping the local cluster: a `--resume` of the finished sweep, which runs no
trial) and the per-trial overhead ((1-worker sweep − fixed cost − sequential) / trials; target < 1 s).

Run: python benchmarks/sweep_bench.py [--episodes N] [--steps N]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from sweep.config import parse_sweep
from sweep.run import run_sweep, run_trial, trial_spec


def sweep_file(episodes: int, steps: int) -> dict:
    return {
        "variants": ["target", "stabilized"],
        "seeds": [0, 1],
        "train": {"episodes": episodes, "steps": steps, "rrd": False},
        "analysis": {"resolution": 21, "samples": 512, "probes": 128},
        "grid": {"critic_lr": [1e-3, 3e-3]},
        "resources": {"cpus_per_trial": 1},
    }


def agent_steps(out: Path) -> int:
    manifest = json.loads((out / "manifest.json").read_text())
    return sum(t["summary"]["steps"] for t in manifest["trials"].values())


def trial_span(out: Path) -> float:
    """From the first trial's start to the last one's end, as the manifest records them: the sweep
    without starting Ray, its workers (importing torch and loading the compiled kernels) and stopping."""
    trials = json.loads((out / "manifest.json").read_text())["trials"].values()
    return max(t["finished"] for t in trials) - min(t["started"] for t in trials)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    sweep = parse_sweep(sweep_file(args.episodes, args.steps))
    trials = sweep.trials
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_trial(trial_spec(sweep, trials[0], tmp / "warm-up"))  # compile and cache the kernels first
        t0 = time.perf_counter()
        steps = 0
        for trial in trials:
            record = run_trial(trial_spec(sweep, trial, tmp / "sequential"))
            assert record["status"] == "finished", record
            steps += record["summary"]["steps"]
        sequential = time.perf_counter() - t0
        walls, spans = {}, {}
        for workers in (1, 2):  # each a fresh local cluster of that many CPUs
            out = tmp / f"sweep-{workers}"
            t0 = time.perf_counter()
            result = run_sweep(sweep, out, num_cpus=workers, progress=False)
            walls[workers] = time.perf_counter() - t0
            assert all(r["status"] == "finished" for r in result.records.values())
            assert agent_steps(out) == steps
            spans[workers] = trial_span(out)
        t0 = time.perf_counter()
        run_sweep(sweep, tmp / "sweep-2", resume=True, num_cpus=2, progress=False)  # nothing to run
        fixed = time.perf_counter() - t0
    n = len(trials)
    print(
        f"{n} trials (2 variants x 2 critic_lr x 2 seeds, {args.episodes} episodes x {args.steps} steps, "
        f"analysed at 21x21), {steps:,} agent-steps in all:"
    )
    print(f"  one after another in one process: {sequential:.1f} s ({steps / sequential:,.0f} agent-steps/s)")
    for workers, wall in walls.items():
        print(
            f"  landscape sweep, {workers} worker(s): {wall:.1f} s ({steps / wall:,.0f} agent-steps/s); "
            f"first trial's start to last trial's end {spans[workers]:.1f} s"
        )
    print(
        f"  scaling 2 workers / 1 worker: {walls[1] / walls[2]:.2f}x (target >= 1.7x); without Ray's fixed "
        f"cost (below): {(walls[1] - fixed) / (walls[2] - fixed):.2f}x; of the trials' span alone: "
        f"{spans[1] / spans[2]:.2f}x"
    )
    print(
        f"  Ray's fixed cost per sweep (start + stop, a --resume with nothing to run): {fixed:.1f} s; "
        f"per-trial overhead (1-worker sweep - fixed - sequential) / {n}: "
        f"{(walls[1] - fixed - sequential) / n:.2f} s (target < 1 s)"
    )


if __name__ == "__main__":
    main()
