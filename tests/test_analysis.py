"""Analyzers: grids against plain per-point evaluation and an analytic surface, PCA, bad input, .rrd."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.decomposition import PCA

import landscape.cli
from agents.config import VARIANTS
from agents.networks import Actor, Critic
from agents.train import output_paths, train_agents
from analysis import (
    GRID_MEMORY_BUDGET,
    AnalysisError,
    GridOptions,
    Landscape,
    MLPSpec,
    Plane,
    actor_landscape,
    actor_td_trajectory,
    critic_landscape,
    grid_axes,
    landscape_indices,
    pca_plane,
    random_plane,
    sharpness,
    state_td,
    streaming_pca_plane,
)
from analysis.run import AnalysisOptions, analyse
from dynamics import AttitudeTask, SpacecraftBatch
from landscape.views.analysis import run_rows, run_views
from telemetry import FieldSpec, Recorder, open_recording

RERUN = [sys.executable, "-m", "rerun"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("an")
    config = VARIANTS["stabilized-tps"].replace(actor_freeze_steps=100, actor_every=2)
    agents = output_paths(out, [config], [0])
    train_agents(agents, episodes=3, steps=400, weights_every=50, progress=False)
    return agents[0].path


def _critic_module(vector):
    critic = Critic(64, 0.5)
    torch.nn.utils.vector_to_parameters(torch.from_numpy(np.asarray(vector, np.float32)), critic.parameters())
    return critic


def _actor_module(vector):
    actor = Actor(64, 0.5)
    torch.nn.utils.vector_to_parameters(torch.from_numpy(np.asarray(vector, np.float32)), actor.parameters())
    return actor


def _at_samples(train, land, *fields):
    """The recorded ``fields`` at the steps that supplied ``land``'s samples, as float32 tensors."""
    row = {int(s): i for i, s in enumerate(train["step"])}
    idx = [row[int(s)] for s in land.sample_steps]
    return [torch.tensor(train[f][idx], dtype=torch.float32) for f in fields]


def _grid_weights(land, i, j):
    """The weights at grid point (i, j), built independently of the analyzer."""
    p = land.plane
    return p.origin + land.alphas[i] * p.directions[0] + land.betas[j] * p.directions[1]


# one chunk for the whole grid, and chunks of 4 grid points (the last one partial) that reuse buffers
@pytest.mark.parametrize("memory_budget", [GRID_MEMORY_BUDGET, 4 * (4 * 300 * 129)])
def test_critic_grid_equals_a_plain_per_point_evaluation_on_a_non_square_grid(run, memory_budget):
    with open_recording(run) as rec:
        land = critic_landscape(rec, GridOptions(resolution=(7, 5), memory_budget=memory_budget), samples=300)
        train = rec.scalars("train")
    assert land.values.shape == (7, 5) and land.alphas.shape == (7,) and land.betas.shape == (5,)
    x, u, y = _at_samples(train, land, "state", "action", "td_target")
    p = land.plane
    for i, j in [(0, 0), (6, 4), (3, 2), (1, 3), (5, 0)]:
        with torch.no_grad():
            expected = float(((_critic_module(_grid_weights(land, i, j))(x, u) - y) ** 2).mean())
        assert land.values[i, j] == pytest.approx(expected, rel=1e-4), (i, j)
    assert land.alphas[3] == 0.0 and land.betas[2] == 0.0
    # the final checkpoint sits at the origin, and its true loss is the grid's centre value
    np.testing.assert_allclose(p.coords[-1], [0.0, 0.0], atol=1e-9)
    assert land.checkpoint_values[-1] == pytest.approx(land.values[3, 2], rel=1e-4)


@pytest.mark.parametrize("memory_budget", [GRID_MEMORY_BUDGET, 3 * (4 * 64 * (131 + 139))])
def test_actor_grid_equals_a_plain_per_point_evaluation(run, memory_budget):
    with open_recording(run) as rec:
        land = actor_landscape(rec, GridOptions(resolution=(5, 3), memory_budget=memory_budget), probes=64)
        train = rec.scalars("train")
        final_critic = rec.vectors("critic")[1][-1]
    (x,) = _at_samples(train, land, "state")
    critic = _critic_module(final_critic)
    for i, j in [(0, 0), (4, 2), (2, 1), (1, 2)]:
        with torch.no_grad():
            expected = float(critic(x, _actor_module(_grid_weights(land, i, j))(x)).mean())
        assert land.values[i, j] == pytest.approx(expected, rel=1e-4, abs=1e-6), (i, j)


def _linear_recording(path: Path, w_star: np.ndarray, checkpoints: np.ndarray, samples: int = 200):
    """A recording of a *linear* critic J(x, u) = w·[x, u] (no hidden layers), so that the match loss
    on any plane is an exact quadratic in (α, β)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(samples, 7))
    u = rng.uniform(-0.5, 0.5, size=(samples, 3))
    y = np.concatenate([x, u], axis=1) @ w_star
    rec = Recorder(path, config={"task": {"dt": 0.01}})
    rec.add_step_stream(
        "train",
        [FieldSpec("state", (7,)), FieldSpec("action", (3,)), FieldSpec("td_target"), FieldSpec("td_error")],
    )
    layout = {
        "mlp": {"sizes": [10, 1], "activation": "tanh", "output_activation": "identity", "output_scale": 1.0},
        "dim": 11,
    }
    rec.add_vector_stream("critic", 11, layout)
    rec.start()
    for s in range(samples):
        rec.record_step("train", s, 0, s * 0.01, state=x[s], action=u[s], td_target=y[s], td_error=0.0)
    for s, w in enumerate(checkpoints):
        rec.record_vector("critic", s, 0, 0.0, w)
    rec.close()
    return np.concatenate([x, u], axis=1), y


def test_a_linear_critic_reproduces_the_analytic_quadratic_surface(tmp_path):
    rng = np.random.default_rng(3)
    w_star = np.concatenate([rng.normal(size=10), [0.0]])  # weights then bias
    checkpoints = np.stack([w_star + rng.normal(scale=0.5, size=11) * (1 - t) for t in np.linspace(0, 1, 12)])
    checkpoints[:, 10] = 0.0
    checkpoints = checkpoints.astype(np.float32)
    z, y = _linear_recording(tmp_path / "lin.mcap", w_star[:10], checkpoints)
    with open_recording(tmp_path / "lin.mcap") as rec:
        land = critic_landscape(rec, GridOptions(resolution=(9, 7)), samples=200)
    p = land.plane
    zb = np.concatenate([z, np.ones((len(z), 1))], axis=1)  # features and the bias input
    r0 = zb @ p.origin - y  # residual at the origin
    g1, g2 = zb @ p.directions[0], zb @ p.directions[1]
    aa, bb = np.meshgrid(land.alphas, land.betas, indexing="ij")
    analytic = np.mean((r0[None, None] + aa[..., None] * g1 + bb[..., None] * g2) ** 2, axis=-1)
    np.testing.assert_allclose(land.values, analytic, rtol=2e-4, atol=1e-5)
    # the surface is asymmetric in general: a transposed grid would not match
    assert not np.allclose(land.values[::-1], analytic, rtol=1e-3)


def test_pca_plane_equals_sklearn_and_puts_the_final_checkpoint_at_the_origin():
    rng = np.random.default_rng(1)
    w = np.cumsum(rng.normal(size=(30, 40)), axis=0)
    plane = pca_plane(w)
    d = w - w[-1]
    ref = PCA(2).fit(d)
    for k in range(2):
        assert abs(abs(plane.directions[k] @ ref.components_[k]) - 1) < 1e-10
    np.testing.assert_allclose(np.linalg.norm(plane.directions, axis=1), 1.0)
    np.testing.assert_allclose(plane.explained_variance_ratio, ref.explained_variance_ratio_)
    np.testing.assert_allclose(plane.coords, d @ plane.directions.T)
    np.testing.assert_allclose(plane.coords[-1], 0.0, atol=1e-12)
    assert plane.residuals[-1] == 0.0 and np.all((plane.residuals >= 0) & (plane.residuals <= 1))
    mean_plane = pca_plane(w, origin="mean")
    np.testing.assert_allclose(mean_plane.origin, w.mean(axis=0))
    streamed = streaming_pca_plane(iter(np.array_split(w, 4)), w[-1])
    for k in range(2):
        assert abs(abs(streamed.directions[k] @ plane.directions[k]) - 1) < 1e-8
    np.testing.assert_allclose(streamed.explained_variance_ratio, plane.explained_variance_ratio, rtol=1e-8)


def test_random_directions_are_filter_normalised():
    spec = MLPSpec([10, 64, 64, 1], "identity", 1.0, np.ones(10, np.float32))
    ref = np.random.default_rng(0).normal(size=spec.num_params).astype(np.float32)
    plane = random_plane(ref, spec, seed=7)
    again = random_plane(ref, spec, seed=7)
    np.testing.assert_array_equal(plane.directions, again.directions)  # seeded
    ref_t = torch.as_tensor(ref)[None]
    for direction in plane.directions:
        d = torch.as_tensor(direction, dtype=torch.float32)[None]
        for (w_d, b_d), (w_r, _) in zip(spec.layers(d), spec.layers(ref_t)):
            torch.testing.assert_close(w_d.norm(dim=2), w_r.norm(dim=2), rtol=1e-4, atol=1e-6)
            assert torch.all(b_d == 0)
    assert abs(plane.directions[0] @ plane.directions[1]) < 0.2 * np.linalg.norm(plane.directions[0]) ** 2


def test_random_directions_of_an_all_zero_network_are_the_unit_gaussian_draws():
    """A linear actor that never moved (every weight 0) has no filter norms to scale to: the plane is
    the unit-norm Gaussian draws, finite, and trajectories project onto it (not NaN)."""
    spec = MLPSpec([7, 3], "tanh", 0.5, np.ones(7, np.float32))
    zero = np.zeros(spec.num_params, np.float32)
    plane = random_plane(zero, spec, seed=7, vectors=np.ones((3, spec.num_params)))
    np.testing.assert_allclose(np.linalg.norm(plane.directions, axis=1), 1.0)
    assert np.isfinite(plane.coords).all()
    # a reference with weights keeps the filter-normalised directions, biases zeroed
    ref = np.r_[np.ones(21, np.float32), np.zeros(3, np.float32)]
    assert np.all(random_plane(ref, spec, seed=7).directions[:, 21:] == 0)


def test_non_finite_values_are_masked_not_mistaken(tmp_path):
    rng = np.random.default_rng(3)
    w_star = rng.normal(size=10)
    checkpoints = np.stack(
        [np.concatenate([w_star + rng.normal(size=10) * (1 - t), [0.0]]) for t in np.linspace(0, 1, 6)]
    ).astype(np.float32)
    checkpoints[0, 0] = 3e38  # a blown-up early checkpoint: far corners overflow to inf
    _linear_recording(tmp_path / "inf.mcap", w_star, checkpoints)
    with open_recording(tmp_path / "inf.mcap") as rec:
        land = critic_landscape(rec, GridOptions(resolution=5), samples=50)
    assert not land.finite.all() and land.finite.any()
    assert np.all(np.isnan(land.values[~land.finite]))
    assert np.all(land.values[land.finite] >= 0)
    assert 0 < landscape_indices(land)["nonfinite_fraction"] < 1


def test_grids_must_be_odd_and_recordings_must_have_checkpoints(tmp_path, run, cli):
    with pytest.raises(AnalysisError, match="odd"):
        grid_axes(np.zeros((3, 2)), 50, 0.25)
    with pytest.raises(AnalysisError, match="odd"):
        GridOptions(resolution=(5, 4))
    with pytest.raises(AnalysisError, match="odd"):
        AnalysisOptions(resolution=4)
    path = tmp_path / "novec.mcap"
    rec = Recorder(path)
    rec.add_step_stream("train", [FieldSpec("state", (7,)), FieldSpec("td_error")])
    rec.start()
    rec.record_step("train", 0, 0, 0.0, state=np.zeros(7), td_error=0.0)
    rec.close()
    with open_recording(path) as r, pytest.raises(AnalysisError, match="no 'critic' weight vectors"):
        critic_landscape(r)
    few = tmp_path / "few.mcap"
    _linear_recording(few, np.ones(10), np.ones((2, 11), np.float32))
    with open_recording(few) as r, pytest.raises(AnalysisError, match="only 2 'critic' checkpoints"):
        critic_landscape(r)
    for args, text in (
        (["analyze", str(path)], "no 'critic' weight vectors"),
        (["analyze", str(few)], "need at least 3"),
        (["analyze", str(run), "--resolution", "50", "-o", str(tmp_path / "x.rrd")], "odd"),
        (["analyze", str(tmp_path / "missing.mcap")], "no such file"),
    ):
        out = cli(*args)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr and text in out.stderr.strip().splitlines()[-1]


def test_trajectories(run):
    with open_recording(run) as rec:
        traj = actor_td_trajectory(rec)
        st = state_td(rec)
        steps = rec.vectors("actor")[0]
        train = rec.scalars("train")
    np.testing.assert_array_equal(traj.steps, steps)
    assert 0 < traj.explained_variance <= 1 and np.isfinite(traj.td_error).all()
    first_window = train["td_error"][: int(np.searchsorted(train["step"], steps[0], side="right"))]
    assert traj.td_error[0] == pytest.approx(first_window.mean())
    ref = PCA(1).fit(train["state"])
    assert st.explained_variance == pytest.approx(ref.explained_variance_ratio_[0])


def test_analyze_writes_an_rrd_that_verifies_and_holds_the_meshes(run, tmp_path, cli):
    out = tmp_path / "analysis.rrd"
    assert (
        landscape.cli.main(["analyze", str(run), "-o", str(out), "--resolution", "21", "--samples", "256"])
        == 0
    )
    verify = subprocess.run([*RERUN, "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    import rerun as rr

    store = rr.chunk.RrdReader(str(out)).store()
    entities = {str(c.entity_path) for c in store.stream()}
    for name in ("critic_landscape", "actor_landscape"):
        assert f"/analysis/{name}/surface" in entities and f"/analysis/{name}/trajectory" in entities
    mesh = [c.to_record_batch() for c in store.stream().filter(content="/analysis/critic_landscape/surface")]
    columns = " ".join(n for b in mesh for n in b.schema.names)
    assert "vertex_positions" in columns and "triangle_indices" in columns
    with open_recording(run) as rec:
        run_id = rec.run_id
    assert run_id in subprocess.run([*RERUN, "rrd", "print", str(out)], capture_output=True, text=True).stdout
    arrays = np.load(out.with_suffix(".npz"))
    assert arrays["critic_values"].shape == (21, 21)
    report = out.with_suffix(".md").read_text()
    assert "explained variance" in report and "sharpness" in report
    again = cli("analyze", str(run), "-o", str(out))
    assert again.returncode == 2 and "refusing to overwrite" in again.stderr


# --- options on the command line ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("flag", "value", "text"),
    [
        ("--resolution", "50", "odd"),
        ("--resolution", "1", "odd"),
        ("--resolution", "abc", "expected an odd integer"),
        ("--samples", "0", "positive integer"),
        ("--probes", "-3", "positive integer"),
        ("--samples", "many", "positive integer"),
    ],
)
def test_bad_analyze_flags_are_usage_errors_that_write_nothing(run, tmp_path, flag, value, text, cli):
    out = tmp_path / "bad.rrd"
    done = cli("analyze", str(run), "-o", str(out), flag, value)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert len(errors) == 1 and errors[0] == done.stderr.strip().splitlines()[-1]
    assert (
        errors[0].startswith("landscape analyze: error: argument") and flag in errors[0] and text in errors[0]
    )
    assert not list(tmp_path.iterdir())


def test_resolution_rule_is_shared_by_the_cli_type():
    import argparse

    from landscape.commands.analyze import resolution_arg

    assert resolution_arg("5") == 5
    for bad in ("4", "2", "-3", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            resolution_arg(bad)


# --- sharpness and anisotropy -------------------------------------------------------------------------


def _surface(alphas, betas, values) -> Landscape:
    """A Landscape holding an analytic surface (plane and checkpoints are placeholders)."""
    plane = Plane(np.zeros(2), np.eye(2), np.ones(2), np.zeros((1, 2)), np.zeros(1))
    values = np.asarray(values, dtype=np.float64)
    one = np.zeros(1)
    return Landscape("test", "", alphas, betas, values, np.isfinite(values), plane, one, one, one, one)


def _axes(resolution, span_a=1.0, span_b=0.6):
    a, b = np.linspace(-span_a, span_a, resolution), np.linspace(-span_b, span_b, resolution)
    a[resolution // 2] = b[resolution // 2] = 0.0
    return a, b


def test_sharpness_does_not_depend_on_the_resolution():
    def f(a, b):
        return 1 + 0.8 * np.sin(2 * a + 0.3) * np.cos(1.5 * b) + 0.5 * a**2 + 0.3 * a * b + 0.2 * np.exp(b)

    # the analytic ε-sharpness on the box |α| ≤ 0.1·1, |β| ≤ 0.1·0.6, by brute force
    aa, bb = np.meshgrid(np.linspace(-0.1, 0.1, 2001), np.linspace(-0.06, 0.06, 2001), indexing="ij")
    exact = (f(aa, bb).max() - f(0, 0)) / (1 + abs(f(0, 0)))
    assert exact > 0.05
    found = {}
    for res in (5, 11, 21, 51):
        a, b = _axes(res)
        found[res] = landscape_indices(_surface(a, b, f(a[:, None], b[None, :])))["sharpness"]
    # tolerance: relative 2e-3 from resolution 11 on (a cubic spline's error at spacing 0.2), and
    # the coarsest grid (spacing 0.5, 5 times the box) still within 5 %
    for res in (11, 21, 51):
        assert found[res] == pytest.approx(exact, rel=2e-3), res
        assert found[res] == pytest.approx(found[51], rel=2e-3), res
    assert found[5] == pytest.approx(exact, rel=5e-2)
    # a flat surface has sharpness 0, and a non-finite neighbourhood has none
    a, b = _axes(11)
    assert sharpness(a, b, np.full((11, 11), 3.0)) == pytest.approx(0.0, abs=1e-12)
    holed = f(a[:, None], b[None, :])
    holed[5, 6] = np.nan
    assert np.isnan(sharpness(a, b, holed))


def test_anisotropy_of_a_surface_flat_in_one_direction_is_stated_not_infinite():
    from landscape.reports.analysis import anisotropy_text

    a, b = _axes(11)
    flat_beta = landscape_indices(_surface(a, b, np.repeat((2 + a**2)[:, None], 11, axis=1)))
    assert flat_beta["anisotropy"] is None and flat_beta["flat_direction"] == 2
    assert anisotropy_text(flat_beta) == "flat along direction 2"
    flat_alpha = landscape_indices(_surface(a, b, np.repeat((2 + 3 * b**2)[None, :], 11, axis=0)))
    assert flat_alpha["flat_direction"] == 1 and flat_alpha["anisotropy"] is None
    both = landscape_indices(_surface(a, b, np.full((11, 11), 0.25)))
    assert both["flat_direction"] == "both" and both["anisotropy"] is None
    curved = landscape_indices(_surface(a, b, 1 + a[:, None] ** 2 + 4 * b[None, :] ** 2))
    assert curved["flat_direction"] is None and curved["anisotropy"] == pytest.approx(4.0, rel=1e-6)


# --- the loss each network trains on ------------------------------------------------------------------


def test_trained_losses_equal_a_plain_torch_evaluation(run):
    import torch.nn.functional as F

    with open_recording(run) as rec:
        grid = GridOptions(resolution=(5, 3))
        match = critic_landscape(rec, grid, samples=200)
        huber = critic_landscape(rec, grid, samples=200, loss="trained", plane=match.plane)
        actor = actor_landscape(rec, grid, probes=64)
        actor_trained = actor_landscape(rec, grid, probes=64, loss="trained", plane=actor.plane)
        train = rec.scalars("train")
        final_critic = rec.vectors("critic")[1][-1]
        kappa = rec.layouts["critic"]["training_loss"]["kappa"]
        l2 = rec.layouts["actor"]["training_loss"]["l2"]
    assert rec.layouts["critic"]["training_loss"]["kind"] == "huber" and l2 > 0
    assert "Huber" in huber.loss and "match" in match.loss and f"{l2:g}" in actor_trained.loss
    assert huber.plane is match.plane and np.array_equal(huber.alphas, match.alphas)
    x, u, y = _at_samples(train, huber, "state", "action", "td_target")
    for i, j in [(0, 0), (4, 2), (2, 1), (3, 0)]:
        with torch.no_grad():
            expected = float(F.huber_loss(_critic_module(_grid_weights(huber, i, j))(x, u), y, delta=kappa))
        assert huber.values[i, j] == pytest.approx(expected, rel=1e-4), (i, j)
    (probes,) = _at_samples(train, actor, "state")
    critic = _critic_module(final_critic)
    for i, j in [(0, 0), (4, 2), (2, 1)]:
        weights = _grid_weights(actor, i, j)
        with torch.no_grad():
            plain = float(critic(probes, _actor_module(weights)(probes)).mean())
        penalty = 0.5 * l2 * float(np.sum(weights.astype(np.float32).astype(np.float64) ** 2))
        assert actor.values[i, j] == pytest.approx(plain, rel=1e-4, abs=1e-6), (i, j)
        assert actor_trained.values[i, j] == pytest.approx(plain + penalty, rel=1e-4, abs=1e-6), (i, j)


def test_trained_loss_needs_a_recording_that_states_it(tmp_path, cli):
    path = tmp_path / "old.mcap"
    _linear_recording(path, np.ones(10), np.random.default_rng(0).normal(size=(4, 11)).astype(np.float32))
    with open_recording(path) as rec:
        critic_landscape(rec, GridOptions(resolution=5), samples=20)  # the paper's loss needs no statement
        with pytest.raises(AnalysisError, match="training loss") as err:
            critic_landscape(rec, GridOptions(resolution=5), samples=20, loss="trained")
        assert str(path) in str(err.value)
        with pytest.raises(AnalysisError, match="training loss"):
            analyse(rec, AnalysisOptions(resolution=5, trained_loss=True))
    out = tmp_path / "old.analysis.rrd"
    done = cli("analyze", str(path), "--trained-loss", "-o", str(out))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert str(path) in done.stderr.strip().splitlines()[-1] and "training loss" in done.stderr
    assert not out.exists() and not out.with_suffix(".npz").exists()


# --- a run whose actor never moves -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def frozen_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("frozen")
    config = VARIANTS["target"].replace(actor_freeze_steps=10**6)
    agents = output_paths(out, [config], [0])
    train_agents(agents, episodes=2, steps=150, weights_every=25, rrd=False, progress=False)
    return agents[0].path


_NOT_A_NUMBER = re.compile(r"\b(?:nan|[-+]?inf(?:inity)?)\b", re.IGNORECASE)


def test_a_frozen_actor_is_stated_in_words_never_as_nan(frozen_run, tmp_path, capsys):
    out = tmp_path / "frozen.rrd"
    argv = ["analyze", str(frozen_run), "-o", str(out), "--resolution", "11", "--samples", "128"]
    assert landscape.cli.main([*argv, "--probes", "64", "--trained-loss"]) == 0
    stdout = capsys.readouterr().out
    report = out.with_suffix(".md").read_text()
    for text in (stdout, report):
        assert not _NOT_A_NUMBER.search(text), _NOT_A_NUMBER.search(text)
        assert "random plane: the actor never moved" in text
        assert "the actor never moved (every checkpoint is the same)" in text
    assert "explained variance: none (random plane: the actor never moved)" in report
    arrays = np.load(out.with_suffix(".npz"))
    assert str(arrays["critic_plane_kind"]) == "pca" and str(arrays["actor_plane_kind"]) == "random"
    assert str(arrays["critic_trained_plane_kind"]) == "pca"
    assert str(arrays["actor_trained_plane_kind"]) == "random"
    assert bool(arrays["actor_td_frozen"])
    # the report says which loss each surface shows; the target variant trains its critic on ½e²
    for title, loss in (
        ("Critic match loss landscape", "the paper's critic match loss"),
        ("Actor loss landscape", "the paper's actor loss"),
        ("Critic training loss landscape", "mean ½(J(x, u) − y)²"),
        ("Actor training loss landscape", "+ ½·0.1·‖w‖²"),
    ):
        section = report.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]
        assert "- loss shown: " in section and loss in section, title
    np.testing.assert_allclose(arrays["critic_trained_values"], 0.5 * arrays["critic_values"], rtol=1e-5)
    assert "time step 0.01 s; torque limit ±0.5 N·m" in report
    import rerun as rr

    entities = {str(c.entity_path) for c in rr.chunk.RrdReader(str(out)).store().stream()}
    for name in ("critic_trained_landscape", "actor_trained_landscape"):
        assert f"/analysis/{name}/surface" in entities


def test_run_views_are_the_papers_figures():
    rows = run_rows("v/seed0", trained_loss=True)
    titles = [[view.name for view in row.contents] for row in rows]
    assert titles == [
        ["Quaternions", "Angular velocity", "Control torque"],
        [
            "Critic match loss landscape",
            "Actor loss landscape",
            "Critic training loss landscape",
            "Actor training loss landscape",
        ],
        ["TD by episode", "Actor weight with time and TD", "State with TD"],
    ]
    assert all(view.origin.startswith("v/seed0/") for row in rows for view in row.contents)
    assert len(run_rows("r").surfaces.contents) == 2
    tabs = [t.name for t in run_views("r", "basic-seed0")]
    assert tabs == [f"basic-seed0: {row}" for row in ("Loss surfaces", "TD", "Last episode", "First → last")]
    with_timeline = [t.name for t in run_views("r", "b", timeline=("sharpness", "lambda_max"))]
    assert with_timeline[-2:] == ["b: Along training", "b: Indices along training"]


# --- a user's own networks (recorded as programs) ---------------------------------------------------------


class _ResidualCritic(torch.nn.Module):
    """A two-input critic that is not a plain MLP: concat, LayerNorm, ReLU and a residual block."""

    def __init__(self, obs: int = 3, act: int = 1, hidden: int = 16) -> None:
        super().__init__()
        self.inp = torch.nn.Linear(obs + act, hidden)
        self.norm = torch.nn.LayerNorm(hidden)
        self.block = torch.nn.Linear(hidden, hidden)
        self.out = torch.nn.Linear(hidden, 1)

    def forward(self, x, a):
        h = torch.relu(self.norm(self.inp(torch.cat([x, a], dim=-1))))
        return self.out(h + torch.relu(self.block(h)))


class _ScaledActor(torch.nn.Module):
    """CleanRL's TD3 actor shape: tanh output mapped to the action box by registered buffers."""

    def __init__(self, obs: int = 3, act: int = 1, hidden: int = 16) -> None:
        super().__init__()
        self.fc1, self.fc_mu = torch.nn.Linear(obs, hidden), torch.nn.Linear(hidden, act)
        self.register_buffer("action_scale", torch.tensor([2.0]))
        self.register_buffer("action_bias", torch.tensor([0.5]))

    def forward(self, x):
        return torch.tanh(self.fc_mu(torch.relu(self.fc1(x)))) * self.action_scale + self.action_bias


def _program_recording(path: Path, objective: str, steps: int = 300, checkpoints: int = 8) -> dict:
    """A recording of a user's agent as ``agents.recorder`` writes it: programs as attachments, vectors
    in named-parameter order, a ``train`` stream of transitions with TD targets."""
    import json

    from analysis.programs import export_program

    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    modules = {"actor": _ScaledActor(), "critic": _ResidualCritic()}
    rec = Recorder(path, config={"objective": objective, "gamma": 0.99, "task": {"dt": 0.05}})
    rec.add_step_stream(
        "train",
        [FieldSpec("state", (3,)), FieldSpec("action", (1,)), FieldSpec("td_target"), FieldSpec("td_error"),
         FieldSpec("terminal", (), "bool")],
    )  # fmt: skip
    examples = {"actor": (torch.zeros(1, 3),), "critic": (torch.zeros(1, 3), torch.zeros(1, 1))}
    for name, module in modules.items():
        program = export_program(module, examples[name], name=name)
        dim = program["dim"]
        rec.add_attachment(f"program/{name}.json", "application/json", json.dumps(program).encode())
        rec.add_vector_stream(
            name, dim, {"network": name, "kind": "program", "program": f"program/{name}.json"}
        )
    rec.start()
    x, a = rng.normal(size=(steps, 3)), rng.uniform(-1.5, 2.5, size=(steps, 1))
    y = np.sin(x[:, 0]) + a[:, 0] ** 2
    for s in range(steps):
        rec.record_step("train", s, s // 100, (s % 100) * 0.05, state=x[s], action=a[s], td_target=y[s],
                        td_error=0.0, terminal=False)  # fmt: skip
    trajectory = {}
    for name, module in modules.items():
        flat = torch.nn.utils.parameters_to_vector(module.parameters()).detach().numpy()
        drift = rng.normal(size=(2, flat.size)) * 0.05
        trajectory[name] = np.stack(
            [flat + np.cos(t) * drift[0] + t * drift[1] for t in np.linspace(0, 2, checkpoints)]
        ).astype(np.float32)
        for k, w in enumerate(trajectory[name]):
            rec.record_vector(name, k * (steps // checkpoints), 0, 0.0, w)
    rec.close()
    return trajectory


def _into(module: torch.nn.Module, flat) -> torch.nn.Module:
    torch.nn.utils.vector_to_parameters(torch.as_tensor(np.asarray(flat, np.float32)), module.parameters())
    return module


@pytest.mark.parametrize("objective", ["reward", "cost"])
def test_user_networks_grids_equal_their_own_module_evaluated_point_by_point(tmp_path, objective):
    path = tmp_path / "user.mcap"
    _program_recording(path, objective)
    with open_recording(path) as rec:
        grid = GridOptions(resolution=(7, 5))
        critic = critic_landscape(rec, grid, samples=120)
        actor = actor_landscape(rec, grid, probes=40)
        train = rec.scalars("train")
        final_critic = rec.vectors("critic")[1][-1]
    assert critic.values.shape == (7, 5) and actor.values.shape == (7, 5)
    assert critic.plane.kind == "pca" and actor.plane.kind == "pca"
    x, a, y = _at_samples(train, critic, "state", "action", "td_target")
    for i, j in [(0, 0), (6, 4), (3, 2), (1, 3), (5, 0)]:
        with torch.no_grad():
            expected = float(
                ((_into(_ResidualCritic(), _grid_weights(critic, i, j))(x, a)[:, 0] - y) ** 2).mean()
            )
        assert critic.values[i, j] == pytest.approx(expected, rel=1e-5), (i, j)
    (probes,) = _at_samples(train, actor, "state")
    q = _into(_ResidualCritic(), final_critic)
    sign = -1.0 if objective == "reward" else 1.0  # the surface is always "lower is better"
    for i, j in [(0, 0), (6, 4), (3, 2), (2, 1)]:
        with torch.no_grad():
            value = float(q(probes, _into(_ScaledActor(), _grid_weights(actor, i, j))(probes)).mean())
        assert actor.values[i, j] == pytest.approx(sign * value, rel=1e-5, abs=1e-6), (i, j)
    assert ("negated" in actor.loss) == (objective == "reward")


def test_a_user_recording_analyses_end_to_end_without_spacecraft_facts(tmp_path, cli):
    path = tmp_path / "user.mcap"
    _program_recording(path, "reward")
    out = tmp_path / "user.analysis.rrd"
    done = cli("analyze", str(path), "-o", str(out), "--resolution", "9")
    assert done.returncode == 0, done.stderr
    report = out.with_suffix(".md").read_text()
    assert "attitude" not in report and "torque" not in report and "negated" in report
    verify = subprocess.run([*RERUN, "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr


@pytest.mark.parametrize(
    ("tamper", "text"),
    [
        (lambda p: p["nodes"][0].update(op="builtins.eval"), "not supported"),
        (lambda p: p.update(version=99), "version"),
    ],
)
def test_a_tampered_program_attachment_is_refused_and_nothing_runs(tmp_path, tamper, text, cli):
    import json

    from analysis.programs import export_program

    path = tmp_path / "bad.mcap"
    program = export_program(_ResidualCritic(), (torch.zeros(1, 3), torch.zeros(1, 1)), name="critic")
    tamper(program)
    rec = Recorder(path, config={"objective": "reward", "task": {"dt": 1.0}})
    rec.add_step_stream(
        "train", [FieldSpec("state", (3,)), FieldSpec("action", (1,)), FieldSpec("td_target")]
    )
    rec.add_attachment("program/critic.json", "application/json", json.dumps(program).encode())
    rec.add_vector_stream("critic", program["dim"], {"kind": "program", "program": "program/critic.json"})
    rec.start()
    for s in range(4):
        rec.record_step("train", s, 0, 0.0, state=np.zeros(3), action=np.zeros(1), td_target=0.0)
        rec.record_vector("critic", s, 0, 0.0, np.zeros(program["dim"], np.float32))
    rec.close()
    out = tmp_path / "bad.analysis.rrd"
    done = cli("analyze", str(path), "-o", str(out))
    assert done.returncode == 2 and "Traceback" not in done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert str(path) in last and text in last
    assert not out.exists()


def test_a_layout_of_an_unknown_network_kind_is_refused(tmp_path):
    path = tmp_path / "odd.mcap"
    rec = Recorder(path)
    rec.add_step_stream(
        "train", [FieldSpec("state", (3,)), FieldSpec("action", (1,)), FieldSpec("td_target")]
    )
    rec.add_vector_stream("critic", 4, {"kind": "transformer"})
    rec.start()
    for s in range(3):
        rec.record_step("train", s, 0, 0.0, state=np.zeros(3), action=np.zeros(1), td_target=0.0)
        rec.record_vector("critic", s, 0, 0.0, np.zeros(4, np.float32))
    rec.close()
    with open_recording(path) as r, pytest.raises(AnalysisError, match="unknown kind of network") as err:
        critic_landscape(r, GridOptions(resolution=5), samples=3)
    assert str(path) in str(err.value)


# --- the fast grid (the plane's algebra) --------------------------------------------------------------


def _plain_mlp_loss(spec, flat, x, y, kind, kappa):
    """A plain re-implementation: one network at a time, nn.Linear's convention, float32."""
    h, offset = x * torch.as_tensor(spec.input_scale), 0
    sizes = spec.sizes
    for n, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w = flat[offset : offset + o * i].reshape(o, i)
        b = flat[offset + o * i : offset + o * i + o]
        offset += o * i + o
        h = h @ w.T + b
        if n < len(sizes) - 2:
            h = torch.tanh(h)
    if spec.output_activation == "tanh":
        h = torch.tanh(h)
    e = (h[:, 0] * spec.output_scale).double() - y.double()
    if kind == "squared":
        return float((e**2).mean())
    if kind == "half":
        return float((0.5 * e**2).mean())
    return float(torch.where(e.abs() <= kappa, 0.5 * e**2, kappa * (e.abs() - 0.5 * kappa)).mean())


@pytest.mark.parametrize(
    ("sizes", "output_activation", "output_scale"),
    [([10, 64, 64, 1], "identity", 1.0), ([5, 16, 1], "tanh", 2.0), ([4, 8, 12, 6, 1], "identity", 0.5)],
)
def test_the_fast_grid_equals_a_per_point_evaluation_with_and_without_the_algebra(
    sizes, output_activation, output_scale
):
    from analysis import critic_match_loss, critic_training_loss, evaluate_plane
    from analysis.fastgrid import applies

    rng = np.random.default_rng(3)
    spec = MLPSpec(sizes, output_activation, output_scale, rng.uniform(0.5, 2, sizes[0]).astype(np.float32))
    dim = spec.num_params
    plane = Plane(rng.standard_normal(dim) * 0.3, rng.standard_normal((2, dim)) * 0.05, np.full(2, np.nan),
                  np.zeros((0, 2)), np.zeros(0))  # fmt: skip
    x, y = torch.randn(300, sizes[0]), torch.randn(300)
    alphas, betas = np.linspace(-2, 2, 7), np.linspace(-1, 3, 5)  # non-square, asymmetric
    losses = [
        ("squared", 0.0, critic_match_loss(spec, x, y)),
        ("huber", 0.3, critic_training_loss(spec, x, y, {"kind": "huber", "kappa": 0.3})),
        ("half", 0.0, critic_training_loss(spec, x, y, {"kind": "half_squared"})),
    ]
    for kind, kappa, loss in losses:
        assert applies(loss)
        # 3 grid points per chunk, the last chunk partial: buffers reused across chunks
        budget = 3 * loss.point_bytes
        fast = evaluate_plane(
            plane, alphas, betas, loss, device=torch.device("cpu"), memory_budget=budget, algebra=True
        )
        plain = evaluate_plane(plane, alphas, betas, loss, device=torch.device("cpu"))
        assert fast.shape == plain.shape == (7, 5)
        for i, j in [(0, 0), (6, 4), (3, 1), (1, 3), (5, 0), (2, 4)]:
            point = plane.origin + alphas[i] * plane.directions[0] + betas[j] * plane.directions[1]
            w = torch.as_tensor(point.astype(np.float32))
            expected = _plain_mlp_loss(spec, w, x, y, kind, kappa)
            assert fast[i, j] == pytest.approx(expected, rel=2e-5), (kind, i, j)
            assert plain[i, j] == pytest.approx(expected, rel=2e-5), (kind, i, j)


def _evaluation_recording(path, final_error_deg, final_rate, terminated, saturated_steps, n=100):
    """A run with only a greedy evaluation episode, whose outcome is known by construction."""
    from agents.train import EVALUATION_FIELDS

    config = {"task": {"dt": 0.01, "max_torque": 0.5}, "saturation_threshold": 0.99}
    rec = Recorder(path, config=config)
    rec.add_step_stream("evaluation", EVALUATION_FIELDS)
    rec.start()
    action = np.full((n, 3), 0.1)
    action[:saturated_steps, 0] = -0.5  # one component of each of these steps at the limit
    terminal = np.zeros(n, bool)
    terminal[-1] = terminated
    values = dict(
        state=np.zeros((n, 7)),
        action=action,
        cost=np.ones(n),
        attitude_error=np.linspace(1.0, np.deg2rad(final_error_deg), n),
        angular_rate=np.linspace(0.5, final_rate, n),
        terminal=terminal,
    )
    steps = np.arange(1000, 1000 + n)
    times = np.arange(n) * 0.01
    rec.record_steps("evaluation", steps, np.full(n, 7), times, np.full(n, rec.now_ns()), values)
    rec.close()


def test_evaluation_success_is_computed_from_the_recorded_stream(tmp_path):
    from types import SimpleNamespace

    from analysis.trajectories import evaluation_outcome
    from landscape.reports.study import _evaluation_lines

    # (final error °, final ‖ω‖, terminated, saturated steps of 100 → 1/3 of their components) → success
    cases = {
        "success": ((0.5, 0.005, False, 14), True),  # 14/300 = 4.7 % saturated
        "error": ((1.5, 0.005, False, 0), False),
        "rate": ((0.5, 0.02, False, 0), False),
        "terminated": ((0.5, 0.005, True, 0), False),
        "saturated": ((0.5, 0.005, False, 15), False),  # 5 %: not below 5 %
        "success2": ((0.9, 0.0099, False, 0), True),
    }
    outcomes = {}
    for name, (args, expected) in cases.items():
        _evaluation_recording(tmp_path / f"{name}.mcap", *args)
        with open_recording(tmp_path / f"{name}.mcap") as rec:
            outcomes[name] = evaluation_outcome(rec)
        assert outcomes[name]["success"] is expected, name
        assert outcomes[name]["steps"] == 100
    assert outcomes["saturated"]["saturation_fraction"] == pytest.approx(15 / 300)
    assert outcomes["error"]["final_attitude_error_deg"] == pytest.approx(1.5)
    # the study's report counts those successes per variant
    td = {"final_attitude_error_deg": np.array([5.7]), "terminated": np.array([False])}
    runs = [
        SimpleNamespace(analysis=SimpleNamespace(evaluation=o, td_by_episode=td)) for o in outcomes.values()
    ]
    result = SimpleNamespace(runs={"remedy": runs})
    (row,) = [line for line in _evaluation_lines(result) if line.startswith("| remedy |")]
    assert row.startswith("| remedy | 2/6 | 1/6 |")


def test_the_report_sets_a_working_variant_beside_the_papers_explanation():
    """The "why it works" paragraph states what the variant is and whether its actor anisotropy and
    saturation are below the paper variants' (the paper's explanation), from the numbers given."""
    from types import SimpleNamespace

    from landscape.reports.study import _why_it_works

    def run(success: bool, anisotropy: float, saturation: float):
        td = {"saturation_fraction": np.array([saturation])}
        return SimpleNamespace(
            analysis=SimpleNamespace(
                evaluation={"success": success},
                td_by_episode=td,
                actor_indices={"anisotropy": anisotropy},
            )
        )

    paper = [run(False, 40.0, 0.6), run(False, 20.0, 0.2)]  # mean anisotropy 30, saturation 40 %
    fits = _why_it_works("remedy", [run(True, 3.0, 0.0), run(False, 5.0, 0.0)], paper)
    assert "(1/2 greedy successes)" in fits and "quadratic critic" in fits and "linear actor" in fits
    assert "less anisotropic" in fits and "(mean 4 vs 30)" in fits and "consistent with" in fits
    wedge = _why_it_works("remedy", [run(True, 90.0, 0.0)], paper)
    assert "more anisotropic" in wedge and "not explained by" in wedge
    flat = _why_it_works("remedy", [run(True, None, 0.0), run(True, None, 0.0)], paper)
    assert "flat in one direction in 2/2" in flat and "0.0% (the paper's variants: 40.0%)" in flat
    assert "not what the paper's explanation predicts" in flat
    unknown = _why_it_works("remedy", [run(True, float("nan"), 0.0)], paper)
    assert "Too few finite actor anisotropies" in unknown


def test_a_run_without_an_evaluation_stream_has_no_outcome(tmp_path):
    from analysis.trajectories import evaluation_outcome

    rec = Recorder(tmp_path / "plain.mcap", config={})
    rec.add_step_stream("train", [FieldSpec("x")])
    rec.start()
    rec.close()
    with open_recording(tmp_path / "plain.mcap") as r:
        assert evaluation_outcome(r) is None


def _degrees_after(task: AttitudeTask, state: np.ndarray, action: np.ndarray) -> float:
    """The attitude error, in degrees, of the state a recorded transition (x_t, u_t) leads to: one
    simulator step from x_t under the applied u_t, then 2·atan2(‖q_v‖, |q0|) of its quaternion alone."""
    batch = SpacecraftBatch(1, task)
    batch.reset(attitude=state[:4], angular_velocity=state[4:])
    q = batch.step(action[None])[0][0, :4]
    return float(np.degrees(2 * np.arctan2(np.linalg.norm(q[1:]), abs(q[0]))))


def test_attitude_errors_are_degrees_in_the_api_the_npz_and_the_report(run, tmp_path, cli):
    """Recorded: radians; derived: degrees, named ``_deg``. The final attitude errors of the greedy
    evaluation and of the last training episode, computed here from the recorded states and torques
    alone, are the API's ``_deg`` values and the ``.npz`` keys ``landscape analyze`` writes."""
    from analysis.trajectories import evaluation_outcome, td_by_episode
    from landscape.reports.analysis import fmt

    with open_recording(run) as rec:
        task = AttitudeTask(**rec.config["task"])
        ev, train = rec.scalars("evaluation"), rec.scalars("train")
        outcome, td = evaluation_outcome(rec), td_by_episode(rec)
    last = train["episode"] == train["episode"].max()
    evaluation_deg = _degrees_after(task, ev["state"][-1], ev["action"][-1])
    training_deg = _degrees_after(task, train["state"][last][-1], train["action"][last][-1])
    assert evaluation_deg > 0.01 and training_deg > 0.01  # degrees and radians differ here
    assert "final_attitude_error" not in outcome and "final_attitude_error" not in td
    assert outcome["final_attitude_error_deg"] == pytest.approx(evaluation_deg, rel=1e-9)
    assert td["final_attitude_error_deg"][-1] == pytest.approx(training_deg, rel=1e-9)
    assert ev["attitude_error"][-1] == pytest.approx(np.radians(evaluation_deg), rel=1e-9)  # recorded: rad

    out = tmp_path / "deg.rrd"
    done = cli("analyze", str(run), "-o", str(out), "--resolution", "5", "--samples", "64", "--probes", "16")
    assert done.returncode == 0, done.stderr
    with np.load(out.with_suffix(".npz")) as z:
        assert {"evaluation_final_attitude_error", "td_by_episode_final_attitude_error"}.isdisjoint(z.files)
        assert z["evaluation_final_attitude_error_deg"].shape == ()
        assert float(z["evaluation_final_attitude_error_deg"]) == outcome["final_attitude_error_deg"]
        by_episode = z["td_by_episode_final_attitude_error_deg"]
    np.testing.assert_array_equal(by_episode, td["final_attitude_error_deg"])
    report = out.with_suffix(".md").read_text()
    assert f"final attitude error {fmt(outcome['final_attitude_error_deg'])}°" in report
    assert f"final attitude error {fmt(td['final_attitude_error_deg'][-1])}°" in report


def test_the_episode_end_checkpoint_set_is_the_papers(tmp_path):
    agents = output_paths(tmp_path / "ck", [VARIANTS["basic"]], [2])
    train_agents(agents, episodes=5, steps=120, weights_every=40, progress=False, rrd=False)
    options = AnalysisOptions(resolution=5, samples=64, probes=16, checkpoints="episode-ends")
    with open_recording(agents[0].path) as rec:
        ends = rec.scalars("episodes")["step"]
        all_steps, critic_weights = rec.vectors("critic")
        a = analyse(rec, options)
        everything = analyse(rec, AnalysisOptions(resolution=5, samples=64, probes=16))
    assert len(all_steps) > len(ends) >= 3  # the stride adds checkpoints the paper's set leaves out
    np.testing.assert_array_equal(a.critic.checkpoint_steps, ends)
    np.testing.assert_array_equal(everything.critic.checkpoint_steps, all_steps)
    # the plane is the PCA of the episode-end weights alone (sklearn on the rows, relative to the last)
    rows = critic_weights[np.isin(all_steps, ends)].astype(np.float64)
    ref = PCA(2, svd_solver="full").fit(rows - rows[-1])
    ratio = a.critic.plane.explained_variance_ratio
    np.testing.assert_allclose(ratio, ref.explained_variance_ratio_, rtol=1e-9)
    with pytest.raises(AnalysisError, match="checkpoints must be one of"):
        AnalysisOptions(checkpoints="every-other")
