"""Loss-grid speed against this machine's arithmetic roofline, measured in the same run.

1. Measures batched-matmul throughput (FLOP/s) at the grid's own layer shapes and tanh throughput
   (elements/s) with torch on this machine: the best over several chunk sizes, outputs preallocated,
   interleaved with the grid timings (best of five each), since this machine's speed drifts.
2. Derives the roofline time of a critic-match-loss grid: per (grid point, sample) the critic does
   2·(10·64 + 64·64 + 64·1) FLOPs of matmul and 128 tanh.
3. Times ``analysis.critic_landscape`` at the default settings (51×51 grid, 2048 samples) on a
   synthetic recording and prints the achieved fraction of the roofline (target >= 60 %).
4. Times the whole ``landscape analyze`` of a recording shaped like a paper run (1,100 checkpoints
   of critic and actor, 500k steps) — target under a minute.

Run: python benchmarks/landscape_bench.py
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents.networks import layout, num_params
from analysis import GridOptions, MLPSpec, critic_landscape, critic_match_loss, evaluate_plane, grid_chunk
from analysis.recorded import spread
from analysis.run import analyse_file
from telemetry import FieldSpec, Recorder, open_recording

HIDDEN, INPUTS, SAMPLES, RES = 64, 10, 2048, 51
DT, MAX_TORQUE = 0.01, 0.5  # the paper's time step (s) and torque limit (N·m)
EPISODE_STEPS = 5000  # steps per synthetic episode
BLOCK = 5000  # steps recorded per call
RUN_STEPS, RUN_CHECKPOINTS = 500_000, 1_100  # a paper-shaped run


def best(fn, repeat=5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def machine_rates(chunk: int) -> tuple[float, float]:
    """Best-case rates: outputs into preallocated tensors, so no allocation is charged to the machine."""
    g = torch.randn(chunk, SAMPLES, HIDDEN)
    w = torch.randn(chunk, HIDDEN, HIDDEN)
    b = torch.randn(chunk, 1, HIDDEN)
    out = torch.empty(chunk, SAMPLES, HIDDEN)
    t = best(lambda: torch.baddbmm(b, g, w, out=out))
    flops = 2 * chunk * SAMPLES * HIDDEN * HIDDEN / t
    t = best(lambda: torch.tanh(g, out=out))
    return flops, g.numel() / t


def synthetic_run(path: Path, steps: int, checkpoints: int) -> None:
    rng = np.random.default_rng(0)
    config = {"task": {"dt": DT, "max_torque": MAX_TORQUE}}
    rec = Recorder(path, config=config, weights_every=max(1, steps // checkpoints))
    rec.add_step_stream(
        "train",
        [
            FieldSpec("state", (7,)),
            FieldSpec("action", (3,)),
            FieldSpec("td_target"),
            FieldSpec("td_error"),
            FieldSpec("attitude_error"),
            FieldSpec("terminal", (), "bool"),
        ],
    )
    rec.add_step_stream(
        "episodes",
        [
            FieldSpec("mean_td"),
            FieldSpec("std_td"),
            FieldSpec("mean_abs_td"),
            FieldSpec("terminated", (), "bool"),
            FieldSpec("saturation_fraction"),
            FieldSpec("final_attitude_error"),
        ],
    )
    for name in ("actor", "critic"):
        rec.add_vector_stream(name, num_params(name, HIDDEN), layout(name, HIDDEN, MAX_TORQUE))
    rec.start()
    walk = {
        n: rng.normal(scale=0.1, size=num_params(n, HIDDEN)).astype(np.float32) for n in ("actor", "critic")
    }
    for start in range(0, steps, BLOCK):
        n = min(BLOCK, steps - start)
        s = np.arange(start, start + n)
        ep = s // EPISODE_STEPS
        vals = {
            "state": rng.normal(size=(n, 7)),
            "action": rng.uniform(-MAX_TORQUE, MAX_TORQUE, (n, 3)),
            "td_target": rng.normal(size=n),
            "td_error": rng.normal(size=n),
            "attitude_error": rng.random(n),
            "terminal": np.zeros(n, bool),
        }
        rec.record_steps("train", s, ep, (s % EPISODE_STEPS) * DT, np.full(n, rec.now_ns()), vals)
        rec.record_step(
            "episodes",
            int(s[-1]),
            int(ep[-1]),
            EPISODE_STEPS * DT,
            mean_td=0.1,
            std_td=0.2,
            mean_abs_td=0.3,
            terminated=False,
            saturation_fraction=0.5,
            final_attitude_error=0.1,
        )
        for c in range(0, n, max(1, steps // checkpoints)):
            for name, w in walk.items():
                w += rng.normal(scale=0.01, size=w.size).astype(np.float32) * (1 + start / steps)
                rec.record_vector(name, int(s[c]), int(ep[c]), 0.0, w)
    rec.close()


def main() -> None:
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = tmp / "paper-shaped.mcap"
        synthetic_run(run, RUN_STEPS, RUN_CHECKPOINTS)
        with open_recording(run) as rec:
            critic_landscape(rec, GridOptions(resolution=5), samples=64)  # warm-up
            land = critic_landscape(rec, GridOptions(resolution=RES), samples=SAMPLES)
            # time the grid alone (the same call the analyzer makes), without PCA and checkpoint losses
            train = rec.scalars("train")
            idx = spread(len(train["step"]), SAMPLES)
            inputs = torch.as_tensor(
                np.concatenate([train["state"][idx], train["action"][idx]], 1), dtype=torch.float32
            )
            targets = torch.as_tensor(train["td_target"][idx], dtype=torch.float32)
            loss = critic_match_loss(MLPSpec.from_layout(rec.layouts["critic"]), inputs, targets)

            def grid():
                evaluate_plane(land.plane, land.alphas, land.betas, loss, device=torch.device("cpu"))

            # the same chunk of grid points per batched call as the analyzer (its default memory budget)
            chunk = grid_chunk(loss.point_bytes)
            # interleaved, best of each: this machine's speed drifts by tens of percent within a minute
            grid_s, flops, tanhs = math.inf, 0.0, 0.0
            for _ in range(5):
                grid_s = min(grid_s, best(grid, repeat=1))
                # the machine's best over chunk sizes, so a cache-friendlier chunk would not beat the roofline
                for c in sorted({1, 4, 8, 16, chunk}):
                    f, t = machine_rates(c)
                    flops, tanhs = max(flops, f), max(tanhs, t)
        evals = RES * RES * SAMPLES
        matmul_flops = 2 * (INPUTS * HIDDEN + HIDDEN * HIDDEN + HIDDEN)
        roof = evals * matmul_flops / flops + evals * 2 * HIDDEN / tanhs
        print(
            f"machine, best at the grid's layer shapes (1-{chunk} grid points x {SAMPLES} samples per call, "
            f"2 threads): batched matmul {flops / 1e9:.1f} GFLOP/s, tanh {tanhs / 1e6:.0f} M/s"
        )
        print(
            f"grid {RES}x{RES} x {SAMPLES} samples = {evals / 1e6:.1f} M critic evaluations: {grid_s:.2f} s "
            f"({evals / grid_s / 1e6:.2f} M evals/s)"
        )
        print(f"roofline {roof:.2f} s -> achieved {roof / grid_s:.0%} of the roofline (target >= 60%)")
        assert np.isfinite(land.values).all()
        t0 = time.perf_counter()
        analyse_file(run, tmp / "out.rrd")
        print(
            f"landscape analyze of a paper-shaped run ({RUN_STEPS:,} steps, "
            f"{RUN_CHECKPOINTS:,} checkpoints): "
            f"{time.perf_counter() - t0:.1f} s (target < 60 s)"
        )


if __name__ == "__main__":
    main()
