"""The README runs as written: every ``bash`` and ``python`` block, in README order, in one temporary
folder, with training shortened only by ``LANDSCAPE_EPISODES`` / ``LANDSCAPE_STEPS``
(:mod:`agents.budget`). Three kinds of line are checked instead of run (README, "Tests"): ``pip
install`` (what it installs is what is installed), ``pytest`` (collected, not run: CI runs it) and
``rerun`` (the viewer: each file passes ``rerun rrd verify``; the web viewer is started, its page
fetched and stopped with Ctrl-C).
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from agents.budget import EPISODES_VAR, GRID_VAR, STEPS_VAR
from landscape.outputs import WEB_VIEWER_URL

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SHORT = {EPISODES_VAR: "2", STEPS_VAR: "600", GRID_VAR: "9"}
RERUN = [sys.executable, "-m", "rerun"]
FENCE = re.compile(r"^```(bash|python)\n(.*?)^```", re.M | re.S)
#: Seconds one README command may take (shortened); the whole README takes a few minutes.
COMMAND_TIMEOUT_S = 600


def readme_blocks(text: str) -> list[tuple[str, str, int]]:
    """``(language, code, line number)`` of every ``bash`` / ``python`` block, in order."""
    return [(m[1], m[2], text.count("\n", 0, m.start()) + 1) for m in FENCE.finditer(text)]


def commands(code: str) -> list[str]:
    """The shell block's commands: one per line, each ``&&`` part on its own, comments dropped."""
    out = []
    for line in code.splitlines():
        words = shlex.split(line, comments=True)
        if words:
            out += [shlex.join(part) for part in _and_parts(words)]
    return out


def _and_parts(words: list[str]) -> list[list[str]]:
    parts: list[list[str]] = [[]]
    for w in words:
        if w == "&&":
            parts.append([])
        else:
            parts[-1].append(w)
    return parts


def _env() -> dict[str, str]:
    return {**os.environ, **SHORT, "PYTHONUNBUFFERED": "1"}


#: Seconds each README command took, for the report of the slowest (``pytest -s``).
DURATIONS: dict[str, float] = {}


def _run(cmd: str | list[str], cwd: Path, where: str) -> subprocess.CompletedProcess:
    t0 = time.perf_counter()
    done = subprocess.run(
        cmd,
        shell=isinstance(cmd, str),
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
    )
    DURATIONS[f"{where} {cmd if isinstance(cmd, str) else ' '.join(cmd[1:])}"] = time.perf_counter() - t0
    assert done.returncode == 0, (
        f"{where}: `{cmd}` exited {done.returncode}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    )
    return done


def check_install(words: list[str], where: str) -> None:
    """``pip install "torch==V" -e .[extras]``: torch V and this checkout (editable) with its extras'
    requirements are what is installed."""
    args = words[words.index("install") + 1 :]
    for arg in args:
        if arg.startswith("torch=="):
            installed = importlib.metadata.version("torch").split("+")[0]  # "+cpu": PEP 440's local part
            assert installed == arg.split("==")[1], f"{where}: {arg}, installed {installed}"
    target = args[args.index("-e") + 1]
    assert target.split("[")[0] == ".", f"{where}: installs {target}, not this checkout"
    # the installed one (a checkout's own rl_landscape.egg-info on sys.path has no direct_url.json)
    installed = [
        d
        for d in importlib.metadata.distributions()
        if d.metadata["Name"] == "rl-landscape" and d.read_text("direct_url.json")
    ]
    assert installed, f"{where}: rl-landscape is not installed"
    dist = installed[0]
    direct = json.loads(dist.read_text("direct_url.json"))
    assert direct.get("dir_info", {}).get("editable"), f"{where}: rl-landscape is not installed editable"
    assert Path(direct["url"].removeprefix("file://")).resolve() == ROOT, f"{where}: another checkout"
    extras = re.findall(r"\[(.*)\]", target)
    for extra in extras[0].split(",") if extras else []:
        for req in dist.requires or []:
            if f'extra == "{extra}"' in req:
                name = re.split(r"[<>=!~; \[]", req, maxsplit=1)[0]
                importlib.metadata.version(name)  # raises PackageNotFoundError when missing


def check_pytest(words: list[str], where: str) -> None:
    """Collected from the checkout (CI runs the suite: no test runs itself)."""
    _run([sys.executable, "-m", "pytest", *words[3:], "--collect-only", "-q"], ROOT, where)


def check_viewer(words: list[str], cwd: Path, where: str) -> None:
    """``rerun FILE…``: every file passes ``rerun rrd verify``."""
    files = [w for w in words[1:] if not w.startswith("-")]
    assert files, f"{where}: no file to open"
    _run([*RERUN, "rrd", "verify", *files], cwd, where)


def check_web_viewer(command: str, cwd: Path, where: str) -> None:
    """The web viewer serves its page at the URL the README gives, and Ctrl-C (SIGINT to its
    process group, as a terminal sends it) ends every process it started."""
    viewer = subprocess.Popen(
        command,
        shell=True,
        cwd=cwd,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        # as in a terminal: a process started in the background by a non-interactive shell (`pytest &`)
        # inherits SIGINT ignored, and passes that on to the viewer, which then ignores Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline, status = time.monotonic() + 60, None
        while status is None and time.monotonic() < deadline:
            try:
                status = urllib.request.urlopen(WEB_VIEWER_URL, timeout=2).status
            except OSError:
                time.sleep(0.5)
        assert status == 200, f"{where}: no page at {WEB_VIEWER_URL}"
    finally:
        os.killpg(viewer.pid, signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):  # what is left is named below
            viewer.wait(timeout=30)
        left = _left_after_ctrl_c(viewer.pid)  # also when the page never came: nothing left serving
    if left:
        pytest.fail(f"{where}: Ctrl-C left {left} running")


def _left_after_ctrl_c(session: int, wait_s: float = 30.0) -> list[str]:
    """The processes of ``session`` still alive ``wait_s`` seconds after Ctrl-C (killed, by name)."""
    import psutil

    deadline = time.monotonic() + wait_s
    while True:
        left = [p for p in psutil.process_iter() if _session(p) == session]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    names = []
    for p in left:
        try:
            names.append(p.name())
            p.kill()
        except psutil.Error:
            pass
    return names


def _session(process) -> int | None:
    try:
        return os.getsid(process.pid)
    except OSError:
        return None


def run_command(command: str, cwd: Path, where: str) -> None:
    words = shlex.split(command)
    if "pip" in words[:3] and "install" in words:
        check_install(words, where)
    elif words[:3] == ["python3", "-m", "pytest"]:
        check_pytest(words, where)
    elif words[0] == "rerun" and "--web-viewer" in words:
        check_web_viewer(command, cwd, where)
    elif words[0] == "rerun":
        check_viewer(words, cwd, where)
    else:
        _run(command, cwd, where)


def run_readme(readme: Path, cwd: Path) -> int:
    """Run every block of ``readme`` in ``cwd`` (which holds a copy of ``examples/``); returns the
    number of commands and Python blocks run."""
    count = 0
    for language, code, line in readme_blocks(readme.read_text(encoding="utf-8")):
        where = f"{readme.name}:{line}"
        if language == "python":
            script = cwd / f"readme_line_{line}.py"
            script.write_text(code, encoding="utf-8")
            _run([sys.executable, script.name], cwd, where)
            count += 1
            continue
        for command in commands(code):
            run_command(command, cwd, where)
            count += 1
    return count


@pytest.mark.timeout(1200)
def test_the_readme_runs_as_written(tmp_path):
    shutil.copytree(ROOT / "examples", tmp_path / "examples")
    assert run_readme(README, tmp_path) >= 20
    for what, seconds in sorted(DURATIONS.items(), key=lambda kv: -kv[1])[:8]:
        print(f"{seconds:6.1f} s  {what}")
    study = tmp_path / "runs/study"
    from agents.config import DEFAULT_VARIANTS

    assert (study / "study.rrd").exists() and len(list(study.glob("*-seed0.mcap"))) == len(DEFAULT_VARIANTS)
    assert not list(study.glob("*-seed0.rrd"))  # per-run viewer copies only with --rrd


def test_the_readme_test_fails_on_a_broken_command(tmp_path):
    broken = tmp_path / "README.md"
    broken.write_text("```bash\nlandscape analyze runs/missing.mcap\n```\n", encoding="utf-8")
    failure = re.escape("README.md:1: `landscape analyze runs/missing.mcap` exited 2")
    with pytest.raises(AssertionError, match=failure):
        run_readme(broken, tmp_path)


def test_the_readme_names_the_web_viewer_url_and_the_ci_install():
    text = README.read_text(encoding="utf-8")
    assert WEB_VIEWER_URL in text
    ci = (ROOT / ".ci/run").read_text(encoding="utf-8")
    setup = readme_blocks(text)[0][1]
    tests_install = next(c for c in commands(setup) if "[test]" in c)
    assert " ".join(shlex.split(tests_install)) in " ".join(shlex.split(ci, comments=True))


def test_commands_split_lines_and_and_parts():
    code = '# a comment\npip install "torch==2.13.0" -e . && landscape study  # trailing\n\nrerun a.rrd\n'
    assert commands(code) == ["pip install torch==2.13.0 -e .", "landscape study", "rerun a.rrd"]


def test_the_numbers_the_examples_and_the_help_state_are_the_readmes():
    """Where an example's docstring, a sweep file or ``--help`` states a time or a count, the README
    states the same (one claim, not two that drift)."""
    import landscape.cli
    from landscape.commands.study import QUICK

    text = " ".join(README.read_text(encoding="utf-8").split())
    td3 = " ".join((ROOT / "examples/td3_pendulum.py").read_text(encoding="utf-8").split())
    claim = re.search(r"The defaults \(([\d,]+) steps\) train on 2 CPU cores in about (\d+) s", td3)
    assert claim and f"{claim[1]} steps in about {claim[2]} s on 2 cores" in text
    sweep = " ".join((ROOT / "examples/sweep.toml").read_text(encoding="utf-8").split())
    seconds = re.search(r"runs in about (\d+) s on 2 cores", sweep)[1]
    assert f"8 trials, about {seconds} s on 2 cores" in text
    grids = f"{QUICK['resolution']} × {QUICK['resolution']} grids"
    quick = f"{QUICK['episodes']} episodes × {QUICK['steps']:,} steps, {grids}"
    assert f"`landscape study --quick` ({quick})" in text
    parser, _ = landscape.cli.build_parser()
    study = parser._subparsers._group_actions[0].choices["study"]
    assert f"{QUICK['episodes']} episodes × {QUICK['steps']} steps, {grids}" in " ".join(
        study.format_help().split()
    )


def test_the_examples_state_the_readmes_commands_and_their_sweep_files_are_valid():
    """An example's docstring or header states commands the README runs (so they run too), and every
    sweep file under examples/ passes the sweep's validation."""
    from landscape.sweep_file import load_sweep

    blocks = readme_blocks(README.read_text(encoding="utf-8"))
    readme = {c for language, code, _ in blocks if language == "bash" for c in commands(code)}
    doc = (ROOT / "examples/td3_pendulum.py").read_text(encoding="utf-8").split('"""')[1]
    stated = [commands(line)[0] for line in doc.splitlines() if line.startswith("    ") and line.strip()]
    assert len(stated) == 3 and set(stated) <= readme, set(stated) - readme
    sweep_header = (ROOT / "examples/sweep.toml").read_text(encoding="utf-8")
    assert "landscape sweep examples/sweep.toml --out runs/sweep" in " ".join(sweep_header.split())
    assert "landscape sweep examples/sweep.toml --out runs/sweep" in readme
    for path in sorted((ROOT / "examples").glob("*.toml")):
        assert load_sweep(path).configurations, path
