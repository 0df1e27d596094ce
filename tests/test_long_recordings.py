"""Long recordings read in bounded memory: the streaming readers (chunk by chunk, chosen rows, chosen
columns) give what the same data read whole gives, and `landscape analyze`'s peak memory does not
grow with the number of steps.

The recordings are synthetic trainer runs written by the Recorder (benchmarks/long_recording_bench.py,
whose 0.2/2/20-million-step figures are in docs/benchmarks.md), long enough here for many chunks."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from analysis import trajectories
from analysis.planes import pca_plane
from telemetry import open_recording

_spec = importlib.util.spec_from_file_location(
    "long_recording_bench", Path(__file__).parents[1] / "benchmarks" / "long_recording_bench.py"
)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

STEPS = 50_000  # 7 chunks of the train stream


@pytest.fixture(scope="module")
def long_run(tmp_path_factory) -> Path:
    return bench.synthetic_run(tmp_path_factory.mktemp("long") / "run.mcap", STEPS, checkpoints=40)


@pytest.fixture(scope="module")
def without_summaries(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("long") / "bare.mcap"
    return bench.synthetic_run(path, 12_345, checkpoints=10, episodes=False)


def test_chunks_chosen_rows_and_chosen_columns_are_the_stream_read_whole(long_run):
    with open_recording(long_run) as rec:
        whole = rec.scalars("train")
        chunks = list(rec.iter_scalars("train", ("step", "td_error")))
        rows = np.array([0, 1, 8191, 8192, 8193, 30_000, STEPS - 1])
        picked = rec.take("train", rows)
        counted = rec.num_records("train")
        columns = rec.scalars("train", ("state",))
    assert len(chunks) > 5 and counted == STEPS == len(whole["step"])
    np.testing.assert_array_equal(np.concatenate([c["step"] for c in chunks]), whole["step"])
    np.testing.assert_array_equal(np.concatenate([c["td_error"] for c in chunks]), whole["td_error"])
    assert set(picked) == set(whole)
    for name, values in whole.items():
        np.testing.assert_array_equal(picked[name], values[rows], err_msg=name)
        assert picked[name].dtype == values.dtype
    assert list(columns) == ["state"]
    np.testing.assert_array_equal(columns["state"], whole["state"])


def test_streamed_trajectories_equal_plain_whole_array_computations(long_run):
    with open_recording(long_run) as rec:
        train = rec.scalars("train")
        steps, weights = rec.vectors("actor")
        actor_td = trajectories.actor_td_trajectory(rec)
        state_td = trajectories.state_td(rec, max_points=500)
        last = trajectories.last_episode_traces(rec)
    # the mean TD over each checkpoint's window of steps, by a plain loop over the whole column
    previous = -1
    for k, step in enumerate(steps):
        window = train["td_error"][(train["step"] > previous) & (train["step"] <= step)]
        assert actor_td.td_error[k] == pytest.approx(
            window.mean() if len(window) else 0.0, rel=1e-9, abs=1e-12
        )
        assert actor_td.td_abs[k] == pytest.approx(np.abs(window).mean() if len(window) else 0.0, rel=1e-9)
        previous = step
    np.testing.assert_allclose(actor_td.pc1, pca_plane(weights).coords[:, 0])
    # the state PCA, by scikit-learn on every state at once
    from sklearn.decomposition import PCA

    pca = PCA(n_components=1).fit(train["state"])
    assert state_td.explained_variance == pytest.approx(pca.explained_variance_ratio_[0], rel=1e-9)
    rows = np.searchsorted(train["step"], state_td.steps)
    np.testing.assert_allclose(state_td.pc1, pca.transform(train["state"][rows])[:, 0], rtol=1e-7, atol=1e-10)
    np.testing.assert_array_equal(state_td.td_error, train["td_error"][rows])
    # the last episode, by a mask over the whole stream
    mask = train["episode"] == train["episode"].max()
    assert last["episode"] == train["episode"].max()
    np.testing.assert_array_equal(last["step"], train["step"][mask])
    np.testing.assert_array_equal(last["torque"], train["action"][mask])


def test_per_episode_sums_from_the_steps_equal_a_plain_group_by(without_summaries):
    with open_recording(without_summaries) as rec:
        train = rec.scalars("train")
        by_episode = trajectories.td_by_episode(rec)
    episodes = np.unique(train["episode"])
    np.testing.assert_array_equal(by_episode["episode"], episodes)
    for i, e in enumerate(episodes):
        td = train["td_error"][train["episode"] == e]
        assert by_episode["mean_td"][i] == pytest.approx(td.mean(), rel=1e-9, abs=1e-12)
        assert by_episode["std_td"][i] == pytest.approx(td.std(), rel=1e-6, abs=1e-9)
        assert by_episode["mean_abs_td"][i] == pytest.approx(np.abs(td).mean(), rel=1e-9)
        assert by_episode["terminated"][i] == train["terminal"][train["episode"] == e].any()
        final = np.rad2deg(train["attitude_error"][train["episode"] == e][-1])
        assert by_episode["final_attitude_error_deg"][i] == pytest.approx(final)


def _peak_rss_mb(*command: str) -> float:
    wrapper = (
        "import resource, subprocess, sys\n"
        "done = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
        "assert done.returncode == 0, done.stderr\n"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
    )
    done = subprocess.run([sys.executable, "-c", wrapper, sys.executable, "-m", "landscape.cli", *command],
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert done.returncode == 0, done.stderr
    return int(done.stdout) / 1024


@pytest.mark.slow
def test_analyze_peak_memory_does_not_grow_with_the_steps(tmp_path):
    """A run eight times longer (the same checkpoints): the same peak RSS within 60 MB, where holding
    its steps whole would add ~800 bytes each, ~1.1 GB here."""
    peaks = []
    for steps in (200_000, 1_600_000):
        path = bench.synthetic_run(tmp_path / f"run-{steps}.mcap", steps)
        peaks.append(_peak_rss_mb("analyze", str(path), "--resolution", "11", "--no-progress"))
        path.unlink()
    assert peaks[1] < peaks[0] + 60, peaks


def test_rows_in_any_order_and_a_reused_row_array_read_the_rows_asked(long_run):
    from analysis.recorded import TrainRows

    with open_recording(long_run) as rec:
        whole = rec.scalars("train", ("td_error",))["td_error"]
        rows = np.array([40_000, 3, 3, 17_000, 0])
        np.testing.assert_array_equal(TrainRows(rec).at("td_error", rows), whole[rows])
        asked = np.array([1, 2, 3])
        first = rec.take("train", asked)["td_error"]
        asked += 10  # the caller's array changes: the next take reads the new rows
        np.testing.assert_array_equal(first, whole[[1, 2, 3]])
        np.testing.assert_array_equal(rec.take("train", asked)["td_error"], whole[[11, 12, 13]])


def test_the_state_pca_of_wide_states_is_fitted_on_the_thinned_points(tmp_path):
    """States of 300 values (wider than a scatter matrix is kept for): scikit-learn's PCA of the
    thinned points, here every point."""
    from sklearn.decomposition import PCA

    from telemetry import FieldSpec, Recorder

    rng = np.random.default_rng(0)
    states = rng.normal(size=(400, 300)) * np.linspace(3, 0.1, 300)
    path = tmp_path / "wide.mcap"
    rec = Recorder(path, config={"task": {"dt": 1.0}})
    rec.add_step_stream("train", [FieldSpec("state", (300,)), FieldSpec("td_error")])
    rec.start()
    for s, x in enumerate(states):
        rec.record_step("train", s, 0, float(s), state=x, td_error=float(x[0]))
    rec.close()
    with open_recording(path) as r:
        got = trajectories.state_td(r)
    pca = PCA(n_components=1).fit(states)
    assert got.explained_variance == pytest.approx(pca.explained_variance_ratio_[0], rel=1e-9)
    np.testing.assert_allclose(got.pc1, pca.transform(states)[:, 0], rtol=1e-7, atol=1e-9)
