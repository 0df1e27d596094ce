"""examples/: the CleanRL-style TD3 example end to end at a tiny budget, as a user runs it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import landscape.cli
from telemetry import open_recording

ROOT = Path(__file__).resolve().parents[1]
TD3 = ROOT / "examples" / "td3_pendulum.py"
RERUN = [sys.executable, "-m", "rerun"]
#: Slow tier: the example trains in a subprocess, and each analysis is a CLI subprocess.
pytestmark = pytest.mark.slow
STEPS = 600


@pytest.fixture(scope="module")
def td3_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("td3") / "td3.mcap"
    cmd = [sys.executable, str(TD3), "--total-timesteps", str(STEPS), "--learning-starts", "200"]
    cmd += ["--print-every", "200", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "global_step=600" in done.stdout
    return out


def test_td3_example_writes_the_recording(td3_run):
    assert td3_run.exists() and td3_run.with_suffix(".rrd").exists()
    with open_recording(td3_run) as rec:
        assert not rec.salvaged
        train = rec.scalars("train")
        episodes = rec.scalars("episodes")
        assert train["step"].tolist() == list(range(STEPS))
        assert (train["env"] == 0).all()
        assert episodes["steps"].tolist() == [200] * 3  # Pendulum truncates at 200 steps
        assert not episodes["terminated"].any()
        assert set(rec.vector_streams) == {
            "actor", "critic", "critic2", "target_actor", "target_critic", "target_critic2",
        }  # fmt: skip
        steps, actor = rec.vectors("actor")
        assert steps.tolist() == [0, 199, 399, 599]  # the first transition and the episode ends
        assert actor.shape[1] == rec.layouts["actor"]["dim"] == 3 * 256 + 256 + 256 * 256 + 256 + 256 + 1
        assert rec.config["user"]["total_timesteps"] == STEPS and rec.config["objective"] == "reward"
        assert rec.metadata["producer"] == "agents.recorder"


def test_td3_example_rrd_passes_rerun_verify(td3_run):
    out = subprocess.run(
        [*RERUN, "rrd", "verify", str(td3_run.with_suffix(".rrd"))], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_landscape_analyze_works_on_the_td3_recording(td3_run):
    cmd = [sys.executable, "-m", "landscape.cli", "analyze", str(td3_run), "--resolution", "5"]
    cmd += ["--samples", "64", "--probes", "32"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    rrd = td3_run.with_suffix(".analysis.rrd")
    assert rrd.exists()
    verify = subprocess.run([*RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    import rerun as rr

    store = rr.chunk.RrdReader(str(rrd)).store()
    entities = {str(c.entity_path) for c in store.stream()}
    for name in ("critic_landscape", "actor_landscape"):  # both surface meshes
        assert f"/analysis/{name}/surface" in entities
        mesh = [c.to_record_batch() for c in store.stream().filter(content=f"/analysis/{name}/surface")]
        assert "vertex_positions" in " ".join(n for b in mesh for n in b.schema.names)


def test_the_twin_critic_on_request(td3_run, tmp_path, capsys):
    def analyze(out, *extra):  # in this process (the test above runs the CLI as a process)
        grid = ("--resolution", "5", "--samples", "64", "--probes", "32", "--no-progress")
        capsys.readouterr()
        code = landscape.cli.main(["analyze", str(td3_run), "-o", str(out), *grid, *extra])
        return code, capsys.readouterr().err

    code, err = analyze(tmp_path / "twin.rrd", "--critic", "critic2")
    assert code == 0, err
    assert "critic 'critic2'" in (tmp_path / "twin.md").read_text()
    code, err = analyze(tmp_path / "none.rrd", "--critic", "critic3")
    assert code == 2 and "critic3" in err.strip().splitlines()[-1]
    assert not (tmp_path / "none.rrd").exists()
