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
