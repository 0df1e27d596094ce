"""`landscape analyze --ray`: the grids, timeline and Hessians as Ray tasks give the local analysis's
numbers to the bit (every .npz array, and the report).

The tasks run with one torch/BLAS thread; the comparisons hold the local analysis (and the driver) to
one thread too, since the thread count alone changes the last bits of some results (float64 GEMMs in
the Hessians of recorded programs, numpy's projections in the driver). One local Ray cluster of 2 CPUs
serves the module."""

from __future__ import annotations

import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_limits

import landscape.cli
from agents.config import VARIANTS
from agents.train import output_paths, train_agents
from analysis import AnalysisError, GridOptions, actor_landscape, budgets, check_resolution, critic_landscape
from analysis.executor import hold_threads
from analysis.grids import grid_spans
from analysis.run import AnalysisOptions
from landscape.analyze import analyse_file
from landscape.ray_analysis import RayExecutor, ray_executor
from telemetry import open_recording

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(resolution=7, samples=128, probes=64)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A tiny recorded run whose critic and actor both move."""
    config = VARIANTS["stabilized-tps"].replace(actor_freeze_steps=100, actor_every=2)
    (agent,) = output_paths(tmp_path_factory.mktemp("distributed"), [config], [0])
    train_agents([agent], episodes=2, steps=300, weights_every=50, rrd=False, progress=False)
    return agent.path


@pytest.fixture(scope="module")
def executor():
    """A local cluster of 2 CPUs, started (and shut down) as `landscape analyze --ray` starts its own."""
    pytest.importorskip("ray")
    with ray_executor(num_cpus=2) as ex:
        yield ex


@contextmanager
def one_thread():
    """This process held to one torch and BLAS thread, as each task is."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(1):
            yield
    finally:
        torch.set_num_threads(threads)


def assert_same_npz(a: Path, b: Path) -> None:
    with np.load(a) as x, np.load(b) as y:
        assert sorted(x.files) == sorted(y.files)
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key], err_msg=key, strict=True)


def _both(mcap: Path, tmp_path: Path, executor, **options) -> tuple[Path, Path]:
    """The .rrd of the local analysis and of the distributed one, with the same ``options``."""
    opts = AnalysisOptions(**SMALL, **options)
    with one_thread():
        _, local = analyse_file(mcap, tmp_path / "local.rrd", opts)
        _, spread = analyse_file(mcap, tmp_path / "ray.rrd", opts, executor=executor)
    return local, spread


def _closed_port() -> int:
    """A loopback port where nothing listens (bound, then released)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _a_ray_cluster_runs() -> bool:
    import psutil

    return any("gcs_server" in (p.info["name"] or "") for p in psutil.process_iter(["name"]))


# Before the tests that connect this process to a cluster (a connected process keeps its connection).
@pytest.mark.parametrize("address", ["closed port", "auto"])
def test_an_address_without_a_cluster_is_one_line_and_writes_nothing(run, tmp_path, cli, address):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("this process is connected to a Ray cluster: it would keep that connection")
    if address == "auto" and _a_ray_cluster_runs():
        pytest.skip("a Ray cluster runs on this machine: `auto` would join it")
    address = f"127.0.0.1:{_closed_port()}" if address == "closed port" else address
    beside_run = sorted(run.parent.iterdir())
    for args in (
        ["analyze", run, "-o", tmp_path / "x.rrd", "--ray", "--address", address],
        ["analyze", run, "--ray", "--address", address],  # the outputs' default place: beside the run
        ["sweep", ROOT / "examples" / "sweep.toml", "--out", tmp_path / "sweep", "--address", address],
        ["sweep", ROOT / "examples" / "sweep.toml", "--out", tmp_path / "a" / "b", "--address", address],
    ):
        out = cli(*args)
        assert out.returncode == 2, out.stderr
        err = out.stderr.strip().splitlines()
        assert len(err) == 1 and f"--address {address}" in err[0] and "Traceback" not in out.stderr, err
    # a refused start leaves nothing new: no output file, no --out folder (nor its parents)
    assert list(tmp_path.iterdir()) == []
    assert sorted(run.parent.iterdir()) == beside_run


@pytest.mark.parametrize(
    ("n", "chunk", "parts"), [(49, 4, 5), (49, 100, 8), (48, 4, 3), (7, 1, 16), (1, 3, 2)]
)
def test_grid_spans_are_whole_chunks_covering_the_grid_once(n, chunk, parts):
    spans = grid_spans(n, chunk, parts)
    assert spans[0][0] == 0 and spans[-1][1] == n and len(spans) <= parts
    assert all(stop == start for (_, stop), (start, _) in zip(spans[:-1], spans[1:]))
    assert all(start % chunk == 0 and start < stop for start, stop in spans)
    assert grid_spans(n, chunk, 1) == [(0, n)]  # how a local analysis evaluates it


@pytest.mark.slow
def test_a_grid_cut_into_uneven_spans_equals_the_grid_in_one_piece(run, executor):
    import ray

    # 63 grid points in chunks of 4 (the critic's; the last one short) or 1 (the actor's), handed out
    # as 5 spans of whole chunks
    five = RayExecutor(ray, parts=5)
    with open_recording(run) as rec, one_thread():
        grid = GridOptions(resolution=(9, 7), memory_budget=4 * (4 * 96 * 129))
        for make_landscape, n in ((critic_landscape, dict(samples=96)), (actor_landscape, dict(probes=96))):
            here = make_landscape(rec, grid, **n)
            there = make_landscape(rec, grid, **n, executor=five)
            np.testing.assert_array_equal(here.values, there.values, strict=True)
            np.testing.assert_array_equal(here.checkpoint_values, there.checkpoint_values, strict=True)


@pytest.mark.slow
@pytest.mark.parametrize(
    "options",
    [
        {},
        dict(timeline=3, hessian=True, trained_loss=True),
        dict(directions="hessian"),
        dict(truth=True, truth_probes=8, starts=4),
    ],
    ids=["plain", "timeline-hessian-trained", "hessian-plane", "truth"],
)
def test_the_distributed_analysis_equals_the_local_one_to_the_bit(run, executor, tmp_path, options):
    local, spread = _both(run, tmp_path, executor, **options)
    assert_same_npz(local.with_suffix(".npz"), spread.with_suffix(".npz"))
    assert local.with_suffix(".md").read_text() == spread.with_suffix(".md").read_text()
    if "truth" in options:
        with np.load(spread.with_suffix(".npz")) as npz:
            assert npz["truth_truth"].shape == (7, 7) and np.isfinite(npz["truth_truth"]).all()
    if "timeline" in options:
        with np.load(spread.with_suffix(".npz")) as npz:
            assert npz["timeline_critic_values"].shape == (3, 7, 7)
            assert np.isfinite(npz["timeline_actor_lambda_max"]).all()
            assert np.isfinite(npz["hessian_critic_trace"])


@pytest.mark.slow
def test_a_users_recorded_programs_travel_to_the_workers(executor, tmp_path):
    from test_analysis import _program_recording

    mcap = tmp_path / "user.mcap"
    _program_recording(mcap, "reward")
    local, spread = _both(mcap, tmp_path, executor, timeline=3, hessian=True)
    assert_same_npz(local.with_suffix(".npz"), spread.with_suffix(".npz"))


@pytest.mark.slow
def test_the_cli_flag_writes_the_same_npz_and_joins_a_cluster_at_an_address(run, executor, tmp_path):
    import ray

    args = ["analyze", str(run), "--resolution", "7", "--samples", "128", "--probes", "64", "--no-progress"]
    with one_thread():
        assert landscape.cli.main([*args, "-o", str(tmp_path / "local.rrd")]) == 0
        # this process is connected already (the module's cluster): --ray uses that connection
        assert landscape.cli.main([*args, "-o", str(tmp_path / "ray.rrd"), "--ray"]) == 0
    assert_same_npz(tmp_path / "local.npz", tmp_path / "ray.npz")
    # a fresh process joins the cluster at its address, then disconnects (the cluster stays up)
    address = ray.get_runtime_context().gcs_address
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    joined = [sys.executable, "-m", "landscape.cli", *args, "-o", str(tmp_path / "joined.rrd")]
    done = subprocess.run(
        [*joined, "--ray", "--address", address], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert "analysed" in done.stdout
    assert_same_npz(tmp_path / "local.npz", tmp_path / "joined.npz")
    assert ray.is_initialized() and executor.submit(int, "7").result() == 7


@pytest.mark.slow
def test_a_tasks_analysis_error_comes_back_as_itself(executor):
    with pytest.raises(AnalysisError, match="odd"):
        executor.submit(check_resolution, 4).result()


def test_without_ray_the_flag_says_how_to_install_it(run, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as where Ray is not installed
    out = tmp_path / "x.rrd"
    assert landscape.cli.main(["analyze", str(run), "-o", str(out), "--ray"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        'landscape analyze: error: landscape analyze --ray needs Ray: pip install "rl-landscape[ray]"'
    ]
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    ("flags", "text"),
    [(["--address", "auto"], "add --ray"), (["--ray", "--device", "cuda"], "leave out --device cuda")],
)
def test_bad_ray_flags_are_one_line_usage_errors(run, tmp_path, capsys, flags, text):
    assert landscape.cli.main(["analyze", str(run), "-o", str(tmp_path / "x.rrd"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("landscape analyze: error:") and text in err[0], err
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("bad", ["existing output", "damaged recording"])
def test_bad_input_is_refused_before_ray_is_reached(run, tmp_path, monkeypatch, capsys, bad):
    import landscape.ray_analysis

    def no_ray(*args, **kwargs):
        raise AssertionError("Ray was reached before the input was checked")

    monkeypatch.setattr(landscape.ray_analysis, "ray_executor", no_ray)
    mcap, out = run, tmp_path / "x.rrd"
    if bad == "existing output":
        out.with_suffix(".md").write_text("an earlier analysis\n")
    else:
        mcap = tmp_path / "damaged.mcap"
        mcap.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    assert landscape.cli.main(["analyze", str(mcap), "-o", str(out), "--ray"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("landscape analyze: error:"), err
    assert (out.with_suffix(".md").name if bad == "existing output" else mcap.name) in err[0]
    if bad == "existing output":
        assert out.with_suffix(".md").read_text() == "an earlier analysis\n"
    assert not out.exists()


def test_a_task_holds_torch_blas_and_numbas_pools_to_one_thread():
    """A 1-CPU task must not run the grid kernels' parallel loops (numba) on every core."""
    import numba
    from threadpoolctl import threadpool_info

    from landscape.ray_analysis import _one_thread

    def pools() -> tuple:
        return torch.get_num_threads(), numba.get_num_threads(), {p["num_threads"] for p in threadpool_info()}

    before = (torch.get_num_threads(), numba.get_num_threads())
    try:
        assert _one_thread(budgets.current(), pools) == (1, 1, {1})
    finally:
        hold_threads(max(before))
