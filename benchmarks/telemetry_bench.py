"""Telemetry benchmarks; every number is a ratio against a baseline run in this same process.

1. Recorder cost on the training thread at default granularity: a synthetic ~100 µs training step
   (numpy work) with recording off vs on (MCAP + .rrd), wall time and the training thread's own CPU
   time, best of 16 short interleaved runs each. Target: overhead ≤ 10 % of the step.
2. Every-step weights (two 5,000-float vectors per step) to MCAP: steps/s (target ≥ 10k) and
   bytes/step, against plain writes of the same bytes to a new file on the same disk in the same run
   (on these VMs a new file's pages cost more than the encoding; a second run reuses freed memory).
3. Read throughput: vectors into numpy; scalars alone from the every-step-weights run vs from a
   scalars-only run of the same length (target ≤ ~2x).

Run: python benchmarks/telemetry_bench.py [--steps N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from agents.train import TRAIN_FIELDS
from telemetry import Recorder, open_recording

FIELDS = TRAIN_FIELDS  # exactly what training records per step
DIM = 5000


STEP_VALUES = dict(
    state=np.zeros(7),
    action=np.zeros(3),
    noise=np.zeros(3),
    cost=1.0,
    scaled_cost=0.1,
    td_error=0.5,
    td_target=0.3,
    critic_value=0.2,
    attitude_error=0.1,
    terminal=False,
    actor_updated=False,
)


def record_one_step(rec: Recorder, step: int) -> None:
    rec.record_step("train", step, step // 5000, (step % 5000) * 0.01, **STEP_VALUES)


def fake_step(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """~100 µs of numpy work standing in for one training step."""
    for _ in range(30):
        a = np.tanh(a @ b)
    return a


def training_loop(steps: int, recorder: Recorder | None, weights: np.ndarray) -> tuple[float, float]:
    """Wall seconds and the training thread's own CPU seconds of ``steps`` steps."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(8, 64)), rng.normal(size=(64, 64)) / 8
    t0, c0 = time.perf_counter(), time.thread_time()
    for s in range(steps):
        a = fake_step(a, b)
        if recorder is not None:
            record_one_step(recorder, s)
            if recorder.wants_vector(s, (s % 5000) == 4999):
                recorder.record_vector("actor", s, s // 5000, 0.0, weights)
                recorder.record_vector("critic", s, s // 5000, 0.0, weights)
    return time.perf_counter() - t0, time.thread_time() - c0


STEP_BYTES = 2 * 4 * DIM + 205  # two vectors and one step record, as they land in the MCAP (measured)


def raw_write_seconds(path: Path, nbytes: int) -> float:
    """Plain 4 MB writes of ``nbytes`` to a new file: what this disk allows, measured now."""
    block = np.random.default_rng(2).bytes(4 * 2**20)
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for _ in range(0, nbytes, len(block)):
            f.write(block)
        f.flush()
    return time.perf_counter() - t0


def every_step_weights(
    path: Path, n: int, weights: np.ndarray, drift: np.ndarray
) -> tuple[float, int, float]:
    """Steps/s, file size and producer wait of ``n`` steps recording both vectors at every step."""
    rec = make_recorder(path, 1, rrd=False)
    t0 = time.perf_counter()
    for s in range(n):
        record_one_step(rec, s)
        weights += drift[s % 64]  # every weight drifts a little each step, as in training
        rec.record_vector("actor", s, 0, 0.0, weights)
        rec.record_vector("critic", s, 0, 0.0, weights[::-1])
    rec.close()
    return n / (time.perf_counter() - t0), path.stat().st_size, rec.producer_wait_s


def make_recorder(path: Path, weights_every: int, rrd: bool) -> Recorder:
    rec = Recorder(path, rrd_path=path.with_suffix(".rrd") if rrd else None, weights_every=weights_every)
    rec.add_step_stream("train", FIELDS)
    rec.add_vector_stream("actor", DIM)
    rec.add_vector_stream("critic", DIM)
    return rec.start()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=20000)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    weights = rng.normal(size=DIM).astype(np.float32)
    drift = rng.normal(scale=1e-4, size=(64, DIM)).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # 1. overhead at default granularity: many short interleaved off/on runs, best of each, as
        # this machine's noise (+-30 % between runs) is larger than the effect
        runs = {"off": [], "on": []}
        pairs, steps = 16, max(args.steps // 4, 1000)
        for i in range(pairs):
            runs["off"].append(training_loop(steps, None, weights))
            rec = make_recorder(tmp / f"default{i}.mcap", 500, rrd=True)
            runs["on"].append(training_loop(steps, rec, weights))
            rec.close()
        (off_wall, off_cpu), (on_wall, on_cpu) = (
            np.min(runs[k], axis=0) / steps * 1e6 for k in ("off", "on")
        )
        print(
            f"[1] step {off_wall:.1f} us off, {on_wall:.1f} us on (best of {pairs} interleaved runs each): "
            f"recorder overhead {on_wall - off_wall:.1f} us/step = {(on_wall - off_wall) / off_wall:.1%} of "
            f"the step (target <= 10%); training-thread CPU {on_cpu - off_cpu:.1f} us/step = "
            f"{(on_cpu - off_cpu) / off_cpu:.1%}"
        )

        # 2. every-step weights to MCAP, against plain file writes of the same bytes in the same run
        n = args.steps
        raw_s = raw_write_seconds(tmp / "raw.bin", n * STEP_BYTES)
        ceiling = n / raw_s
        print(
            f"[2] this disk: plain writes of {n * STEP_BYTES / 1e6:,.0f} MB to a new file: "
            f"{n * STEP_BYTES / raw_s / 1e6:,.0f} MB/s, a ceiling of {ceiling:,.0f} steps/s at "
            f"{STEP_BYTES:,} bytes/step"
        )
        for path, attempt in (
            (tmp / "every.mcap", "new file"),
            (tmp / "every-2.mcap", "new file after deleting the plain one (its memory reused)"),
        ):
            rate, size, waited = every_step_weights(path, n, weights, drift)
            print(
                f"    every-step weights to MCAP, {attempt}: {rate:,.0f} steps/s sustained = "
                f"{rate / ceiling:.0%} of the plain-write ceiling (target >= 10,000), "
                f"{size / n:,.0f} bytes/step, producer waited {waited:.2f} s"
            )
            (tmp / "raw.bin").unlink(missing_ok=True)

        # 3. read throughput
        rec = make_recorder(tmp / "scalars.mcap", 10**9, rrd=False)
        for s in range(n):
            record_one_step(rec, s)
        rec.close()
        with open_recording(tmp / "every.mcap") as r:
            t0 = time.perf_counter()
            _, matrix = r.vectors("actor")
            vec_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            r.scalars("train")
            scalars_heavy = time.perf_counter() - t0
        with open_recording(tmp / "scalars.mcap") as r:
            t0 = time.perf_counter()
            r.scalars("train")
            scalars_light = time.perf_counter() - t0
        print(
            f"[3] vectors: {len(matrix) / vec_s:,.0f} vectors/s "
            f"({matrix.nbytes / vec_s / 1e6:,.0f} MB/s) into numpy"
        )
        print(
            f"    scalars from the every-step-weights run: {scalars_heavy * 1e3:.1f} ms vs "
            f"{scalars_light * 1e3:.1f} ms scalars-only = {scalars_heavy / scalars_light:.2f}x "
            "(target <= ~2x)"
        )


if __name__ == "__main__":
    main()
