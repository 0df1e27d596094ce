"""analysis.programs: a module's computation as safe JSON data, evaluated on blocks of weight rows."""

from __future__ import annotations

import base64
import json
import pickle

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from agents.networks import Critic, layout
from analysis.networks import MLPSpec
from analysis.programs import SUPPORTED_OPS, Program, ProgramError, export_program
from landscape.cli import input_errors
from telemetry.programs import _resolve

#: Relative tolerance of program values against the module's own (float32, different op order).
RTOL = 1e-5
ATOL = 1e-6


class LayerNormResidualCritic(nn.Module):
    """Q(s, a) = out(h + relu(fc(h))), h = relu(LayerNorm(inp([s, a])))."""

    def __init__(self, obs_dim: int = 3, act_dim: int = 2, hidden: int = 32) -> None:
        super().__init__()
        self.inp = nn.Linear(obs_dim + act_dim, hidden)
        self.ln = nn.LayerNorm(hidden)
        self.fc = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        h = F.relu(self.ln(self.inp(torch.cat([s, a], dim=1))))
        return self.out(h + F.relu(self.fc(h)))


class CleanRLActor(nn.Module):
    """CleanRL's TD3 actor: tanh output scaled by registered buffers."""

    def __init__(self, obs_dim: int = 3, act_dim: int = 2, hidden: int = 16) -> None:
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.fc_mu = nn.Linear(hidden, act_dim)
        self.register_buffer("action_scale", torch.tensor([2.0, 0.5]))
        self.register_buffer("action_bias", torch.tensor([0.0, 0.25]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        return torch.tanh(self.fc_mu(x)) * self.action_scale + self.action_bias


class TwinCritic(nn.Module):
    """SB3-style: a tuple of two Q heads, features computed without gradients."""

    def __init__(self) -> None:
        super().__init__()
        self.q0 = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1))
        self.q1 = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor):
        with torch.set_grad_enabled(False):
            f = nn.Flatten()(obs.float())
        x = torch.cat([f, act], dim=1)
        return self.q0(x), self.q1(x)


class DataDependent(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(x) if x.sum() > 0 else -self.fc(x)


class Sorting(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc = nn.Linear(3, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sort(self.fc(x), dim=-1).values


def plane_rows(module: nn.Module, shape=(7, 5), seed: int = 0) -> torch.Tensor:
    """origin + a·d1 + b·d2 on a non-square grid of a × b, as (G, D) float32 rows."""
    g = torch.Generator().manual_seed(seed)
    origin = nn.utils.parameters_to_vector(module.parameters()).detach()
    d1, d2 = (torch.randn(origin.numel(), generator=g) * 0.3 for _ in range(2))
    a, b = torch.meshgrid(torch.linspace(-1, 1, shape[0]), torch.linspace(-0.5, 1.5, shape[1]), indexing="ij")
    return (origin + a.reshape(-1, 1) * d1 + b.reshape(-1, 1) * d2).float()


def per_point(make, rows: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
    """The user's own class, one fresh instance per row (the Li et al. loop)."""
    out = []
    for row in rows:
        net = make()
        nn.utils.vector_to_parameters(row, net.parameters())
        with torch.no_grad():
            value = net(*inputs)
        out.append(torch.stack(value) if isinstance(value, tuple) else value)
    return torch.stack(out)


@pytest.mark.parametrize("method", ["auto", "vmap"])
def test_grid_equals_per_point_evaluation_of_the_users_class(method):
    torch.manual_seed(0)
    s, a = torch.randn(13, 3), torch.rand(13, 2) * 2 - 1
    critic = LayerNormResidualCritic()
    program = Program.from_json(export_program(critic, (s[:1], a[:1]), name="critic"), source="critic")
    rows = plane_rows(critic)
    assert rows.shape == (35, program.dim)
    got = program.forward(rows, s, a, method=method)
    assert got.shape == (35, 13, 1)
    torch.testing.assert_close(got, per_point(LayerNormResidualCritic, rows, s, a), rtol=RTOL, atol=ATOL)

    actor = CleanRLActor()
    program = Program.from_json(export_program(actor, (s[:1],), name="actor"), source="actor")
    rows = plane_rows(actor, seed=1)
    got = program.forward(rows, s, method=method)
    assert got.shape == (35, 13, 2)
    torch.testing.assert_close(got, per_point(CleanRLActor, rows, s), rtol=RTOL, atol=ATOL)


#: The MLP path's tanh is ``telemetry.fast_tanh.tanh32`` (within 6.5 ulp of tanh), the program's is
#: torch's: through the critic's two hidden layers of 64 their values part by up to a few 1e-6.
TANH32_ATOL = 4e-6


def test_paper_critic_matches_the_mlp_fast_path():
    torch.manual_seed(1)
    critic = Critic(hidden=64, max_torque=0.5)
    x, u = torch.randn(64, 7), torch.rand(64, 3) - 0.5
    program = Program.from_json(export_program(critic, (x[:1], u[:1]), name="critic"), source="c")
    spec = MLPSpec.from_layout(layout("critic", 64, 0.5))
    rows = plane_rows(critic, shape=(4, 6))
    fast = spec.forward(rows, torch.cat([x, u], dim=1))[..., 0]
    for method in ("direct", "vmap"):
        got = program.forward(rows, x, u, method=method)
        torch.testing.assert_close(got, fast, rtol=RTOL, atol=TANH32_ATOL)


def test_tuple_outputs_and_choosing_one():
    module = TwinCritic()
    obs, act = torch.randn(5, 3), torch.randn(5, 1)
    program = Program.from_json(export_program(module, (obs[:1], act[:1]), name="qf"), source="qf")
    assert (program.num_inputs, program.num_outputs) == (2, 2)
    rows = plane_rows(module, shape=(2, 3))
    q0, _ = program.forward(rows, obs, act)
    ref = per_point(TwinCritic, rows, obs, act)  # (G, 2, S, 1)
    torch.testing.assert_close(q0, ref[:, 0], rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(program.forward(rows, obs, act, output=1), ref[:, 1], rtol=RTOL, atol=ATOL)


def test_json_round_trip_changes_nothing():
    module = CleanRLActor()
    data = export_program(module, (torch.randn(1, 3),), name="actor")
    text = json.dumps(data, allow_nan=False)
    assert json.loads(text) == data
    x, rows = torch.randn(9, 3), plane_rows(module, shape=(3, 2))
    a = Program.from_json(data, source="a").forward(rows, x)
    b = Program.from_json(json.loads(text), source="b").forward(rows, x)
    assert torch.equal(a, b)
    program = Program.from_json(json.loads(text), source="b")
    assert program.tensors == [
        {"name": n, "shape": list(p.shape), "offset": o, "size": p.numel()}
        for (n, p), o in zip(module.named_parameters(), [0, 48, 64, 320, 336, 368])
    ]
    assert program.dim == sum(p.numel() for p in module.parameters())


def test_every_supported_op_resolves_to_an_aten_overload():
    for op in SUPPORTED_OPS - {"getitem"}:
        assert isinstance(_resolve(op), torch._ops.OpOverload), op


def one_line(exc: pytest.ExceptionInfo, *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text
    assert isinstance(exc.value, input_errors())  # the CLI reports it in one line, exit 2
    for word in words:
        assert word in text, text


def test_unexportable_and_unsupported_modules_are_refused():
    with pytest.raises(ProgramError) as exc:
        export_program(DataDependent(), (torch.randn(1, 3),), name="critic")
    one_line(exc, "critic:", "cannot be exported by torch.export")
    with pytest.raises(ProgramError) as exc:
        export_program(Sorting(), (torch.randn(1, 3),), name="actor")
    one_line(exc, "actor:", "aten.sort", "not supported", "SUPPORTED_OPS")
    with pytest.raises(ProgramError) as exc:
        export_program(CleanRLActor(), (torch.randn(4, 3),), name="actor")
    one_line(exc, "actor:", "batch of one sample")


def tampered(data: dict, source: str, *words: str) -> None:
    with pytest.raises(ProgramError) as exc:
        Program.from_json(data, source=source)
    one_line(exc, source, "refused program", *words)


def program_dict() -> dict:
    return export_program(CleanRLActor(), (torch.randn(1, 3),), name="actor")


@pytest.mark.parametrize(
    "target", ["builtins.eval", "os.system", "torch.ops.aten.sort.default", "aten.sort.default"]
)
def test_a_non_whitelisted_target_is_refused_and_nothing_runs(tmp_path, target):
    marker = tmp_path / "ran"
    data = program_dict()
    data["nodes"][0]["op"] = target
    data["nodes"][0]["args"] = (
        [f"touch {marker}"] if target == "os.system" else [f"open({str(marker)!r}, 'w')"]
    )
    tampered(data, "run.mcap:actor", "not supported")
    assert not marker.exists()


class _WritesAFile:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_a_pickle_where_a_buffer_should_be_is_refused_without_unpickling(tmp_path):
    marker = tmp_path / "unpickled"
    blob = base64.b64encode(pickle.dumps(_WritesAFile(str(marker)))).decode("ascii")
    data = program_dict()
    buffer = next(p for p in data["placeholders"] if p["kind"] == "buffer")
    buffer["data"] = blob
    tampered(data, "run.mcap:actor", "bytes")
    assert not marker.exists()
    buffer["dtype"] = "object"
    tampered(data, "run.mcap:actor", "dtype")
    buffer.pop("dtype")
    buffer["pickle"] = blob
    tampered(data, "run.mcap:actor", "placeholder keys")
    assert not marker.exists()


def test_wrong_sizes_and_encodings_are_refused():
    data = program_dict()
    data["dim"] += 1
    tampered(data, "p", "dim")
    data = program_dict()
    data["tensors"][1]["size"] = 3
    tampered(data, "p", "size")
    data = program_dict()
    data["tensors"][0]["shape"] = [16, 4]  # size no longer matches, nor would the graph
    tampered(data, "p")
    data = program_dict()
    data["version"] = 99
    tampered(data, "p", "version")
    data = program_dict()
    data["nodes"][0]["args"][0] = {"node": "nowhere"}
    tampered(data, "p", "not an earlier value")
    data = program_dict()
    data["nodes"][0]["args"].append({"callable": "os.system"})
    tampered(data, "p", "not recognised")
    data = program_dict()
    data["placeholders"][0]["target"] = "fc9.weight"
    tampered(data, "p", "not in tensors")
    data = program_dict()
    data["nodes"][1]["args"] = [{"node": data["nodes"][0]["name"]}, {"node": data["nodes"][0]["name"]}]
    tampered(data, "p")  # relu with two tensors: the meta dry run refuses it
    program = Program.from_json(program_dict(), source="p")
    with pytest.raises(ProgramError, match="weights must be"):
        program.forward(torch.zeros(2, program.dim + 1), torch.zeros(3, 3))
    with pytest.raises(ProgramError, match="input 0 must be"):
        program.forward(torch.zeros(2, program.dim), torch.zeros(3, 4))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_gives_the_cpu_values():
    s, a = torch.randn(11, 3), torch.randn(11, 2)
    critic = LayerNormResidualCritic()
    program = Program.from_json(export_program(critic, (s[:1], a[:1]), name="critic"), source="c")
    rows = plane_rows(critic)
    cpu = program.forward(rows, s, a)
    for method in ("direct", "vmap"):
        gpu = program.forward(rows.cuda(), s.cuda(), a.cuda(), method=method)
        torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-4, atol=1e-5)


def test_a_cleanrl_sized_critic_takes_the_one_gemm_per_row_path_and_stays_exact():
    """256-unit layers on enough samples exceed the batched-product size, so each weight row's
    hidden layer is its own GEMM (the speed path); the values must not change."""
    from analysis import programs

    torch.manual_seed(3)

    class QNetwork(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc1, self.fc2, self.fc3 = nn.Linear(4, 256), nn.Linear(256, 256), nn.Linear(256, 1)

        def forward(self, x, a):
            return self.fc3(torch.relu(self.fc2(torch.relu(self.fc1(torch.cat([x, a], 1))))))

    s, a = torch.randn(40, 3), torch.rand(40, 1) * 2 - 1
    program = Program.from_json(export_program(QNetwork(), (s[:1], a[:1]), name="q"), source="q")
    rows = plane_rows(QNetwork(), seed=2)[:5]
    assert programs._LARGE_MATMUL <= 40 * 256 * 256  # the hidden layer takes the per-row path
    got = program.forward(rows, s, a, method="direct")
    torch.testing.assert_close(got, per_point(QNetwork, rows, s, a), rtol=RTOL, atol=ATOL)
    torch.testing.assert_close(got, program.forward(rows, s, a, method="vmap"), rtol=RTOL, atol=ATOL)
