"""The `landscape` console script: help, the simulate demo, and one-line errors with exit status 2."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

import landscape.cli


def _run(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("landscape")
    cmd = [exe, *args] if exe else [sys.executable, "-m", "landscape.cli", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_help_lists_subcommands():
    out = _run("--help")
    assert out.returncode == 0
    assert "simulate" in out.stdout


def test_simulate_demo_converges_under_pd_control(capsys):
    assert landscape.cli.main(["simulate", "--steps", "1500"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    final_error_deg = float(lines[-2].split()[1])
    assert final_error_deg < 0.01  # PD feedback brings the paper's 20° error to ~0
    assert "ran to the end after 1500 steps" in lines[-1]


@pytest.mark.parametrize("args", [["simulate", "--steps", "-3"], ["simulate", "--steps", "x"], ["nope"]])
def test_bad_arguments_give_one_line_and_exit_2(args):
    out = _run(*args)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("landscape")


@pytest.mark.parametrize("var", ["LANDSCAPE_EPISODES", "LANDSCAPE_STEPS", "LANDSCAPE_GRID"])
@pytest.mark.parametrize("value", ["abc", "0", "-3", "1.5"])
def test_a_bad_shortening_variable_is_one_line_and_exit_2(cli, monkeypatch, tmp_path, var, value):
    monkeypatch.setenv(var, value)
    out = cli("study", "--out", tmp_path / "s", "--no-progress")
    assert out.returncode == 2, out.stderr
    expected = f"landscape study: error: {var}={value!r}: expected a positive integer (or leave it unset)"
    assert out.stderr.strip().splitlines() == [expected]
    assert not (tmp_path / "s").exists()


def test_the_shortening_variables_cap_a_run_and_say_so(cli, monkeypatch, tmp_path):
    monkeypatch.setenv("LANDSCAPE_EPISODES", "1")
    monkeypatch.setenv("LANDSCAPE_STEPS", "40")
    out = cli("train", "--variant", "basic", "--out", tmp_path, "--no-progress", "--no-rrd")
    assert out.returncode == 0, out.stderr
    assert "cap the runs at 1 episodes × 40 steps (asked: 100 × 5000)" in out.stderr
    from telemetry import open_recording

    with open_recording(tmp_path / "basic-seed0.mcap") as rec:
        assert rec.config["episodes"] == 1 and rec.config["steps_per_episode"] == 40
        assert rec.scalars("train")["step"].max() < 40
