"""Training speed in one invocation: the straightforward loops (agents.reference: autograd + Adam for
ADHDP, plain LSTD for ``remedy``, no telemetry), the trainer's Python loop (one step at a time:
the learner's compiled update, the simulator and acting in numpy/Python) and its compiled pass
(agents.block: act, simulate, learn and record a block of steps in one compiled call).

The trainer records at default granularity (scalars every step, weights every 500 steps and at
episode ends), MCAP + .rrd unless said otherwise. Steady-state rates: the first steps (start-up,
compile) are not timed. Each rate is the mean of two runs, the baseline's measured before and after.

The recorder's share of a step: 1 − (recorded rate / the rate with the recorders' calls no-ops).

Targets: one agent >= 60x the autograd loop; 8 agents in lockstep >= 5x the Python loop; the
recorder <= 15 % of a step.
Run: python benchmarks/train_bench.py [--steps N] [--k 8]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents.config import VARIANTS
from agents.reference import ReferenceADHDP, ReferenceQuadraticLSTD
from agents.train import output_paths, train_agents
from dynamics import SpacecraftAttitudeEnv

WARMUP = 500


def baseline(variant: str, steps: int) -> float:
    """Steps/s of the straightforward loop of ``variant``'s learner."""
    config = VARIANTS[variant]
    reference = ReferenceQuadraticLSTD if config.quadratic else ReferenceADHDP
    agent, env = reference(config, 0), SpacecraftAttitudeEnv()
    x, _ = env.reset()
    for step in range(steps + WARMUP):
        if step == WARMUP:
            t0 = time.perf_counter()
        u, _ = agent.act(x, step)
        x_next, _, terminated, truncated, info = env.step(u)
        agent.step(x, info["applied_torque"], info["cost"], x_next, terminated, step)
        x = env.reset()[0] if terminated or truncated else x_next
    return steps / (time.perf_counter() - t0)


def trainer(variant: str, steps: int, k: int, out: Path, *, compiled: bool, rrd: bool = True) -> float:
    """Agent-steps/s of ``agents.train`` with K ``variant`` agents in lockstep."""
    marks: list[tuple[int, float]] = []

    def on_step(step: int) -> None:  # after each block (each step in Python)
        if step >= WARMUP and (not marks or step >= WARMUP + steps):
            marks.append((step, time.perf_counter()))

    agents = output_paths(out, [VARIANTS[variant]], list(range(k)))
    train_agents(agents, episodes=10**6, steps=5000, weights_every=500, rrd=rrd, progress=False,
                 on_step=on_step, step_limit=WARMUP + steps + 600, compiled=compiled, force=True)  # fmt: skip
    (s0, t0), (s1, t1) = marks[0], marks[1]
    return k * (s1 - s0) / (t1 - t0)


def unrecorded(variant: str, steps: int, k: int, out: Path, *, rrd: bool = True) -> float:
    """:func:`trainer`'s compiled pass with the recorders' step and vector calls doing nothing (the
    pass still fills its block buffers): the rest of a training step, for the recorder's share."""
    from telemetry.recorder import Recorder

    kept = Recorder.record_steps, Recorder.record_vector
    Recorder.record_steps = Recorder.record_vector = lambda *args, **kwargs: None
    try:
        return trainer(variant, steps, k, out, compiled=True, rrd=rrd)
    finally:
        Recorder.record_steps, Recorder.record_vector = kept


def _twice(fn, *args, **kwargs) -> tuple[float, float]:
    return fn(*args, **kwargs), fn(*args, **kwargs)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--k", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    n, k = args.steps, args.k
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        rates = {}
        for variant in ("target", "remedy"):
            first = baseline(variant, n // 2)
            rates[variant, "compiled"] = _twice(trainer, variant, n, 1, out / "c", compiled=True)
            rates[variant, "python"] = _twice(trainer, variant, n // 2, 1, out / "p", compiled=False)
            rates[variant, "baseline"] = (first, baseline(variant, n // 2))
        rates["mcap"] = _twice(trainer, "target", n, 1, out / "m", compiled=True, rrd=False)
        rates["unrecorded"] = _twice(unrecorded, "target", n, 1, out / "u")
        for variant in ("target", "remedy"):
            rates[variant, f"{k} compiled"] = _twice(trainer, variant, n, k, out / "kc", compiled=True)
            rates[variant, f"{k} python"] = _twice(trainer, variant, n // 4, k, out / "kp", compiled=False)
    mean = {key: float(np.mean(v)) for key, v in rates.items()}

    def line(label: str, key, against=None, unit="steps/s") -> None:
        runs = ", ".join(f"{r:,.0f}" for r in rates[key])
        ratio = ""
        if against is not None:
            name = against if isinstance(against, str) else " ".join(against)
            ratio = f" = {mean[key] / mean[against]:.1f}x {name}"
        print(f"{label:<44} {mean[key]:>9,.0f} {unit}{ratio}  (runs: {runs})")

    for variant in ("target", "remedy"):
        line(f"{variant}: reference loop (no telemetry)", (variant, "baseline"))
        line(f"{variant}: trainer, Python loop, MCAP+rrd", (variant, "python"), (variant, "baseline"))
        line(f"{variant}: trainer, compiled pass, MCAP+rrd", (variant, "compiled"), (variant, "baseline"))
        print(f"{'':<44} compiled / Python loop = {mean[variant, 'compiled'] / mean[variant, 'python']:.1f}x")
    line("target: compiled pass, MCAP only", "mcap", ("target", "compiled"))
    line("target: compiled pass, recorder calls no-ops", "unrecorded", ("target", "compiled"))
    for label, key in (("MCAP+rrd", ("target", "compiled")), ("MCAP only", "mcap")):
        share = 1.0 - mean[key] / mean["unrecorded"]  # of a recorded step's time
        print(f"{'':<44} the recorder's share of a step, {label}: {share:.0%} (target <= 15%)")
    for variant in ("target", "remedy"):
        python, compiled = (variant, f"{k} python"), (variant, f"{k} compiled")
        line(f"{k} {variant} agents: Python loop, MCAP+rrd", python, unit="agent-steps/s")
        line(f"{k} {variant} agents: compiled pass, MCAP+rrd", compiled, python, unit="agent-steps/s")
    print("targets: one agent >= 60x its reference loop; 8 agents >= 5x the Python loop")


if __name__ == "__main__":
    main()
