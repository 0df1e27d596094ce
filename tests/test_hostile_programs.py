"""Someone else's network programs: each kind of hostile program refused by ``landscape analyze`` in one
line (exit 2), within bounded memory, with nothing written; a large honest one still analysed.

The recordings are real: the Recorder writes a user's agent as ``agents.recorder`` does (a program
attachment per network, exported from a real module), then the hostile change is made to the
program's JSON or to the config before it is written. Each analysis runs as a subprocess whose peak
RSS is measured (``ru_maxrss`` of a wrapper's only child)."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_landscape
from torch import nn

from analysis.programs import export_program
from telemetry import FieldSpec, Recorder

OBS, ACT = 3, 1
#: The analyzer's peak RSS must stay under this (MB): its own imports take ~500 MB.
RSS_LIMIT_MB = 1500
#: Small analyses: the refusals come before the work, the honest ones take seconds.
SMALL = ["--resolution", "5", "--samples", "64", "--probes", "16", "--no-progress"]


class Critic(nn.Module):
    def __init__(self, hidden: int = 16, out: int = 1) -> None:
        super().__init__()
        self.inp, self.out = nn.Linear(OBS + ACT, hidden), nn.Linear(hidden, out)

    def forward(self, x, a):
        return self.out(torch.tanh(self.inp(torch.cat([x, a], dim=-1))))


class Actor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(OBS, ACT)

    def forward(self, x):
        return torch.tanh(self.fc(x))


class Widened(nn.Module):
    """A critic whose every sample is widened to ``width`` values in between (its memory per sample)."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.fc, self.width = nn.Linear(OBS + ACT, 1), width

    def forward(self, x, a):
        z = torch.cat([x, a], dim=-1)
        wide = torch.tanh(z.unsqueeze(-1).expand(-1, -1, self.width // (OBS + ACT)))
        return self.fc(z) + wide.mean(dim=(1, 2)).unsqueeze(-1)


class Deep(nn.Module):
    """A critic of ``depth`` chained ``width`` × ``width`` layers without parameters of its own size:
    one shared matrix, so that the recording stays small while the arithmetic is large."""

    def __init__(self, depth: int, width: int) -> None:
        super().__init__()
        self.inp, self.mix, self.out = (
            nn.Linear(OBS + ACT, width),
            nn.Linear(width, width),
            nn.Linear(width, 1),
        )
        self.depth = depth

    def forward(self, x, a):
        h = self.inp(torch.cat([x, a], dim=-1))
        for _ in range(self.depth):
            h = torch.tanh(self.mix(h))
        return self.out(h)


class HardSigmoid(Critic):
    """A critic through ``hardsigmoid``, which torch cannot differentiate twice: no Hessian."""

    def forward(self, x, a):
        return self.out(nn.functional.hardsigmoid(self.inp(torch.cat([x, a], dim=-1))))


class Divides(nn.Module):
    """A critic with an integer division by a buffer (1 when exported; a forged file makes it 0)."""

    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(OBS + ACT, 1)
        self.register_buffer("divisor", torch.ones(1, dtype=torch.int64))

    def forward(self, x, a):
        z = torch.cat([x, a], dim=-1)
        return self.fc(z) + torch.div((z * 10).to(torch.int64), self.divisor, rounding_mode="trunc")[:, :1]


def _recording(path: Path, critic: nn.Module, tamper=None, config=None, steps: int = 120) -> Path:
    """A user's agent's recording with ``critic``; ``tamper(program)`` changes the critic's program
    JSON (a dict) before it is attached."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    rec = Recorder(path, config=config or {"objective": "reward", "gamma": 0.99, "task": {"dt": 0.05}})
    rec.add_step_stream(
        "train", [FieldSpec("state", (OBS,)), FieldSpec("action", (ACT,)), FieldSpec("td_target"),
                  FieldSpec("td_error"), FieldSpec("terminal", (), "bool")],
    )  # fmt: skip
    modules = {"actor": Actor(), "critic": critic}
    examples = {"actor": (torch.zeros(1, OBS),), "critic": (torch.zeros(1, OBS), torch.zeros(1, ACT))}
    for name, module in modules.items():
        program = export_program(module, examples[name], name=name)
        if name == "critic" and tamper is not None:
            tamper(program)
        rec.add_attachment(f"program/{name}.json", "application/json", json.dumps(program).encode())
        rec.add_vector_stream(
            name, program["dim"], {"network": name, "kind": "program", "program": f"program/{name}.json"}
        )
    rec.start()
    x, a = rng.normal(size=(steps, OBS)), rng.uniform(-1, 1, size=(steps, ACT))
    for s in range(steps):
        rec.record_step("train", s, s // 40, (s % 40) * 0.05, state=x[s], action=a[s],
                        td_target=np.sin(x[s, 0]), td_error=0.0, terminal=False)  # fmt: skip
    for name, module in modules.items():
        flat = torch.nn.utils.parameters_to_vector(module.parameters()).detach().numpy()
        drift = rng.normal(size=(2, flat.size)) * 0.05
        for k, t in enumerate(np.linspace(0, 2, 6)):
            w = (flat + np.cos(t) * drift[0] + t * drift[1]).astype(np.float32)
            rec.record_vector(name, k * (steps // 6), 0, 0.0, w)
    rec.close()
    return path


def _analyse(path: Path, *extra: str, process: bool = True) -> tuple[subprocess.CompletedProcess, float]:
    """``landscape analyze PATH``: in a subprocess, the result and the analyzer's peak RSS in MB; with
    ``process=False`` in this process (the same entry point, seconds faster), RSS not measured (0)."""
    out = path.with_suffix(".analysis.rrd")
    args = ["analyze", str(path), "-o", str(out), *SMALL, *extra]
    if not process:
        return run_landscape(*args), 0.0
    wrapper = (
        "import resource, subprocess, sys\n"
        "done = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
        "sys.stdout.write(done.stdout); sys.stderr.write(done.stderr)\n"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr)\n"
        "sys.exit(done.returncode)\n"
    )
    cmd = [sys.executable, "-c", wrapper, sys.executable, "-m", "landscape.cli", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    *lines, rss_kb = done.stderr.strip().splitlines()
    return subprocess.CompletedProcess(cmd, done.returncode, done.stdout, "\n".join(lines)), int(
        rss_kb
    ) / 1024


def _refused(path: Path, message: str, *extra: str, process: bool = True) -> None:
    before = sorted(p.name for p in path.parent.iterdir())
    done, rss = _analyse(path, *extra, process=process)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert str(path) in lines[0] and message in lines[0], lines[0]
    assert sorted(p.name for p in path.parent.iterdir()) == before  # nothing written
    assert rss < RSS_LIMIT_MB, f"{rss:.0f} MB"


#: Each case in this process (the fast tier) and as a subprocess whose peak RSS is measured (slow).
PROCESS = [pytest.param(False, id="in-process"), pytest.param(True, id="subprocess", marks=pytest.mark.slow)]


def _set_buffer(name: str, values: np.ndarray):
    def tamper(program: dict) -> None:
        (ph,) = [
            p for p in program["placeholders"] if p["kind"] in ("buffer", "constant") and name in p["target"]
        ]
        ph["data"] = base64.b64encode(values.astype(ph["dtype"]).tobytes()).decode()

    return tamper


def _node(op: str, change):
    def tamper(program: dict) -> None:
        node = next(n for n in program["nodes"] if n["op"] == op)
        change(node, program)

    return tamper


def _to_bool_before_a_product(node: dict, program: dict) -> None:
    """A cast of the concatenated inputs to bool feeding the first matrix product."""
    cat = next(n for n in program["nodes"] if n["op"] == "aten.cat.default")
    program["nodes"].insert(
        program["nodes"].index(cat) + 1,
        {"name": "as_bool", "op": "aten._to_copy.default", "args": [{"node": cat["name"]}],
         "kwargs": {"dtype": {"dtype": "bool"}}},
    )  # fmt: skip
    node["args"] = [{"node": "as_bool"} if a == {"node": cat["name"]} else a for a in node["args"]]


HOSTILE = {
    "an operation outside the whitelist": (
        Critic(),
        _node("aten.tanh.default", lambda n, p: n.update(op="builtins.exec")),
        [],
        "not supported",
    ),
    "a reference to an undefined node": (
        Critic(),
        _node("aten.tanh.default", lambda n, p: n.update(args=[{"node": "nowhere"}])),
        [],
        "nowhere",
    ),
    "a cycle (a node that uses itself)": (
        Critic(),
        _node("aten.tanh.default", lambda n, p: n.update(args=[{"node": n["name"]}])),
        [],
        "refused program",
    ),
    "a pickle where a buffer's values belong": (
        Divides(),
        lambda p: next(ph for ph in p["placeholders"] if ph["kind"] in ("buffer", "constant")).update(
            data=base64.b64encode(b"\x80\x04cos\nsystem\n.").decode()
        ),
        [],
        "refused program",
    ),
    "one sample's intermediate values above the memory budget": (
        Widened(2**24),
        None,
        ["--max-memory", "64M"],
        "one sample's intermediate values take",
    ),
    "work above the compute budget": (
        Deep(100, 256),
        None,
        ["--resolution", "51", "--samples", "2048"],
        "--max-flops raises it",
    ),
    "an integer division by zero": (
        Divides(),
        _set_buffer("divisor", np.zeros(1)),
        [],
        "fails on the recorded values",
    ),
    "a product of bool matrices": (
        Critic(),
        _node("aten.linear.default", _to_bool_before_a_product),
        [],
        "multiplies torch.bool",
    ),
    "a Hessian of a network torch cannot differentiate twice": (
        HardSigmoid(),
        None,
        ["--hessian"],
        "cannot be differentiated twice",
    ),
    "a critic with three outputs per sample": (
        Critic(out=3),
        None,
        [],
        "'critic' network gives 3 values per sample",
    ),
}


@pytest.mark.parametrize("process", PROCESS)
@pytest.mark.parametrize("case", HOSTILE, ids=list(HOSTILE))
def test_a_hostile_program_is_refused_in_one_line_in_bounded_memory(case, process, tmp_path):
    critic, tamper, extra, message = HOSTILE[case]
    _refused(_recording(tmp_path / "run.mcap", critic, tamper), message, *extra, process=process)


CONFIGS = {
    "dt NaN": ({"task": {"dt": float("nan")}}, "task.dt: expected a finite number"),
    "dt negative": ({"task": {"dt": -0.1}}, "task.dt: expected a number above 0"),
    "gamma infinite": ({"gamma": float("inf"), "task": {"dt": 0.05}}, "gamma: expected a finite number"),
    "gamma 1.5": ({"gamma": 1.5, "task": {"dt": 0.05}}, "gamma: expected a number from 0 to 1"),
    "objective unknown": ({"objective": "profit", "task": {"dt": 0.05}}, "objective: expected one of"),
    "task a list": ({"task": [0.05]}, "task: expected an object"),
}


@pytest.mark.parametrize("process", PROCESS)
@pytest.mark.parametrize("case", CONFIGS, ids=list(CONFIGS))
def test_a_config_of_wrong_types_or_ranges_is_refused(case, process, tmp_path):
    config, message = CONFIGS[case]
    _refused(_recording(tmp_path / "run.mcap", Critic(), config=config), message, process=process)


@pytest.mark.slow
def test_a_program_above_the_memory_budget_is_analysed_in_chunks_of_samples(tmp_path):
    """2**18 values per sample (1 MiB): all 64 samples at once would take 64 MiB of one product's
    intermediate values; under a 16 MiB budget they run 16 at a time, and the values are those of the
    unchunked evaluation."""
    path = _recording(tmp_path / "run.mcap", Widened(2**18))
    chunked, rss = _analyse(path, "--max-memory", "16M")
    assert chunked.returncode == 0, chunked.stderr
    assert rss < RSS_LIMIT_MB
    values = np.load(path.with_suffix(".analysis.npz"))["critic_values"]
    whole, _ = _analyse(path, "--max-memory", "1G", "--force")
    assert whole.returncode == 0, whole.stderr
    np.testing.assert_allclose(np.load(path.with_suffix(".analysis.npz"))["critic_values"], values, rtol=1e-6)


def test_a_large_honest_critic_just_under_the_compute_budget_is_analysed(tmp_path):
    """The compute estimate of a deep critic, then the same analysis with the budget just above it
    (analysed) and just below it (refused)."""
    from analysis.run import AnalysisOptions, analysis_work
    from telemetry import open_recording

    path = _recording(tmp_path / "run.mcap", Deep(8, 64))
    with open_recording(path) as rec:
        work = analysis_work(rec, AnalysisOptions(resolution=5, samples=64, probes=16))
    # the estimate counts the 8 shared 64 x 64 products per critic evaluation, at least
    assert work > 5 * 5 * (64 + 16) * 8 * 2 * 64 * 64
    done, _ = _analyse(path, "--max-flops", f"{work * 1.01:.6e}", process=False)
    assert done.returncode == 0, done.stderr
    _refused(path, "--max-flops raises it", "--max-flops", f"{work * 0.99:.6e}", "--force", process=False)


def test_compare_refuses_work_above_its_compute_budget_in_one_line(tmp_path, cli):
    first = _recording(tmp_path / "a.mcap", Deep(8, 64))
    second = _recording(tmp_path / "b.mcap", Deep(8, 64))
    before = sorted(p.name for p in tmp_path.iterdir())
    done = cli("compare", first, second, "-o", tmp_path / "both.rrd", *SMALL, "--max-flops", "1e6")
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert str(first) in line and "--max-flops raises it" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    done = cli("compare", first, second, "-o", tmp_path / "both.rrd", *SMALL)
    assert done.returncode == 0, done.stderr
