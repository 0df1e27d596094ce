"""The true-cost surface (``landscape analyze --truth``): every grid point × probe state flown as one
batch in the compiled simulator, against a plain loop that flies each grid point's probes with
``dynamics.SpacecraftBatch`` (numpy's batched RK4) and the actor in numpy, in the same invocation.

    python benchmarks/truth_bench.py [--resolution 51] [--probes 64] [--baseline-points 6]

Prints the batched surface's wall time, both rates in flight-steps per second (one spacecraft, one
step) and their ratio. The recording is a short ``target`` run trained here.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents.config import VARIANTS
from agents.train import AgentSpec, train_agents
from analysis.grids import GridOptions, actor_landscape
from analysis.recorded import checkpoints
from analysis.truth import Judge, truth_landscape
from dynamics import SpacecraftBatch
from telemetry import open_recording


def numpy_actor(spec, flat: np.ndarray):
    """The recorded tanh MLP as plain numpy (float64)."""
    layers, offset = [], 0
    for i, o in zip(spec.sizes[:-1], spec.sizes[1:]):
        w = flat[offset : offset + o * i].reshape(o, i)
        offset += o * i
        layers.append((w, flat[offset : offset + o]))
        offset += o

    def act(x: np.ndarray) -> np.ndarray:
        h = x * spec.input_scale
        for n, (w, b) in enumerate(layers):
            h = h @ w.T + b
            if n < len(layers) - 1 or spec.output_activation == "tanh":
                h = np.tanh(h)
        return h * spec.output_scale

    return act


def baseline(judge: Judge, weights: np.ndarray) -> tuple[float, int]:
    """Each grid point's flights from all probes with SpacecraftBatch, one point after another."""
    task = judge.task
    steps = 0
    t0 = time.perf_counter()
    for row in weights:
        act = numpy_actor(judge.actor, row.astype(np.float64))
        env = SpacecraftBatch(len(judge.starts), task)
        x = env.reset(judge.starts[:, :4], judge.starts[:, 4:])
        for _ in range(judge.horizon):
            env.done[:] = False  # every row flies the whole horizon, as the nominal count says
            x, *_ = env.step(act(x))
            steps += len(x)
    return time.perf_counter() - t0, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--resolution", type=int, default=51)
    p.add_argument("--probes", type=int, default=64)
    p.add_argument("--baseline-points", type=int, default=6, help="grid points the plain loop flies")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "target.mcap"
        train_agents([AgentSpec(VARIANTS["target"], 0, path)], episodes=8, steps=2000, rrd=False,
                     progress=False)  # fmt: skip
        with open_recording(path) as rec:
            actor = actor_landscape(rec, GridOptions(resolution=args.resolution))
            judge = Judge.read(rec, args.probes, None)
            points = args.resolution**2
            t0 = time.perf_counter()
            truth = truth_landscape(rec, actor, probes=args.probes)
            batched = time.perf_counter() - t0
            ckpt = checkpoints(rec, "actor")
        flown = points * args.probes * truth.horizon  # nominal: a terminated flight stops early
        grid = actor.plane.points(actor.alphas[: args.baseline_points], actor.betas[: args.baseline_points])
        base_s, base_steps = baseline(judge, grid)
        print(f"a target run: horizon {truth.horizon} steps, {len(ckpt.steps)} actor checkpoints, "
              f"torch threads {torch.get_num_threads()}")  # fmt: skip
        print(f"truth surface {args.resolution} x {args.resolution} x {args.probes} probes (with the "
              f"critic's view, the checkpoints' truth and the gradient cosine): {batched:.1f} s")  # fmt: skip
        batched_rate = flown / batched
        base_rate = base_steps / base_s
        print(f"  batched, compiled:     {batched_rate:,.0f} flight-steps/s (nominal {flown:,} steps)")
        print(f"  plain loop (numpy RK4, {args.baseline_points} points): {base_rate:,.0f} flight-steps/s")
        print(f"  ratio: {batched_rate / base_rate:.1f}x")
        print(f"  the plain loop would take {flown / base_rate:.0f} s for the grid")


if __name__ == "__main__":
    main()
