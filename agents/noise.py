"""Each agent's random streams: its initial weights and its exploration and TPS noise, from its seed.

An agent's draws depend only on its own seed, never on which other agents train beside it, so a run
trained alone and the same run trained in lockstep with others are identical.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dynamics import ACTION_DIM

#: Noise vectors drawn per refill: cheap per step, and the same draws whatever the block size.
NOISE_BLOCK = 4096


def agent_generator(seed: int) -> torch.Generator:
    """The torch generator that draws an agent's initial weights (actor first, then critic)."""
    return torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))


class NoiseStream:
    """One agent's Gaussian draws for exploration and TPS noise.

    Each stream comes from its own child of ``SeedSequence(seed)`` and is drawn in blocks.
    """

    def __init__(self, seed: int, block: int = NOISE_BLOCK) -> None:
        explore, smooth = np.random.SeedSequence(seed).spawn(2)
        self._rngs = {
            "explore": np.random.Generator(np.random.PCG64(explore)),
            "tps": np.random.Generator(np.random.PCG64(smooth)),
        }
        self.block = block
        self._buffers = {name: np.empty((0, ACTION_DIM)) for name in self._rngs}
        self._pos = dict.fromkeys(self._rngs, 0)

    def draw_block(self, name: str) -> np.ndarray:
        """The next ``block`` standard-normal 3-vectors of stream ``name`` at once."""
        return self._rngs[name].standard_normal((self.block, ACTION_DIM))

    def next(self, name: str) -> np.ndarray:
        """The next standard-normal 3-vector of stream ``name`` ("explore" or "tps")."""
        pos = self._pos[name]
        if pos == len(self._buffers[name]):
            self._buffers[name] = self.draw_block(name)
            pos = 0
        self._pos[name] = pos + 1
        return self._buffers[name][pos]


class StackedNoise:
    """K agents' :class:`NoiseStream` draws handed out as (K, 3) arrays, refilled a block at a time
    from each agent's own stream."""

    def __init__(self, streams: Sequence[NoiseStream]) -> None:
        self.streams = list(streams)
        self.block = self.streams[0].block
        self._buffers: dict[str, np.ndarray] = {}  # name -> (K, block, 3)
        self._pos: dict[str, int] = {}  # the same position for every agent: they draw in lockstep

    @classmethod
    def from_seeds(cls, seeds: Sequence[int]) -> StackedNoise:
        return cls([NoiseStream(s) for s in seeds])

    def next(self, name: str) -> np.ndarray:
        pos = self._pos.get(name, self.block)
        if pos == self.block:
            self._buffers[name] = np.stack([s.draw_block(name) for s in self.streams], axis=0)
            pos = 0
        self._pos[name] = pos + 1
        return self._buffers[name][:, pos]

    def window(self, name: str) -> tuple[np.ndarray, int]:
        """The buffer (K, block, 3) of stream ``name`` and the position of its next draw (refilled
        first if it is used up): :meth:`next` returns ``buffer[:, position]``, then the next ones
        in turn; :meth:`advance` takes draws that were read from the window."""
        pos = self._pos.get(name, self.block)
        if pos == self.block:
            self._buffers[name] = np.stack([s.draw_block(name) for s in self.streams], axis=0)
            self._pos[name] = pos = 0
        return self._buffers[name], pos

    def advance(self, name: str, n: int) -> None:
        """Take the next ``n`` draws of stream ``name`` (read from :meth:`window`)."""
        self._pos[name] += n

    def select(self, rows: Sequence[int]) -> StackedNoise:
        """The streams of agents ``rows`` only, each at the same point of its draws."""
        out = StackedNoise([self.streams[i] for i in rows])
        out._buffers = {name: buf[list(rows)] for name, buf in self._buffers.items()}
        out._pos = dict(self._pos)
        return out
