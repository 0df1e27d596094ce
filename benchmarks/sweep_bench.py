"""What a sweep on Ray costs and gains: the same 8 trials run one after another in this process, and
as `landscape sweep` on a local Ray cluster with 1 and with 2 workers (CPUs), one trial per task and
in lockstep groups, in one invocation.

The trials: 2 variants (target, stabilized) × 2 critic learning rates × 2 seeds, each trained for
``--episodes`` × ``--steps`` and analysed (21×21 grids, 512 samples, 128 probes), exactly as
``landscape.sweep.run_trial`` runs them in a worker. First the learner alone: agent-steps/s of K = 1, 2,
4, 8 agents trained in one lockstep on one thread (as a worker trains a group:
``landscape.sweep.train_lockstep``,
``--rate-steps`` steps after a warm-up, the median of 3 interleaved rounds), the measurement behind
``[resources] lockstep``'s default. Then prints, for each way of running the trials, the wall time
and the throughput in agent-steps per second (training steps of all trials / wall time, analysis
included), the scaling ratio 2 workers / 1 worker (target: ≥ 1.7×) end to end and over the
trials' span (first start to last end, from the manifest: without Ray's start, its workers' imports
and its stop), the ratio lockstep / one trial per task (groups by the default rule,
``landscape.sweep.lockstep_size``), Ray's fixed cost per
sweep (starting and stopping the local cluster: a `--resume` of the finished sweep, which runs no
trial) and the per-trial overhead ((1-worker sweep − fixed cost − sequential) / trials; target < 1 s).

Run: python benchmarks/sweep_bench.py [--episodes N] [--steps N] [--rate-steps N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from landscape.sweep import lockstep_size, run_sweep, run_trial, train_lockstep, trial_spec
from landscape.sweep_file import LOCKSTEP, parse_sweep

#: Lockstep sizes whose learner throughput is measured.
KS = (1, 2, 4, 8)
#: Steps before a lockstep rate is timed (start-up, the recorders' first chunks).
WARMUP = 200


def sweep_file(episodes: int, steps: int, lockstep: int = LOCKSTEP) -> dict:
    return {
        "variants": ["target", "stabilized"],
        "seeds": [0, 1],
        "train": {"episodes": episodes, "steps": steps, "rrd": False},
        "analysis": {"resolution": 21, "samples": 512, "probes": 128},
        "grid": {"critic_lr": [1e-3, 3e-3]},
        "resources": {"cpus_per_trial": 1, "lockstep": lockstep},
    }


def lockstep_rate(sweep, k: int, steps: int, out: Path) -> float:
    """Agent-steps/s of ``k`` of the sweep's trials (cycled, each with its own seed) in one lockstep,
    over ``steps`` lockstep steps after :data:`WARMUP`, with no episode ending the run early."""
    from agents.train import AgentSpec

    trials = sweep.trials
    agents = [AgentSpec(trials[i % len(trials)].configuration.config, i, out / f"{i}.mcap") for i in range(k)]
    train = trial_spec(sweep, trials[0], out)["train"] | {"episodes": 10**6}
    marks = {}

    def on_step(step: int) -> None:
        if step in (WARMUP, WARMUP + steps):
            marks[step] = time.perf_counter()

    train_lockstep(agents, train, on_step=on_step, step_limit=WARMUP + steps, evaluate=False)
    return k * steps / (marks[WARMUP + steps] - marks[WARMUP])


def lockstep_rates(sweep, steps: int, out: Path, rounds: int = 3) -> dict[int, float]:
    """The median agent-steps/s of each K in :data:`KS`, rounds interleaved (the machine drifts), on
    one thread as a worker of 1 CPU runs."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    rates: dict[int, list[float]] = {k: [] for k in KS}
    with threadpool_limits(1):
        for r in range(rounds):
            for k in KS:
                rates[k].append(lockstep_rate(sweep, k, steps, out / f"{r}-{k}"))
    return {k: statistics.median(v) for k, v in rates.items()}


def agent_steps(out: Path) -> int:
    manifest = json.loads((out / "manifest.json").read_text())
    return sum(t["summary"]["steps"] for t in manifest["trials"].values())


def trial_span(out: Path) -> float:
    """From the first trial's start to the last one's end, as the manifest records them: the sweep
    without starting Ray, its workers (importing torch and loading the compiled kernels) and stopping."""
    trials = json.loads((out / "manifest.json").read_text())["trials"].values()
    return max(t["finished"] for t in trials) - min(t["started"] for t in trials)


def first_start(out: Path) -> float:
    """When the first trial started (the manifest's wall clock, ``time.time()``)."""
    return min(t["started"] for t in json.loads((out / "manifest.json").read_text())["trials"].values())


def training_share(out: Path) -> float:
    """Training's share of the time the tasks spent (a group's training counted once)."""
    trials = json.loads((out / "manifest.json").read_text())["trials"].values()
    train = {tuple(t["lockstep_with"]): t["timings"]["train_s"] for t in trials}
    analysis = sum(t["timings"]["analysis_s"] for t in trials)
    return sum(train.values()) / (sum(train.values()) + analysis)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rate-steps", type=int, default=2000, help="timed steps per lockstep rate")
    args = parser.parse_args()
    sweeps = {  # one trial per task, and lockstep groups by the default rule
        "one trial per task": parse_sweep(sweep_file(args.episodes, args.steps, lockstep=1)),
        "lockstep": parse_sweep(sweep_file(args.episodes, args.steps)),
    }
    sweep = sweeps["one trial per task"]
    trials = sweep.trials
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_trial(trial_spec(sweep, trials[0], tmp / "warm-up"))  # compile and cache the kernels first
        rates = lockstep_rates(sweep, args.rate_steps, tmp / "rates")
        t0 = time.perf_counter()
        steps = 0
        for trial in trials:
            record = run_trial(trial_spec(sweep, trial, tmp / "sequential"))
            assert record["status"] == "finished", record
            steps += record["summary"]["steps"]
        sequential = time.perf_counter() - t0
        walls, spans, shares, startups = {}, {}, {}, {}
        for workers in (1, 2):  # each a fresh local cluster of that many CPUs
            for mode, each in sweeps.items():  # side by side: the machine drifts
                out = tmp / f"sweep-{mode}-{workers}"
                t0, started = time.perf_counter(), time.time()
                result = run_sweep(each, out, num_cpus=workers, progress=False)
                walls[workers, mode] = time.perf_counter() - t0
                startups[workers, mode] = first_start(out) - started
                assert all(r["status"] == "finished" for r in result.records.values())
                assert agent_steps(out) == steps
                spans[workers, mode] = trial_span(out)
                shares[workers, mode] = training_share(out)
        t0 = time.perf_counter()
        run_sweep(sweep, tmp / "sweep-one trial per task-2", resume=True, num_cpus=2, progress=False)
        fixed = time.perf_counter() - t0  # nothing to run
    n = len(trials)
    print(f"learner alone, K agents in one lockstep on 1 thread ({args.rate_steps} steps, median of 3):")
    for k, rate in rates.items():
        print(f"  K = {k}: {rate:,.0f} agent-steps/s = {rate / rates[1]:.2f}x K = 1")
    print(
        f"{n} trials (2 variants x 2 critic_lr x 2 seeds, {args.episodes} episodes x {args.steps} steps, "
        f"analysed at 21x21), {steps:,} agent-steps in all:"
    )
    print(f"  one after another in one process: {sequential:.1f} s ({steps / sequential:,.0f} agent-steps/s)")
    for (workers, mode), wall in walls.items():
        size = lockstep_size(sweeps[mode], n, workers)
        print(
            f"  landscape sweep, {mode} (groups of {size}), {workers} worker(s): {wall:.1f} s "
            f"({steps / wall:,.0f} agent-steps/s); first trial's start to last trial's end "
            f"{spans[workers, mode]:.1f} s, training {shares[workers, mode]:.0%} of the tasks' time; "
            f"from the command's start to the first trial's {startups[workers, mode]:.1f} s"
        )
    for mode in sweeps:
        w1, w2 = walls[1, mode], walls[2, mode]
        print(
            f"  scaling 2 workers / 1 worker, {mode}: {w1 / w2:.2f}x (target >= 1.7x); without Ray's "
            f"fixed cost (below): {(w1 - fixed) / (w2 - fixed):.2f}x; of the trials' span alone: "
            f"{spans[1, mode] / spans[2, mode]:.2f}x"
        )
    for workers in (1, 2):
        one, lock = walls[workers, "one trial per task"], walls[workers, "lockstep"]
        print(
            f"  lockstep / one trial per task, {workers} worker(s): {one / lock:.2f}x end to end; of the "
            f"trials' span: {spans[workers, 'one trial per task'] / spans[workers, 'lockstep']:.2f}x"
        )
    print(
        f"  Ray's fixed cost per sweep (start + stop, a --resume with nothing to run): {fixed:.1f} s; "
        f"per-trial overhead (1-worker sweep - fixed - sequential) / {n}: "
        f"{(walls[1, 'one trial per task'] - fixed - sequential) / n:.2f} s (target < 1 s)"
    )
    print("  (the machine's other load moves every number; compare the ratios of one invocation)")


if __name__ == "__main__":
    main()
