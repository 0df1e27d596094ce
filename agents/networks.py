"""Actor and critic MLPs, their flat parameter layout, and the agents' random streams.

Flat parameter vectors follow PyTorch's own order: ``torch.nn.utils.parameters_to_vector`` of the
module, i.e. ``fc1.weight (out, in), fc1.bias, fc2.weight, fc2.bias, out.weight, out.bias``, each
row-major. :func:`layout` describes that order and how to rebuild the network, and is what the
telemetry records beside every vector stream.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

STATE_DIM = 7
ACTION_DIM = 3


class Actor(nn.Module):
    """π(x) = max_torque · tanh(W3 tanh(W2 tanh(W1 x + b1) + b2) + b3)."""

    def __init__(self, hidden: int = 64, max_torque: float = 0.5) -> None:
        super().__init__()
        self.max_torque = max_torque
        self.fc1 = nn.Linear(STATE_DIM, hidden)
        self.fc2 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, ACTION_DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.max_torque * torch.tanh(self.out(torch.tanh(self.fc2(torch.tanh(self.fc1(x))))))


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


def layer_sizes(kind: str, hidden: int) -> list[int]:
    return (
        [STATE_DIM, hidden, hidden, ACTION_DIM]
        if kind == "actor"
        else [STATE_DIM + ACTION_DIM, hidden, hidden, 1]
    )


def num_params(kind: str, hidden: int) -> int:
    sizes = layer_sizes(kind, hidden)
    return sum(o * i + o for i, o in zip(sizes[:-1], sizes[1:]))


def layout(kind: str, hidden: int, max_torque: float) -> dict:
    """What a flat vector of ``kind`` ("actor", "critic", "target_critic") holds and how to rebuild it."""
    base = "actor" if kind == "actor" else "critic"
    sizes = layer_sizes(base, hidden)
    tensors, offset = [], 0
    for layer, (i, o) in zip(("fc1", "fc2", "out"), zip(sizes[:-1], sizes[1:])):
        for name, shape in ((f"{layer}.weight", [o, i]), (f"{layer}.bias", [o])):
            size = math.prod(shape)
            tensors.append({"name": name, "shape": shape, "offset": offset, "size": size})
            offset += size
    mlp = {
        "sizes": sizes,
        "activation": "tanh",
        "output_activation": "tanh" if base == "actor" else "identity",
        "output_scale": max_torque if base == "actor" else 1.0,
        "weight_convention": "torch.nn.Linear: weight (out, in), y = x W^T + b",
    }
    if base == "critic":
        mlp["inputs"] = "concat(state[7], action[3] / max_torque)"
        mlp["input_scale"] = [1.0] * STATE_DIM + [1.0 / max_torque] * ACTION_DIM
    else:
        mlp["inputs"] = "state[7] = [q0, q1, q2, q3, w1, w2, w3]"
    return {
        "network": base,
        "order": "torch parameters_to_vector",
        "tensors": tensors,
        "mlp": mlp,
        "dim": offset,
        "dtype": "float32",
    }


def initial_parameters(kind: str, hidden: int, generator: torch.Generator) -> torch.Tensor:
    """A flat float32 vector with PyTorch's default ``nn.Linear`` init (U(±1/√fan_in)), drawn from
    ``generator`` so that every implementation starts from the same weights."""
    sizes = layer_sizes(kind, hidden)
    parts = []
    for i, o in zip(sizes[:-1], sizes[1:]):
        bound = 1.0 / math.sqrt(i)
        parts.append((torch.rand(o * i, generator=generator, dtype=torch.float64) * 2 - 1) * bound)
        parts.append((torch.rand(o, generator=generator, dtype=torch.float64) * 2 - 1) * bound)
    return torch.cat(parts).to(torch.float32)


class NoiseStream:
    """One agent's Gaussian draws for exploration and TPS noise, from its own seed.

    Drawn in blocks (cheap per step), each stream from its own child of ``SeedSequence(seed)``, so an
    agent's noise depends only on its seed, not on which other agents train beside it.
    """

    def __init__(self, seed: int, block: int = 4096) -> None:
        explore, smooth = np.random.SeedSequence(seed).spawn(2)
        self._rngs = {
            "explore": np.random.Generator(np.random.PCG64(explore)),
            "tps": np.random.Generator(np.random.PCG64(smooth)),
        }
        self._block = block
        self._buffers = {name: np.empty((0, ACTION_DIM)) for name in self._rngs}
        self._pos = dict.fromkeys(self._rngs, 0)

    def draw_block(self, name: str) -> np.ndarray:
        """The next ``block`` standard-normal 3-vectors of stream ``name`` at once."""
        return self._rngs[name].standard_normal((self._block, ACTION_DIM))

    def next(self, name: str) -> np.ndarray:
        """The next standard-normal 3-vector of stream ``name`` ("explore" or "tps")."""
        pos = self._pos[name]
        if pos == len(self._buffers[name]):
            self._buffers[name] = self.draw_block(name)
            pos = 0
        self._pos[name] = pos + 1
        return self._buffers[name][pos]


def agent_generator(seed: int) -> torch.Generator:
    """The torch generator that draws an agent's initial weights (actor first, then critic)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
