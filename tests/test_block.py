"""The compiled training pass (agents.block) against the Python loop it replaces, and its simulator
against dynamics' float path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from agents import block
from agents.config import VARIANTS
from agents.train import AgentSpec, train_agents
from dynamics import AttitudeTask, SpacecraftBatch
from telemetry import open_recording

#: Every message starts with its timelines (docs/recording-format.md): step, episode, sim_time, then
#: wall_time (double, field 4) at bytes 23-31, the one field two runs of the same agent differ in.
WALL_TIME = slice(23, 32)

#: The variants with their actors' freezes shortened, so that a few hundred steps see the actor
#: frozen, then stepping every step or every 10 (target networks, TPS, Huber, the quadratic critic).
SHORT = {
    name: config.replace(actor_freeze_steps=min(config.actor_freeze_steps, 150))
    for name, config in VARIANTS.items()
}
#: A learner that diverges inside its first episode (a cost scale that overflows float32 once the
#: critic's targets grow), and one that terminates every episode.
DIVERGING = VARIANTS["basic"].replace(name="diverging", critic_lr=50.0, actor_lr=50.0, grad_clip=1e30,
                                      cost_scale=1e-38)  # fmt: skip
TERMINATING = VARIANTS["basic"].replace(name="terminating", critic_lr=50.0, actor_lr=50.0, grad_clip=1e30)


def _payloads(path: Path) -> list[tuple[str, bytes]]:
    """Every message as (topic, data without its wall time), in file order, read by mcap's reader."""
    with open(path, "rb") as f:
        return [
            (channel.topic, message.data[: WALL_TIME.start] + message.data[WALL_TIME.stop :])
            for _, channel, message in make_reader(f).iter_messages()
        ]


def _both_ways(configs, seeds, tmp_path: Path, **train) -> list[tuple[Path, Path]]:
    """Train ``configs`` × ``seeds`` in one lockstep call the Python way (each spacecraft stepped as
    alone, ``per_row``) and in compiled passes; the two recordings of each agent."""
    paths = {}
    for compiled in (False, True):
        agents = [AgentSpec(c, s, tmp_path / f"{c.name}-{s}-{compiled}.mcap") for c in configs for s in seeds]
        train_agents(agents, rrd=False, progress=False, per_row=True, compiled=compiled, **train)
        paths[compiled] = [a.path for a in agents]
    return list(zip(paths[False], paths[True]))


def test_the_compiled_pass_records_what_the_python_loop_records_to_the_bit(tmp_path):
    # the two chaotic learners get longer episodes: when one terminates depends on the last bits of
    # the CPU's float arithmetic (which both ways share), and it must terminate inside them
    pairs = _both_ways([*SHORT.values()], [0, 1], tmp_path, episodes=3, steps=300, weights_every=50)
    pairs += _both_ways([DIVERGING, TERMINATING], [0, 1], tmp_path, episodes=3, steps=400, weights_every=50)
    for python, compiled in pairs:
        assert _payloads(compiled) == _payloads(python), compiled.name
    # what the runs went through: the actor frozen and stepping, terminations, a divergence, TPS
    with open_recording(pairs[0][1]) as rec:  # basic: the actor steps from step 0
        assert np.asarray(rec.scalars("train")["actor_updated"]).all()
    with open_recording(tmp_path / "target-0-True.mcap") as rec:
        updated = np.asarray(rec.scalars("train")["actor_updated"])
        assert not updated[:150].any() and updated[150::10].all() and not updated[151::10].any()
    for seed in (0, 1):
        with open_recording(tmp_path / f"terminating-{seed}-True.mcap") as rec:
            assert np.asarray(rec.scalars("episodes")["terminated"]).any()
    with open_recording(tmp_path / "diverging-0-True.mcap") as rec:
        assert [e["kind"] for e in rec.events()] == ["diverged"]
        assert 0 < rec.scalars("train")["step"][-1] < 399


def test_a_block_that_ends_on_an_episode_end_a_checkpoint_and_a_finite_check_at_once(tmp_path):
    # 101 steps an episode: the first ends (truncated) at global step 100, a checkpoint (every 50) and
    # the loop's finite check (every 100); the terminating learner ends its episodes at other steps.
    pairs = _both_ways([SHORT["target"], TERMINATING], [0], tmp_path, episodes=2, steps=101, weights_every=50)
    for python, compiled in pairs:
        assert _payloads(compiled) == _payloads(python), compiled.name
    with open_recording(pairs[0][1]) as rec:
        assert 100 in rec.vectors("actor")[0].tolist()
        assert rec.scalars("episodes")["step"][0] == 100


def test_a_termination_on_a_checkpoint_step(tmp_path):
    first = tmp_path / "first"
    first.mkdir()
    train_agents([AgentSpec(TERMINATING, 0, first / "run.mcap")], episodes=3, steps=400, rrd=False,
                 progress=False)  # fmt: skip
    with open_recording(first / "run.mcap") as rec:
        episodes = rec.scalars("episodes")
    end = int(episodes["step"][np.asarray(episodes["terminated"], dtype=bool)][0])
    # the same run with its checkpoints every `end` steps: its first termination falls on one
    pairs = _both_ways([TERMINATING], [0], tmp_path, episodes=3, steps=400, weights_every=end)
    for python, compiled in pairs:
        assert _payloads(compiled) == _payloads(python)
        with open_recording(compiled) as rec:
            assert bool(rec.scalars("train")["terminal"][end]) and end in rec.vectors("actor")[0]


def test_the_compiled_spacecraft_is_the_float_path_to_the_bit():
    task = AttitudeTask()
    sim = block.task_constants(task, 0.99)
    env = SpacecraftBatch(1, task)
    rng = np.random.default_rng(0)
    scratch, x_next = np.empty((4, 7)), np.empty(7)
    for _ in range(3000):
        q = rng.normal(size=4)
        omega = rng.normal(size=3) * rng.choice([0.01, 0.5, 5.0])
        torque = np.clip(rng.normal(size=3) * 0.3, -task.max_torque, task.max_torque)
        x = env.reset(q, omega)[0].copy()
        obs, cost, terminated, truncated, info = env.step(torque[None])
        got = block._spacecraft(x, torque, sim, 1, task.max_steps, scratch, x_next)
        np.testing.assert_array_equal(x_next, obs[0])
        assert got == (cost[0], info["attitude_error"][0], terminated[0], truncated[0])


@pytest.mark.parametrize("variant", ["target", "remedy"])
def test_compiled_training_is_deterministic(variant, tmp_path):
    runs = []
    for n in range(2):
        path = tmp_path / f"{n}.mcap"
        train_agents([AgentSpec(SHORT[variant], 3, path)], episodes=2, steps=200, rrd=False, progress=False)
        runs.append(_payloads(path))
    assert runs[0] == runs[1]
