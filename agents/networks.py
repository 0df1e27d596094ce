"""Actor and critic MLPs and their flat parameter layout.

Flat parameter vectors follow PyTorch's own order: ``torch.nn.utils.parameters_to_vector`` of the
module, i.e. ``fc1.weight (out, in), fc1.bias, fc2.weight, fc2.bias, out.weight, out.bias``, each
row-major. :func:`layout` describes that order and how to rebuild the network, and is what the
telemetry records beside every vector stream.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from dynamics import ACTION_DIM, STATE_DIM

#: The layers of both networks, in parameter order.
LAYERS = ("fc1", "fc2", "out")


class Actor(nn.Module):
    """π(x) = max_torque · tanh(W3 tanh(W2 tanh(W1 (s ⊙ x) + b1) + b2) + b3), s the state scale (1).
    ``hidden`` 0: the linear actor π(x) = max_torque · tanh(W (s ⊙ x) + b), one layer ``out``."""

    def __init__(self, hidden: int = 64, max_torque: float = 0.5, state_scale=None) -> None:
        super().__init__()
        self.max_torque = max_torque
        self.state_scale = None if state_scale is None else torch.tensor(state_scale, dtype=torch.float32)
        self.hidden = hidden
        if hidden:
            self.fc1 = nn.Linear(STATE_DIM, hidden)
            self.fc2 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden or STATE_DIM, ACTION_DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.state_scale is not None:
            x = x * self.state_scale
        if self.hidden:
            x = torch.tanh(self.fc2(torch.tanh(self.fc1(x))))
        return self.max_torque * torch.tanh(self.out(x))


class Critic(nn.Module):
    """J(x, u) = W3 tanh(W2 tanh(W1 [x, u / max_torque] + b1) + b2) + b3 (cost-to-go estimate)."""

    def __init__(self, hidden: int = 64, max_torque: float = 0.5) -> None:
        super().__init__()
        self.max_torque = max_torque
        self.fc1 = nn.Linear(STATE_DIM + ACTION_DIM, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        z = torch.cat([x, u / self.max_torque], dim=-1)
        return self.out(torch.tanh(self.fc2(torch.tanh(self.fc1(z))))).squeeze(-1)


class _MLP(nn.Module):
    """W3 tanh(W2 tanh(W1 z + b1) + b2) + b3 (the layers of :data:`LAYERS`)."""

    def __init__(self, sizes: list[int]) -> None:
        super().__init__()
        self.fc1 = nn.Linear(sizes[0], sizes[1])
        self.fc2 = nn.Linear(sizes[1], sizes[2])
        self.out = nn.Linear(sizes[2], sizes[3])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.out(torch.tanh(self.fc2(torch.tanh(self.fc1(z)))))


class QuadraticCritic(nn.Module):
    """The quadratic critic (:mod:`agents.quadratic`): J(x, u) = Σ_{i≤j} w_ij z_i z_j + b with
    z = [sign(q0) q_{1:3}, ω, u / u_max] (sign(0) = 1). Its flat vector is ``weight`` (the 45 w_ij,
    row-major upper triangle), then ``bias``. Recorded as a network program."""

    def __init__(self, max_torque: float) -> None:
        super().__init__()
        n = 3 + 3 + ACTION_DIM
        rows, cols = torch.triu_indices(n, n)
        self.weight = nn.Parameter(torch.zeros(len(rows)))
        self.bias = nn.Parameter(torch.zeros(1))
        # z zᵀ flattened (n², row-major) times this 0/1 matrix picks the upper triangle, in order.
        select = torch.zeros(n * n, len(rows))
        select[rows * n + cols, torch.arange(len(rows))] = 1.0
        self.register_buffer("select", select)
        self.register_buffer("inv_max_torque", torch.tensor(1.0 / max_torque, dtype=torch.float32))

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        sign = 1.0 - 2.0 * (x[..., :1] < 0).to(x.dtype)
        z = torch.cat([x[..., 1:4] * sign, x[..., 4:7], u * self.inv_max_torque], dim=-1)
        products = (z.unsqueeze(-1) * z.unsqueeze(-2)).flatten(-2)
        return (products @ self.select) @ self.weight + self.bias[0]


def layer_sizes(kind: str, hidden: int) -> list[int]:
    """Widths from input to output of ``kind`` ("actor"; "critic" or "target_critic"). An actor with
    ``hidden`` 0 is one linear layer."""
    if kind == "actor":
        return [STATE_DIM, hidden, hidden, ACTION_DIM] if hidden else [STATE_DIM, ACTION_DIM]
    return [STATE_DIM + ACTION_DIM, hidden, hidden, 1]


def tensors(kind: str, hidden: int) -> list[dict]:
    """Name, shape, offset and size of every tensor of a flat ``kind`` vector, in parameter order:
    the one definition of the flat layout (counts, offsets and the recorded layout derive from it)."""
    sizes = layer_sizes(kind, hidden)
    out, offset = [], 0
    for layer, (i, o) in zip(LAYERS[-(len(sizes) - 1) :], zip(sizes[:-1], sizes[1:])):
        for name, shape in ((f"{layer}.weight", [o, i]), (f"{layer}.bias", [o])):
            size = math.prod(shape)
            out.append({"name": name, "shape": shape, "offset": offset, "size": size})
            offset += size
    return out


def num_params(kind: str, hidden: int) -> int:
    last = tensors(kind, hidden)[-1]
    return last["offset"] + last["size"]


def layout(
    kind: str,
    hidden: int,
    max_torque: float,
    actor_scale: float | None = None,
    state_scale: tuple[float, ...] | None = None,
) -> dict:
    """What a flat vector of ``kind`` ("actor", "critic", "target_critic") holds and how to rebuild it
    (the JSON recorded beside the vector stream; docs/recording-format.md documents every key).
    ``actor_scale``: the actor's output scale (default ``max_torque``); ``state_scale``: the actor's
    per-feature input scale (default 1)."""
    base = "actor" if kind == "actor" else "critic"
    mlp = {
        "sizes": layer_sizes(base, hidden),
        "activation": "tanh",
        "output_activation": "tanh" if base == "actor" else "identity",
        "output_scale": (max_torque if actor_scale is None else actor_scale) if base == "actor" else 1.0,
        "weight_convention": "torch.nn.Linear: weight (out, in), y = x W^T + b",
    }
    if base == "critic":
        mlp["inputs"] = f"concat(state[{STATE_DIM}], action[{ACTION_DIM}] / max_torque)"
        mlp["input_scale"] = [1.0] * STATE_DIM + [1.0 / max_torque] * ACTION_DIM
    else:
        mlp["inputs"] = f"state[{STATE_DIM}] = [q0, q1, q2, q3, w1, w2, w3]"
        if state_scale is not None:
            mlp["input_scale"] = list(state_scale)
    return {
        "network": base,
        "order": "torch parameters_to_vector",
        "tensors": tensors(base, hidden),
        "mlp": mlp,
        "dim": num_params(base, hidden),
        "dtype": "float32",
    }


def initial_parameters(
    kind: str, hidden: int, generator: torch.Generator, output_scale: float = 1.0
) -> torch.Tensor:
    """A flat float32 vector with PyTorch's default ``nn.Linear`` init (U(±1/√fan_in)), drawn from
    ``generator`` so that every implementation starts from the same weights; the last layer's
    weights and bias multiplied by ``output_scale`` (the same draws, so later draws are unchanged)."""
    sizes = layer_sizes(kind, hidden)
    parts = []
    for layer, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        bound = (output_scale if layer == len(sizes) - 2 else 1.0) / math.sqrt(i)
        parts.append((torch.rand(o * i, generator=generator, dtype=torch.float64) * 2 - 1) * bound)
        parts.append((torch.rand(o, generator=generator, dtype=torch.float64) * 2 - 1) * bound)
    return torch.cat(parts).to(torch.float32)
