"""Landscapes along training (``landscape analyze --timeline K``): each surface on the samples of its
own window, judged by the critic of its moment, logged at its step with one colour and height scale."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import landscape.cli
from agents.config import VARIANTS
from agents.networks import Actor, Critic
from agents.train import output_paths, train_agents
from landscape.views.analysis import colormap, height_transform
from telemetry import open_recording

RERUN = [sys.executable, "-m", "rerun"]
K, RES = 4, 9


@pytest.fixture(scope="module")
def analysed(tmp_path_factory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("timeline")
    config = VARIANTS["stabilized-tps"].replace(actor_freeze_steps=100, actor_every=2)
    agents = output_paths(out, [config], [0])
    train_agents(agents, episodes=3, steps=400, weights_every=50, progress=False)
    rrd = out / "analysis.rrd"
    argv = ["analyze", str(agents[0].path), "-o", str(rrd), "--resolution", str(RES), "--samples", "200",
            "--probes", "64", "--timeline", str(K), "--no-progress"]  # fmt: skip
    assert landscape.cli.main(argv) == 0
    return agents[0].path, rrd


def _load(module: torch.nn.Module, vector) -> torch.nn.Module:
    torch.nn.utils.vector_to_parameters(torch.as_tensor(np.asarray(vector, np.float32)), module.parameters())
    return module


def _window_rows(steps: np.ndarray, window, n: int) -> np.ndarray:
    """The rows of the recorded steps in [window[0], window[1]], n of them spread evenly."""
    inside = np.flatnonzero((steps >= window[0]) & (steps <= window[1]))
    return inside[np.unique(np.linspace(0, len(inside) - 1, min(n, len(inside))).round().astype(int))]


def test_windows_partition_the_run_and_each_surface_is_judged_by_its_own_samples(analysed):
    mcap, rrd = analysed
    arrays = np.load(rrd.with_suffix(".npz"))
    with open_recording(mcap) as rec:
        train = rec.scalars("train")
        critic_steps, critics = rec.vectors("critic")
        actor_steps, actors = rec.vectors("actor")
    steps, wins = arrays["timeline_critic_steps"], arrays["timeline_critic_windows"]
    assert len(steps) == K and steps[0] == critic_steps[0] and steps[-1] == critic_steps[-1]
    # the windows cover every recorded step once, in order, each around its checkpoint
    assert wins[0, 0] == train["step"][0] and wins[-1, 1] == train["step"][-1]
    assert np.all(wins[1:, 0] == wins[:-1, 1] + 1) and np.all((wins[:, 0] <= steps) & (steps <= wins[:, 1]))
    alphas, betas = arrays["critic_alphas"], arrays["critic_betas"]
    origin, dirs = arrays["critic_origin"], arrays["critic_directions"]
    values = arrays["timeline_critic_values"]
    assert values.shape == (K, RES, RES)
    for k, (i, j) in enumerate([(0, 0), (8, 3), (4, 4), (2, 7)]):
        rows = _window_rows(train["step"], wins[k], 200)
        x, u, y = (
            torch.tensor(train[f][rows], dtype=torch.float32) for f in ("state", "action", "td_target")
        )
        critic = _load(Critic(64, 0.5), origin + alphas[i] * dirs[0] + betas[j] * dirs[1])
        with torch.no_grad():
            expected = float(((critic(x, u) - y) ** 2).mean())
        assert values[k, i, j] == pytest.approx(expected, rel=1e-4), (k, i, j)
    # the marker: the checkpoint's own loss on its window's samples
    k = 1
    row = int(np.flatnonzero(critic_steps == steps[k])[0])
    rows = _window_rows(train["step"], wins[k], 200)
    x, u, y = (torch.tensor(train[f][rows], dtype=torch.float32) for f in ("state", "action", "td_target"))
    with torch.no_grad():
        own = float(((_load(Critic(64, 0.5), critics[row])(x, u) - y) ** 2).mean())
    assert arrays["timeline_critic_checkpoint_values"][k] == pytest.approx(own, rel=1e-4)
    # the actor's surfaces: under the critic of their moment (the last critic checkpoint at or before)
    a_steps, judge = arrays["timeline_actor_steps"], arrays["timeline_actor_judge_steps"]
    for k in range(K):
        assert judge[k] == critic_steps[critic_steps <= a_steps[k]].max()
    k, (i, j) = 2, (1, 6)
    a_origin, a_dirs = arrays["actor_origin"], arrays["actor_directions"]
    rows = _window_rows(train["step"], arrays["timeline_actor_windows"][k], 64)
    x = torch.tensor(train["state"][rows], dtype=torch.float32)
    actor = _load(
        Actor(64, 0.5),
        a_origin + arrays["actor_alphas"][i] * a_dirs[0] + arrays["actor_betas"][j] * a_dirs[1],
    )
    critic = _load(Critic(64, 0.5), critics[int(np.flatnonzero(critic_steps == judge[k])[0])])
    with torch.no_grad():
        expected = float(critic(x, actor(x)).mean())
    assert arrays["timeline_actor_values"][k, i, j] == pytest.approx(expected, rel=1e-4)
    assert len(actor_steps) == len(actors)


def test_surfaces_are_logged_at_their_steps_on_one_colour_and_height_scale(analysed):
    import rerun as rr

    _, rrd = analysed
    verify = subprocess.run([*RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    arrays = np.load(rrd.with_suffix(".npz"))
    store = rr.chunk.RrdReader(str(rrd)).store()
    for network in ("critic", "actor"):
        batches = [
            c.to_record_batch()
            for c in store.stream().filter(content=f"/analysis/timeline/{network}/surface", is_static=False)
        ]
        logged = {}
        for batch in batches:
            names = batch.schema.names
            position = next(n for n in names if "vertex_positions" in n)
            colour = next(n for n in names if "vertex_colors" in n)
            columns = (batch.column(n).to_pylist() for n in ("step", position, colour))
            for step, pos, col in zip(*columns):
                logged[int(step)] = (np.array(pos, float).reshape(-1, 3), np.array(col).reshape(-1))
        steps = arrays[f"timeline_{network}_steps"]
        assert sorted(logged) == sorted(int(s) for s in steps)
        values = arrays[f"timeline_{network}_values"]
        heights, _ = height_transform(values)  # the display rule, over all K surfaces at once
        lo, hi = np.nanmin(heights), np.nanmax(heights)
        z = np.stack([logged[int(s)][0][:, 2] for s in steps]).reshape(heights.shape)
        # one height factor for every surface: z = (h − min over all) · c
        c = np.nanmax(z) / (hi - lo)
        np.testing.assert_allclose(z, (heights - lo) * c, rtol=1e-5, atol=1e-6 * np.nanmax(z))
        assert np.nanmin(z) == pytest.approx(0.0, abs=1e-6)
        # one colour range: colours from (h − min) / (max − min) over all surfaces, not each its own
        for k, s in enumerate(steps):
            rgb = np.array(logged[int(s)][1], dtype=np.uint32)
            rgb = (
                np.stack([(rgb >> 24) & 255, (rgb >> 16) & 255, (rgb >> 8) & 255], 1)
                if rgb.ndim == 1
                else rgb
            )
            expected = colormap((heights[k] - lo) / (hi - lo)).reshape(-1, 3)
            np.testing.assert_array_equal(rgb, expected)
        per_surface_max = [np.nanmax(z[k]) for k in range(len(steps))]
        assert min(per_surface_max) < max(per_surface_max)  # not each stretched to the full height
    entities = {str(c.entity_path) for c in store.stream()}
    assert "/analysis/timeline/critic/indices/sharpness" in entities
    report = rrd.with_suffix(".md").read_text()
    assert "Critic landscapes along training (4 checkpoints)" in report
    assert "the critic of that moment frozen" in report


def test_a_timeline_of_one_landscape_is_refused_and_writes_nothing(analysed, tmp_path, cli):
    mcap, _ = analysed
    out = tmp_path / "one.rrd"
    done = cli("analyze", str(mcap), "-o", str(out), "--timeline", "1")
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert "--timeline needs at least 2" in done.stderr.strip().splitlines()[-1]
    assert not out.exists() and not out.with_suffix(".npz").exists()


def test_the_first_to_last_interpolation_ends_at_the_recorded_checkpoints_losses(analysed):
    _, rrd = analysed
    arrays = np.load(rrd.with_suffix(".npz"))
    for network in ("critic", "actor"):
        t, values = arrays[f"interpolation_{network}_t"], arrays[f"interpolation_{network}_values"]
        checkpoint_values = arrays[f"{network}_checkpoint_values"]  # the loss at each checkpoint itself
        assert t[0] < 0 and t[-1] > 1
        assert values[t == 0][0] == pytest.approx(checkpoint_values[0], rel=1e-6)
        assert values[t == 1][0] == pytest.approx(checkpoint_values[-1], rel=1e-6)
        inside = values[(t >= 0) & (t <= 1)]
        barrier = inside.max() - max(checkpoint_values[0], checkpoint_values[-1])
        assert float(arrays[f"interpolation_{network}_barrier"]) == pytest.approx(max(barrier, 0.0), abs=1e-9)
    assert "From the first checkpoint to the last" in rrd.with_suffix(".md").read_text()
