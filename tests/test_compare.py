"""`landscape compare` and 1-D interpolation: several runs on one plane, refusals, endpoint losses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import landscape.cli
from agents.config import VARIANTS
from agents.networks import Critic
from agents.train import output_paths, train_agents
from analysis import AnalysisError, GridOptions, actor_landscape, critic_landscape
from analysis.compare import CompareOptions, shared_hessian_plane
from analysis.interpolation import interpolate_checkpoints, interpolate_runs, interpolation_t
from telemetry import open_recording

RERUN = [sys.executable, "-m", "rerun"]
SAMPLES, PROBES = 256, 64
SMALL = dict(samples=SAMPLES, probes=PROBES)
#: Losses are evaluated in float32: equal to its rounding.
F32 = dict(rtol=1e-5, atol=1e-7)
FIELDS = ("state", "action", "td_target")


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two seeds of one variant through `landscape train`, and a run whose networks are narrower."""
    out = tmp_path_factory.mktemp("compare")
    args = ["train", "--variant", "basic", "--seeds", "0-1", "--episodes", "2", "--steps", "200",
            "--weights-every", "40", "--no-rrd", "--no-progress", "--out", str(out)]  # fmt: skip
    assert landscape.cli.main(args) == 0
    narrow = output_paths(out, [VARIANTS["basic"].replace(name="narrow", hidden=16)], [0])
    train_agents(narrow, episodes=1, steps=150, weights_every=40, rrd=False, progress=False)
    return {"a": out / "basic-seed0.mcap", "b": out / "basic-seed1.mcap", "narrow": narrow[0].path}


@pytest.fixture(scope="module")
def compared(runs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("compared") / "cmp.rrd"
    small = ["--resolution", "9", "--samples", str(SAMPLES), "--probes", str(PROBES), "--points", "11"]
    args = ["compare", str(runs["a"]), str(runs["b"]), "-o", str(out), *small, "--no-progress"]
    assert landscape.cli.main(args) == 0
    return out


def test_compare_writes_an_rrd_that_verifies_an_npz_and_a_report(compared):
    verify = subprocess.run([*RERUN, "rrd", "verify", str(compared)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    report = compared.with_suffix(".md").read_text()
    assert "origin = the mean of the runs' final weights" in report and "barrier" in report
    assert "basic-seed0 → basic-seed1" in report
    data = np.load(compared.with_suffix(".npz"))
    for n in ("critic", "actor"):
        assert data[f"{n}_values"].shape == (2, 9, 9) and np.isfinite(data[f"{n}_values"]).all()
        assert data[f"{n}_between_values"].shape == (1, len(data[f"{n}_interp_t"]))
        assert data[f"{n}_between_barrier"][0] >= 0


@pytest.mark.parametrize("network", ["critic", "actor"])
def test_both_trajectories_are_projected_on_one_orthonormal_plane(compared, runs, network):
    data = np.load(compared.with_suffix(".npz"))
    directions, origin = data[f"{network}_directions"], data[f"{network}_origin"]
    np.testing.assert_allclose(directions @ directions.T, np.eye(2), atol=1e-12)
    weights = []
    for r, key in enumerate(("a", "b")):
        with open_recording(runs[key]) as rec:
            steps, w = rec.vectors(network)
        weights.append(w)
        rows = data[f"{network}_run_index"] == r
        np.testing.assert_array_equal(data[f"{network}_checkpoint_steps"][rows], steps)
        expected = (w.astype(np.float64) - origin) @ directions.T
        np.testing.assert_allclose(data[f"{network}_coords"][rows], expected, rtol=1e-10, atol=1e-12)
    # the documented origin: the mean of the runs' final weights
    np.testing.assert_allclose(origin, (weights[0][-1].astype(np.float64) + weights[1][-1]) / 2, rtol=1e-12)
    # the grid spans both trajectories
    coords = data[f"{network}_coords"]
    assert np.abs(coords[:, 0]).max() < data[f"{network}_alphas"][-1]
    assert np.abs(coords[:, 1]).max() < data[f"{network}_betas"][-1]


def test_each_surface_is_its_own_runs_loss(compared, runs):
    """The final losses compare reports are those `landscape analyze` computes for each run."""
    data = np.load(compared.with_suffix(".npz"))
    grid = GridOptions(resolution=3)
    for r, key in enumerate(("a", "b")):
        with open_recording(runs[key]) as rec:
            critic = critic_landscape(rec, grid, samples=SAMPLES)
            actor = actor_landscape(rec, grid, probes=PROBES)
        np.testing.assert_allclose(data["critic_final_loss"][r], critic.checkpoint_values[-1], **F32)
        np.testing.assert_allclose(data["actor_final_loss"][r], actor.checkpoint_values[-1], **F32)
        rows = data["critic_run_index"] == r
        np.testing.assert_allclose(data["critic_checkpoint_values"][rows], critic.checkpoint_values, **F32)
        # and its grid is this run's loss: a plain evaluation on its own samples at two grid points
        train = _samples(runs[key])
        for i, j in [(0, 8), (6, 3)]:
            w = data["critic_origin"] + data["critic_alphas"][i] * data["critic_directions"][0]
            w = w + data["critic_betas"][j] * data["critic_directions"][1]
            np.testing.assert_allclose(data["critic_values"][r, i, j], _match_loss(w, *train), rtol=1e-4)


def test_mismatched_networks_are_refused_in_one_line_and_nothing_is_written(runs, tmp_path, cli):
    out = tmp_path / "cmp.rrd"
    done = cli("compare", runs["a"], runs["narrow"], "-o", out, "--no-progress")
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    line = lines[0]
    assert line.startswith("landscape compare: error: the critic networks differ")
    assert str(runs["a"]) in line and str(runs["narrow"]) in line
    assert "MLP 10→64→64→1 (4929 weights)" in line and "MLP 10→16→16→1 (465 weights)" in line
    assert list(tmp_path.iterdir()) == []


def test_bad_input_is_refused_before_any_work(runs, tmp_path, capsys):
    out = tmp_path / "cmp.rrd"
    out.write_text("keep")
    cases = [
        ([str(runs["a"]), str(runs["b"])], "already exists; refusing to overwrite (use --force)"),
        ([str(runs["a"])], "compare needs at least two recordings, got 1"),
        ([str(runs["a"]), str(runs["a"])], "are the same run"),
    ]
    for paths, words in cases:
        target = out if "exists" in words else tmp_path / "other.rrd"
        assert landscape.cli.main(["compare", *paths, "-o", str(target), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("landscape compare: error:") and words in err[0], err
    assert out.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["cmp.rrd"]


def test_interpolation_grid_holds_both_ends_exactly():
    t = interpolation_t(7, -0.25, 1.25)
    assert t[0] == -0.25 and t[-1] == 1.25 and 0.0 in t and 1.0 in t and np.all(np.diff(t) > 0)
    assert len(interpolation_t(31)) == 31  # 0 and 1 are on the default spacing
    off = interpolation_t(4)  # -0.25, 0.25, 0.75, 1.25: 0 and 1 are added
    assert len(off) == 6 and off[1] == 0.0 and off[4] == 1.0
    for bad in [(1, -0.25, 1.25), (7, 0.1, 1.25), (7, -0.25, 0.9)]:
        with pytest.raises(AnalysisError):
            interpolation_t(*bad)


def _critic_module(vector) -> Critic:
    critic = Critic(64, 0.5)
    torch.nn.utils.vector_to_parameters(torch.from_numpy(np.asarray(vector, np.float32)), critic.parameters())
    return critic


def _samples(path: Path) -> list[torch.Tensor]:
    """(state, action, TD target) at the recorded rows the analyzer samples (docs: spread evenly)."""
    with open_recording(path) as rec:
        train = rec.scalars("train")
    rows = np.unique(np.linspace(0, len(train["step"]) - 1, SAMPLES).round().astype(int))
    return [torch.tensor(train[f][rows], dtype=torch.float32) for f in FIELDS]


def _match_loss(w: np.ndarray, x: torch.Tensor, u: torch.Tensor, y: torch.Tensor) -> float:
    with torch.no_grad():
        return float(((_critic_module(w)(x, u) - y) ** 2).mean())


@pytest.mark.parametrize("network", ["critic", "actor"])
def test_interpolation_endpoints_equal_the_recorded_checkpoint_losses(runs, network):
    with open_recording(runs["a"]) as rec:
        line = interpolate_checkpoints(rec, network, points=7, **SMALL)
        grid = GridOptions(resolution=3)
        if network == "critic":
            land = critic_landscape(rec, grid, samples=SAMPLES)
        else:
            land = actor_landscape(rec, grid, probes=PROBES)
        steps, weights = rec.vectors(network)
    assert line.steps == (steps[0], steps[-1])
    np.testing.assert_allclose(line.loss_a, land.checkpoint_values[0], **F32)
    np.testing.assert_allclose(line.loss_b, land.checkpoint_values[-1], **F32)
    assert line.values[line.t == 0.0][0] == line.loss_a and line.values[line.t == 1.0][0] == line.loss_b
    if network == "critic":  # and points off the ends, by a plain re-implementation
        samples = _samples(runs["a"])
        for k in (0, 3):  # t = -0.25 (past the first checkpoint) and t = 0.5
            w = (1 - line.t[k]) * weights[0].astype(np.float64) + line.t[k] * weights[-1]
            np.testing.assert_allclose(line.values[k], _match_loss(w, *samples), rtol=1e-4)


def test_interpolate_runs_is_judged_by_both_runs_and_symmetric(runs):
    with open_recording(runs["a"]) as a, open_recording(runs["b"]) as b:
        both = interpolate_runs(a, b, "critic", points=11, **SMALL)
        back = interpolate_runs(b, a, "critic", points=11, **SMALL)
        on_a = interpolate_runs(a, b, "critic", judge="a", points=11, **SMALL)
        on_b = interpolate_runs(b, a, "critic", judge="a", points=11, **SMALL)
        final_a = critic_landscape(a, GridOptions(resolution=3), samples=SAMPLES).checkpoint_values[-1]
    np.testing.assert_allclose(on_a.loss_a, final_a, **F32)
    np.testing.assert_allclose(both.loss_a, (on_a.loss_a + on_b.loss_b) / 2, **F32)
    np.testing.assert_allclose(both.loss_b, (on_a.loss_b + on_b.loss_a) / 2, **F32)
    np.testing.assert_allclose(both.values, back.values[::-1], rtol=1e-5)
    assert both.barrier == pytest.approx(back.barrier, rel=1e-4, abs=1e-4) and both.barrier >= 0
    assert both.sources == (str(runs["a"]), str(runs["b"])) and both.distance > 0


def test_interpolate_runs_refuses_networks_of_different_shapes(runs):
    with (
        open_recording(runs["a"]) as a,
        open_recording(runs["narrow"]) as b,
        pytest.raises(AnalysisError) as err,
    ):
        interpolate_runs(a, b, "actor", **SMALL)
    message = str(err.value)
    assert "\n" not in message and str(runs["a"]) in message and str(runs["narrow"]) in message
    assert "MLP 7→64→64→3" in message and "MLP 7→16→16→3" in message


def test_hessian_plane_is_the_first_runs_with_every_run_projected(runs):
    with open_recording(runs["a"]) as a, open_recording(runs["b"]) as b:
        weights = [a.vectors("critic")[1], b.vectors("critic")[1]]
        plane = shared_hessian_plane(a, "critic", weights, CompareOptions(**SMALL))
    assert plane.kind == "hessian"
    np.testing.assert_array_equal(plane.origin, weights[0][-1].astype(np.float64))
    np.testing.assert_allclose(plane.directions @ plane.directions.T, np.eye(2), atol=1e-12)
    union = np.concatenate(weights).astype(np.float64)
    np.testing.assert_allclose(plane.coords, (union - plane.origin) @ plane.directions.T, atol=1e-12)
