"""Long recordings in bounded memory: peak RSS and time of `landscape analyze` and `landscape inspect`
on synthetic trainer recordings of 0.2, 2 and 20 million steps.

Each recording is written by the Recorder (``record_steps`` blocks, the trainer's ``train`` and
``episodes`` streams, actor and critic MLP checkpoints with the trainer's layouts), with the same
number of checkpoints whatever its length, so that what grows is the per-step data alone. Each
command runs as a subprocess; its peak RSS is ``ru_maxrss`` of a wrapper's only child. Printed per
size: the file's size, peak RSS, wall time and read rate, and the ratios of RSS and of time per byte
to the smallest run's (RSS flat and time per byte flat mean bounded memory and linear time).

Run: python benchmarks/long_recording_bench.py [--steps 200000 2000000 20000000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agents.networks import layout
from agents.train import EPISODE_FIELDS, TRAIN_FIELDS
from telemetry import Recorder

#: Rows handed to the recorder at once.
BLOCK = 2**16
#: Checkpoints per network, whatever the run's length.
CHECKPOINTS = 200
EPISODE_STEPS = 1000
DT, MAX_TORQUE, HIDDEN = 0.01, 0.1, 64


def synthetic_run(
    path: Path, steps: int, *, checkpoints: int = CHECKPOINTS, seed: int = 0, episodes: bool = True
) -> Path:
    """A trainer-shaped recording of ``steps`` steps at ``path``: episodes of EPISODE_STEPS steps
    (summarised in the ``episodes`` stream unless ``episodes`` is False), ``checkpoints`` weight
    vectors per network spread over the run (the last at its last step)."""
    rng = np.random.default_rng(seed)
    config = {"task": {"dt": DT, "max_torque": MAX_TORQUE}, "saturation_threshold": 0.95,
              "agent": {"gamma": 0.9}, "synthetic": True}  # fmt: skip
    rec = Recorder(
        path, config=config, seed=seed, extra_metadata={"variant": "synthetic", "producer": "agents.train"}
    )
    rec.add_step_stream("train", TRAIN_FIELDS)
    if episodes:
        rec.add_step_stream("episodes", EPISODE_FIELDS)
    layouts = {name: layout(name, HIDDEN, MAX_TORQUE) for name in ("actor", "critic")}
    for name, entry in layouts.items():
        rec.add_vector_stream(name, entry["dim"], entry)
    rec.start()
    start = {name: rng.normal(size=entry["dim"]).astype(np.float32) * 0.3 for name, entry in layouts.items()}
    drift = {
        name: rng.normal(size=(2, entry["dim"])).astype(np.float32) * 0.05 for name, entry in layouts.items()
    }
    at = set(np.linspace(0, steps - 1, checkpoints).round().astype(np.int64).tolist())
    for first in range(0, steps, BLOCK):
        step = np.arange(first, min(steps, first + BLOCK), dtype=np.int64)
        n, t = len(step), step / steps
        episode, within = step // EPISODE_STEPS, step % EPISODE_STEPS
        quaternion = np.stack([np.cos(t), np.sin(t), 0.1 * np.sin(3 * t), 0.1 * np.cos(5 * t)], axis=1)
        state = np.concatenate([quaternion, 0.01 * rng.normal(size=(n, 3))], axis=1)
        td = np.exp(-3 * t) * np.sin(step * 0.01) + 0.01 * rng.normal(size=n)
        values = {
            "state": state,
            "action": MAX_TORQUE * np.tanh(rng.normal(size=(n, 3))),
            "noise": 0.01 * rng.normal(size=(n, 3)),
            "cost": 1 + td**2,
            "scaled_cost": 0.1 * (1 + td**2),
            "td_error": td,
            "td_target": 1 - td,
            "critic_value": 1 - 2 * td,
            "attitude_error": np.abs(quaternion[:, 1]),
            "terminal": within == EPISODE_STEPS - 1,
            "actor_updated": within % 2 == 0,
        }
        rec.record_steps("train", step, episode, within * DT, np.full(n, rec.now_ns()), values)
        for s in step[within == EPISODE_STEPS - 1].tolist() if episodes else ():
            summary = dict(steps=EPISODE_STEPS, total_cost=1.0, terminated=False, final_attitude_error=0.01,
                           saturation_fraction=0.0, mean_abs_td=0.1, mean_td=0.0, std_td=0.1)  # fmt: skip
            rec.record_step("episodes", s, s // EPISODE_STEPS, (EPISODE_STEPS - 1) * DT, **summary)
        for s in sorted(at & set(range(first, first + n))):
            u = s / max(1, steps - 1)
            for name in layouts:
                w = start[name] + np.cos(3 * u) * drift[name][0] + u * drift[name][1]
                rec.record_vector(name, s, s // EPISODE_STEPS, (s % EPISODE_STEPS) * DT, w)
    rec.close()
    return path


_WRAPPER = (
    "import resource, subprocess, sys, time\n"
    "t0 = time.perf_counter()\n"
    "done = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
    "print(time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    "sys.stderr.write(done.stderr)\n"
    "sys.exit(done.returncode)\n"
)


def measured(*command: str) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB) of ``landscape COMMAND`` in a subprocess."""
    done = subprocess.run([sys.executable, "-c", _WRAPPER, sys.executable, "-m", "landscape.cli", *command],
                          capture_output=True, text=True)  # fmt: skip
    if done.returncode:
        raise SystemExit(f"landscape {' '.join(command)} failed: {done.stderr.strip()[-2000:]}")
    seconds, rss_kb = done.stdout.split()
    return float(seconds), int(rss_kb) / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, nargs="+", default=[200_000, 2_000_000, 20_000_000])
    parser.add_argument("--keep", type=Path, default=None, help="write the recordings here and keep them")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        rows = []
        for steps in args.steps:
            path = folder / f"synthetic-{steps}.mcap"
            if not path.exists():
                t0 = time.perf_counter()
                synthetic_run(path, steps)
                took = time.perf_counter() - t0
                print(f"wrote {path.name}: {path.stat().st_size / 1e6:.0f} MB in {took:.1f} s", flush=True)
            size = path.stat().st_size
            analyse = measured(
                "analyze", str(path), "-o", str(folder / f"a-{steps}.rrd"), "--no-progress", "--force"
            )
            inspect = measured("inspect", str(path))
            rows.append((steps, size, analyse, inspect))
            (a_s, a_mb), (i_s, i_mb) = analyse, inspect
            print(
                f"{steps:>11,} steps  {size / 1e6:7.0f} MB   analyze {a_mb:6.0f} MB RSS {a_s:6.1f} s "
                f"({size / 1e6 / a_s:5.0f} MB/s)   inspect {i_mb:6.0f} MB RSS {i_s:6.1f} s",
                flush=True,
            )
        base_steps, base_size, (base_a_s, base_a_mb), (base_i_s, base_i_mb) = rows[0]
        print(f"\nratios against the {base_steps:,}-step run (steps x, RSS x, time per byte x):")
        for steps, size, (a_s, a_mb), (i_s, i_mb) in rows:
            per_byte = (a_s / size) / (base_a_s / base_size), (i_s / size) / (base_i_s / base_size)
            print(
                f"  {steps / base_steps:6.0f}x steps   analyze RSS {a_mb / base_a_mb:5.2f}x, time/byte "
                f"{per_byte[0]:5.2f}x   inspect RSS {i_mb / base_i_mb:5.2f}x, time/byte {per_byte[1]:5.2f}x"
            )


if __name__ == "__main__":
    main()
