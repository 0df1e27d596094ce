"""`landscape sweep` on a local Ray cluster and in local processes; SIGTERM finishing a run's files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import landscape.cli
from landscape.sweep import MANIFEST, lockstep_size, run_sweep, train_lockstep, trial_groups
from landscape.sweep_file import load_sweep, parse_sweep
from telemetry import open_recording

pytest.importorskip("ray")

#: 2 configurations × 2 seeds at a tiny budget, trained 2 trials to a lockstep.
SWEEP = """
variants = ["target"]
seeds = [0, 1]
[train]
episodes = 2
steps = 100
[analysis]
resolution = 5
samples = 64
probes = 64
[grid]
critic_lr = [1e-3, 3e-3]
[resources]
lockstep = 2
"""


def _sweep(*args: str) -> int:
    return landscape.cli.main(["sweep", *args, "--num-cpus", "2", "--no-progress"])


def _manifest(out: Path) -> dict:
    return json.loads((out / MANIFEST).read_text())


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """The sweep of :data:`SWEEP`, run once through the CLI on its own local cluster."""
    root = tmp_path_factory.mktemp("sweep")
    path = root / "grid.toml"
    path.write_text(SWEEP)
    out = root / "out"
    assert _sweep(str(path), "--out", str(out)) == 0
    return path, out


@pytest.mark.slow
def test_sweep_end_to_end_writes_every_trial_the_manifest_and_the_report(swept):
    _, out = swept
    trials = _manifest(out)["trials"]
    assert len(trials) == 4
    assert {r["seed"] for r in trials.values()} == {0, 1}
    assert len({r["configuration"] for r in trials.values()}) == 2
    for record in trials.values():
        assert record["status"] == "finished" and record["attempts"] == 1, record
        assert record["timings"]["train_s"] > 0 and record["timings"]["analysis_s"] > 0
        for rel in record["paths"]:
            assert (out / rel).is_file(), rel
        with open_recording(out / record["id"] / "run.mcap", salvage=False) as rec:
            assert rec.verify() > 0
        assert np.isfinite(record["indices"]["critic"]["sharpness"])
        # the summary's final attitude error is in degrees: the value of the trial's analysis
        with np.load(out / record["id"] / "run.analysis.npz") as z:
            by_episode = z["td_by_episode_final_attitude_error_deg"]
        assert record["summary"]["final_attitude_error_deg"] == pytest.approx(by_episode[-1], rel=1e-12)
        # two trials to a task, trained in one lockstep: the record and the recording name them
        group = record["lockstep_with"]
        assert len(group) == 2 and record["id"] in group
        assert all(trials[other]["lockstep_with"] == group for other in group)
        with open_recording(out / record["id"] / "run.mcap", salvage=False) as rec:
            assert rec.config["lockstep_with"] == group
    assert len({tuple(r["lockstep_with"]) for r in trials.values()}) == 2
    rows = [line for line in (out / "sweep.md").read_text().splitlines() if line.startswith("| target")]
    assert len(rows) == 2
    assert all("| 2/2 |" in row for row in rows)
    assert subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", out / "sweep.rrd"]).returncode == 0


@pytest.mark.slow
def test_a_trial_equals_training_and_analysing_it_alone(swept, tmp_path):
    _, out = swept
    record = _manifest(out)["trials"][sorted(_manifest(out)["trials"])[-1]]
    mcap = tmp_path / "alone.mcap"
    stride = load_sweep(swept[0]).train.stride
    # Alone, in a fresh process with the 1 CPU the trial's task declares (Ray sets OMP_NUM_THREADS=1 in
    # its worker, and the task holds numba to one thread; with more threads the PCA projection sums in
    # another order, 1 ulp apart).
    alone = f"""
from agents.config import ADHDPConfig
from agents.train import AgentSpec, train_agents
from analysis.run import AnalysisOptions
from landscape.analyze import analyse_file
from pathlib import Path
agent = AgentSpec(ADHDPConfig(**{record["config"]!r}), {record["seed"]}, Path({str(mcap)!r}))
train_agents([agent], episodes=2, steps=100, weights_every={stride}, progress=False)
analyse_file({str(mcap)!r}, options=AnalysisOptions(resolution=5, samples=64, probes=64))
"""
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", alone], check=True, env=env, timeout=300)
    with (
        np.load(mcap.with_suffix(".analysis.npz")) as alone,
        np.load(out / record["id"] / "run.analysis.npz") as swept_npz,
    ):
        for key in (
            "critic_values",
            "actor_values",
            "critic_coords",
            "actor_coords",
            "td_by_episode_mean_abs_td",
        ):
            np.testing.assert_array_equal(alone[key], swept_npz[key], err_msg=key)


@pytest.mark.slow
def test_resume_reruns_only_the_trials_whose_files_are_gone_grouped_anew(swept, capsys):
    path, out = swept
    before = _manifest(out)["trials"]
    victims = [sorted(before)[0], sorted(before)[-1]]  # one trial of each lockstep group
    assert before[victims[0]]["lockstep_with"] != before[victims[1]]["lockstep_with"]
    (out / victims[0] / "run.analysis.npz").unlink()
    (out / victims[1] / "run.mcap").unlink()
    capsys.readouterr()
    # one worker: the two left train as one new group (of two configurations)
    assert _sweep(str(path), "--out", str(out), "--resume", "--max-parallel", "1") == 0
    printed = capsys.readouterr().out
    after = _manifest(out)["trials"]
    for victim in victims:
        assert after[victim]["status"] == "finished"
        assert after[victim]["attempts"] == 2  # one more line in its attempts log
        assert sorted(after[victim]["lockstep_with"]) == sorted(victims)
        assert (out / victim / "run.analysis.npz").is_file()
    # the first victim's recording was complete: kept as its partial, the rest of attempt 1 removed
    partial = out / victims[0] / "partial" / "attempt-1.mcap"
    assert after[victims[0]]["partial"] == {
        "path": f"{victims[0]}/partial/attempt-1.mcap",
        "attempt": 1,
        "complete": True,
    }
    assert [p.name for p in partial.parent.iterdir()] == [partial.name]
    assert f"{victims[0]}: finished on attempt 2; attempt 1's salvaged recording: {partial}" in printed
    assert "partial" not in after[victims[1]] and not (out / victims[1] / "partial").exists()
    for trial_id in before:
        if trial_id not in victims:
            assert after[trial_id]["started"] == before[trial_id]["started"], trial_id
            assert after[trial_id]["attempts"] == 1


@pytest.mark.slow
def test_a_changed_sweep_file_or_a_rerun_without_resume_is_refused(swept, capsys, tmp_path):
    path, out = swept
    manifest = (out / MANIFEST).read_bytes()
    changed = tmp_path / "grid.toml"
    changed.write_text(SWEEP.replace("seeds = [0, 1]", "seeds = [0, 1, 2]"))
    assert _sweep(str(changed), "--out", str(out), "--resume") == 2
    assert "different sweep" in capsys.readouterr().err
    assert _sweep(str(path), "--out", str(out)) == 2
    assert "--resume" in capsys.readouterr().err
    assert (out / MANIFEST).read_bytes() == manifest
    # Key order and formatting do not change the sweep.
    reordered = tmp_path / "reordered.toml"
    reordered.write_text("seeds = [ 0, 1 ]\n" + SWEEP.replace("seeds = [0, 1]", ""))
    assert load_sweep(reordered).hash == load_sweep(path).hash


@pytest.mark.parametrize(
    "text, key",
    [
        ("variants = ['target']\ncolour = 'red'", "colour"),
        ("variants = ['fancy']", "variants"),
        ("variants = ['basic']\n[grid]\nlearning_rate = [0.1]", "grid.learning_rate"),
        ("variants = ['basic']\n[grid]\ncritic_lr = 'fast'", "grid.critic_lr"),
        ("variants = ['basic']\n[grid]\ntau = [0.5, 2.0]", "grid"),
        ("variants = ['basic']\n[grid]\ntarget_network = 1", "grid.target_network"),
        ("variants = ['basic']\n[analysis]\nresolution = 4", "analysis.resolution"),
        ("variants = ['basic']\n[train]\nepisodes = 0", "train.episodes"),
        ("variants = ['basic']\n[train]\nepochs = 3", "train.epochs"),
        ("variants = ['basic']\nseeds = [0, 0]", "seeds"),
        ("variants = ['basic']\n[resources]\nlockstep = 0", "resources.lockstep"),
        ("variants = ['basic']\n[resources]\nlockstep = 'auto'", "resources.lockstep"),
        ("[[trial]]\ntau = 0.1", "trial[0].variant"),
        ("[[trial]]\nvariant = 'basic'\ntau = [0.1, 0.2]", "trial[0].tau"),
        ("[[trial]]\nvariant = 'remedy'\nstate_scale = 2.0", "trial[0].state_scale"),
        ("[[trial]]\nvariant = 'remedy'\nstate_scale = [[1, 2]]", "trial[0].state_scale"),
        ("[[trial]]\nvariant = 'remedy'\nstate_scale = [1, 'a']", "trial[0].state_scale"),
        ("variants = ['remedy']\n[grid]\nstate_scale = [[1, 2]]", "grid: state_scale"),
        ("variants = ['basic'", "not valid TOML"),
    ],
)
def test_bad_sweep_files_give_one_line_naming_the_key_and_create_nothing(text, key, tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert landscape.cli.main(["sweep", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("landscape sweep: error:"), err
    assert key in err[0]
    assert not out.exists()


def _without_ray(*argv: str) -> subprocess.CompletedProcess:
    """``landscape ARGV`` in a process where ``import ray`` fails as it does where Ray is not
    installed."""
    code = (
        "import sys; sys.modules['ray'] = None; import landscape.cli; "
        "sys.exit(landscape.cli.main(sys.argv[1:]))"
    )
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_without_ray_the_sweep_runs_in_processes_of_this_machine_and_says_so(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text(SWEEP.replace("[1e-3, 3e-3]", "3e-3"))  # 2 trials: one group
    out = tmp_path / "out"
    done = _without_ray("sweep", str(path), "--out", str(out), "--num-cpus", "1", "--no-progress")
    assert done.returncode == 0, done.stderr
    assert done.stderr.splitlines()[0] == (
        'Ray is not installed: the trials run in processes of this machine (pip install "rl-landscape[ray]" '
        "to run them on Ray)"
    )
    trials = _manifest(out)["trials"]
    assert [r["status"] for r in trials.values()] == ["finished"] * 2
    assert all(r["pid"] != os.getpid() for r in trials.values())  # trained in a worker process
    # --address asks for Ray: without it, the install hint, nothing written
    refused = _without_ray("sweep", str(path), "--out", str(tmp_path / "other"), "--address", "auto")
    assert refused.returncode == 2
    assert refused.stderr.strip().splitlines() == [
        'landscape sweep: error: landscape sweep needs Ray: pip install "rl-landscape[ray]"'
    ]
    assert not (tmp_path / "other").exists()


def test_local_and_address_together_are_refused_before_anything_is_written(tmp_path, capsys):
    path = tmp_path / "grid.toml"
    path.write_text(SWEEP)
    assert _sweep(str(path), "--out", str(tmp_path / "out"), "--local", "--address", "auto") == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "landscape sweep: error: --local runs on this machine: leave out --address"
    ]
    assert not (tmp_path / "out").exists()


#: Every message starts with its timelines (docs/recording-format.md), each always present: step
#: (fixed64), episode (fixed32), sim_time (double), then wall_time (double, field 4: tag 0x21) at
#: bytes 23-31, the one field that differs between two runs of the same trial.
WALL_TIME = slice(23, 32)


def _payloads(path: Path) -> list[tuple[str, bytes]]:
    """Every message of the MCAP ``path`` as (topic, data without its wall time), in file order, read
    by mcap's own reader."""
    from mcap.reader import make_reader

    payloads = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            data = message.data
            assert data[WALL_TIME.start] == 0x21, channel.topic
            payloads.append((channel.topic, data[: WALL_TIME.start] + data[WALL_TIME.stop :]))
    return payloads


@pytest.mark.slow
def test_a_sweep_in_local_processes_records_what_it_records_on_ray(swept, tmp_path):
    path, on_ray = swept
    local = tmp_path / "local"
    result = run_sweep(load_sweep(path), local, local=True, num_cpus=2, progress=False)
    ray_trials = _manifest(on_ray)["trials"]
    assert sorted(result.records) == sorted(ray_trials)
    for trial_id, record in result.records.items():
        assert record["status"] == "finished", record
        assert _payloads(local / trial_id / "run.mcap") == _payloads(on_ray / trial_id / "run.mcap")
        with (
            np.load(local / trial_id / "run.analysis.npz") as here,
            np.load(on_ray / trial_id / "run.analysis.npz") as there,
        ):
            assert here.files == there.files
            for key in here.files:
                np.testing.assert_array_equal(here[key], there[key], err_msg=key)


@pytest.mark.slow
@pytest.mark.parametrize("local", [False, True], ids=["ray", "local-processes"])
def test_a_worker_killed_mid_group_retries_the_group_and_keeps_each_partial_recording(local, tmp_path):
    path = tmp_path / "one.toml"
    path.write_text(SWEEP.replace("[1e-3, 3e-3]", "3e-3"))  # 1 configuration x 2 seeds: one group
    out = tmp_path / "out"
    result = run_sweep(
        load_sweep(path), out, local=local, num_cpus=1, progress=False, crash_first_attempt=True
    )
    assert len(result.records) == 2
    for record in result.records.values():
        assert record["status"] == "finished" and record["attempts"] == 2, record
        assert sorted(record["lockstep_with"]) == sorted(result.records)
        trial = out / record["id"]
        assert record["partial"] == {
            "path": f"{record['id']}/partial/attempt-1.mcap",
            "attempt": 1,
            "complete": True,
        }
        # one partial, complete; the torn original and attempt 1's other files gone
        assert [p.name for p in (trial / "partial").iterdir()] == ["attempt-1.mcap"]
        assert sorted(p.name for p in trial.iterdir() if p.is_dir()) == ["partial"]
        assert not list(trial.rglob("*recovered*"))
        # Killed before its first chunk was flushed: the recovery is the header and what it states.
        _assert_complete(trial / "partial" / "attempt-1.mcap")


def _assert_complete(path: Path) -> None:
    """``path`` is a complete recording: ours opens it without salvage, mcap's reader finds its summary
    and reads every message with its CRCs checked."""
    from mcap.reader import make_reader

    with open_recording(path, salvage=False) as rec:
        assert rec.verify() >= 0
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_summary() is not None
        for _ in reader.iter_messages():
            pass


def _torn_recording(path: Path, steps: int) -> None:
    """A recording of ``steps`` steps cut short inside its data, as a killed writer leaves it."""
    from telemetry import FieldSpec, Recorder

    with Recorder(path, weights_every=1, block_rows=16) as rec:
        rec.add_step_stream("train", [FieldSpec("x")])
        rec.add_vector_stream("actor", 100)
        rec.start()
        for s in range(steps):
            rec.record_step("train", s, 0, 0.0, x=float(s))
            rec.record_vector("actor", s, 0, 0.0, np.full(100, s, np.float32))
    os.truncate(path, path.stat().st_size * 3 // 4)


def test_a_retried_trial_keeps_one_partial_the_newest_attempts_recording_made_complete(tmp_path):
    from landscape.sweep import _set_aside

    trial = tmp_path / "t"
    trial.mkdir()
    (trial / "attempts").write_text("1\n2\n3\n4\n5\n")
    (trial / "lock").touch()
    (trial / "partial-1").mkdir()  # the earlier layout's folder: replaced too
    (trial / "partial-1" / "run.mcap").write_bytes(b"old")
    for attempt, steps in ((1, 200), (2, 300)):
        _torn_recording(trial / "run.mcap", steps)
        for name in ("run.rrd", "run.analysis.md"):  # the attempt's other files
            (trial / name).write_bytes(b"x")
        record = _set_aside(trial, attempt)
        partial = trial / "partial" / f"attempt-{attempt}.mcap"
        assert record == {"path": f"t/partial/attempt-{attempt}.mcap", "attempt": attempt, "complete": True}
        assert sorted(p.name for p in trial.iterdir()) == ["attempts", "lock", "partial"]
        assert [p.name for p in partial.parent.iterdir()] == [partial.name]  # the older one replaced
        _assert_complete(partial)
        with open_recording(partial, salvage=False) as rec:
            assert rec.scalars("train")["x"][-1] > steps / 2  # what the torn file held, not a stub
    # an attempt killed before it recorded anything leaves the partial as it is
    assert _set_aside(trial, 3) == record
    (trial / "run.mcap").touch()
    assert _set_aside(trial, 3) == record and not (trial / "run.mcap").exists()
    # what cannot be recovered is kept torn, and the record says so
    (trial / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 5)
    record = _set_aside(trial, 4)
    assert record["path"] == "t/partial/attempt-4.torn.mcap" and record["complete"] is False
    assert record["reason"].startswith("not recovered: ")
    assert [p.name for p in (trial / "partial").iterdir()] == ["attempt-4.torn.mcap"]


def test_a_tuple_field_is_one_list_in_a_trial_and_a_list_of_lists_in_the_grid():
    scale = [0, 5, 5, 5, 2, 2, 2]
    sweep = parse_sweep({"trial": [{"variant": "remedy", "state_scale": scale}], "seeds": [0]})
    assert sweep.trials[0].configuration.config.state_scale == tuple(map(float, scale))
    sweep = parse_sweep({"variants": ["remedy"], "seeds": [0], "grid": {"state_scale": [scale, [1.0] * 7]}})
    scales = [t.configuration.config.state_scale for t in sweep.trials]
    assert scales == [tuple(map(float, scale)), (1.0,) * 7]


def test_lockstep_groups_share_a_network_size_and_keep_every_worker_busy():
    sweep = parse_sweep(
        {"variants": ["target"], "seeds": "0-4", "grid": {"hidden": [16, 32]}, "resources": {"lockstep": 4}}
    )
    groups = trial_groups(sweep.trials, 4)
    assert [len(g) for g in groups] == [2, 3, 2, 3]  # 5 of each size: as even as can be, in order
    assert all(len({t.configuration.config.hidden for t in g}) == 1 for g in groups)
    assert [t for g in groups for t in g] == sweep.trials
    assert all(len(g) == 1 for g in trial_groups(sweep.trials, 1))
    # at most [resources] lockstep, in rounds that fill every worker
    assert [lockstep_size(sweep, n, 2) for n in (1, 3, 4, 8, 9, 20)] == [1, 2, 2, 4, 3, 4]
    assert lockstep_size(sweep, 8, 1) == 4 and lockstep_size(sweep, 2, 8) == 1


def test_a_sweep_mixing_remedy_with_adhdp_variants_gives_each_learner_groups_of_its_own():
    sweep = parse_sweep({"variants": ["basic", "remedy", "target"], "seeds": "0-3"})
    groups = trial_groups(sweep.trials, 8)
    learners = [{t.configuration.config.critic_form for t in g} for g in groups]
    assert learners == [{"q"}, {"quadratic"}]  # never one task training both learners in turn
    assert sorted(t.id for g in groups for t in g) == sorted(t.id for t in sweep.trials)


def test_a_trial_in_a_lockstep_of_three_records_what_it_records_alone(tmp_path):
    # Above two spacecraft the simulator's batched path sums in another order; a sweep's lockstep keeps
    # every trial's numbers those of the trial alone, to the bit.
    from agents.train import AgentSpec

    path = tmp_path / "three.toml"
    path.write_text(SWEEP.replace("seeds = [0, 1]", "seeds = [0, 1, 2]"))
    sweep = load_sweep(path)
    train = {"episodes": 2, "steps": 100, "weights_every": 10, "rrd": False}
    trials = sweep.trials[1:4]  # both configurations
    together = [AgentSpec(t.configuration.config, t.seed, tmp_path / f"{t.id}.mcap") for t in trials]
    train_lockstep(together, train)
    for trial, grouped in zip(trials, together):
        alone = AgentSpec(trial.configuration.config, trial.seed, tmp_path / f"{trial.id}-alone.mcap")
        train_lockstep([alone], train)
        with open_recording(alone.path) as a, open_recording(grouped.path) as g:
            for stream in ("train", "episodes", "evaluation"):
                solo, shared = a.scalars(stream), g.scalars(stream)
                for field in solo.keys() - {"wall_time"}:
                    np.testing.assert_array_equal(solo[field], shared[field], err_msg=f"{stream}.{field}")
            for name in a.vector_streams:
                np.testing.assert_array_equal(a.vectors(name)[1], g.vectors(name)[1], err_msg=name)


@pytest.mark.slow
def test_sigterm_finishes_a_training_runs_files_as_ctrl_c_does(tmp_path):
    cmd = [sys.executable, "-m", "landscape.cli", "train", "--variant", "basic", "--episodes", "5000"]
    proc = subprocess.Popen(
        [*cmd, "--out", str(tmp_path), "--no-progress"], stderr=subprocess.PIPE, text=True
    )
    mcap = tmp_path / "basic-seed0.mcap"
    try:
        deadline = time.monotonic() + 120
        while not (mcap.exists() and mcap.stat().st_size > 1_000_000):  # started and recording
            assert proc.poll() is None and time.monotonic() < deadline, "training ended or never started"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err
    with open_recording(mcap, salvage=False) as rec:  # complete: footer written, no salvage needed
        assert rec.verify() > 0
    verify = subprocess.run(
        [sys.executable, "-m", "rerun", "rrd", "verify", str(mcap.with_suffix(".rrd"))],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stderr


def _alive(processes: list) -> list:
    """Those of ``processes`` still running (a zombie has ended, whoever reaps it)."""
    import psutil

    alive = []
    for process in processes:
        try:
            if process.is_running() and process.status() != psutil.STATUS_ZOMBIE:
                alive.append(process)
        except psutil.NoSuchProcess:
            pass
    return alive


@pytest.mark.slow
def test_a_sigkilled_driver_leaves_no_process_of_its_cluster_and_no_trial_locked(tmp_path, capsys):
    import psutil

    from landscape.sweep import trial_writer

    path = tmp_path / "long.toml"  # one trial that trains far longer than the test lets it
    path.write_text(
        'variants = ["target"]\nseeds = [0]\n[train]\nepisodes = 1000\nsteps = 100\nrrd = false\n'
        "[analysis]\nresolution = 5\nsamples = 64\nprobes = 64\n"
    )
    out = tmp_path / "out"
    (trial_id,) = [t.id for t in load_sweep(path).trials]
    cmd = [sys.executable, "-m", "landscape.cli", "sweep", str(path), "--out", str(out), "--num-cpus", "1"]
    driver = subprocess.Popen([*cmd, "--no-progress"], cwd=tmp_path, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not ((out / trial_id / "run.mcap").exists() and trial_writer(out / trial_id)):  # training
            assert driver.poll() is None and time.monotonic() < deadline, "the sweep ended or never started"
            time.sleep(0.2)
        # while its worker writes the trial, a --resume is refused and changes nothing
        manifest = (out / MANIFEST).read_bytes()
        assert _sweep(str(path), "--out", str(out), "--resume") == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{out / trial_id}: still being written by process" in err[0], err
        assert (out / MANIFEST).read_bytes() == manifest
        cluster = psutil.Process(driver.pid).children(recursive=True)
        names = {p.name() for p in cluster}
        # the processes that outlived their driver: the raylet's agents and the worker
        assert {"gcs_server", "raylet", "ray::DashboardAgent", "ray::RuntimeEnvAgent"} <= names, names
        assert "ray::run_group" in names, names
        driver.kill()
        driver.wait(timeout=60)
        deadline = time.monotonic() + 60
        while _alive(cluster) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [p.pid for p in _alive(cluster)] == [], [(p.pid, p.name()) for p in _alive(cluster)]
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    assert trial_writer(out / trial_id) is None  # released with its process: --resume may go on


def test_resume_and_force_refuse_a_folder_whose_trial_another_process_still_writes(tmp_path, capsys):
    from landscape.sweep import trial_spec, write_manifest

    path = tmp_path / "grid.toml"
    path.write_text(SWEEP)
    sweep = load_sweep(path)
    out = tmp_path / "out"
    out.mkdir()
    write_manifest(out, {"sweep_hash": sweep.hash, "sweep": sweep.canonical, "trials": {}})
    trial = Path(trial_spec(sweep, sweep.trials[0], out)["dir"])
    holder = (  # a live process holding the trial's lock, as a worker training it does
        "import sys, time; from pathlib import Path; from landscape.sweep import trial_lock\n"
        "with trial_lock(Path(sys.argv[1])):\n    print('locked', flush=True); time.sleep(600)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", holder, str(trial)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()}
        for flag in ("--resume", "--force"):
            assert _sweep(str(path), "--out", str(out), flag) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert err == [
                f"landscape sweep: error: {trial}: still being written by process {proc.pid}; wait for it to "
                "end (or stop it), then run again"
            ], err
        after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.rglob("*") if p.is_file()}
        assert after == before
    finally:
        proc.kill()
        proc.wait()
