"""Networks rebuilt from recorded layouts, evaluated for many weight vectors at once.

Analysis rebuilds the trainer's MLPs from the layout JSON recorded beside each vector stream (no
import of ``agents``), so that it is an independent check of what was trained.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from numba import njit, prange

from analysis import budgets
from analysis.defaults import DEVICES
from analysis.errors import AnalysisError
from telemetry.fast_tanh import tanh32

#: The widest layer an MLP layout may declare.
MAX_WIDTH = 2**20


@dataclass(frozen=True)
class MLPSpec:
    """A tanh MLP as the recorded layout describes it (torch ``nn.Linear`` weight convention).

    The layout's ``mlp`` entry holds ``sizes`` (input, hidden..., output), ``activation`` (hidden
    layers only; tanh), ``output_activation`` (``identity`` or ``tanh``), ``output_scale`` (multiplies
    the output after its activation) and ``input_scale`` (multiplies each input feature first).
    Flat vectors hold, per layer, the weight (out, in) row-major, then the bias.
    """

    sizes: list[int]
    output_activation: str
    output_scale: float
    input_scale: np.ndarray  # multiplies the input features

    @classmethod
    def from_layout(cls, layout: dict) -> MLPSpec:
        try:
            mlp = layout["mlp"]
            sizes = [int(s) for s in mlp["sizes"]]
            if len(sizes) < 2 or not all(1 <= s <= MAX_WIDTH for s in sizes):
                raise AnalysisError(
                    f"an MLP's sizes must be 2 or more widths from 1 to {MAX_WIDTH}, got {sizes}"
                )
            if mlp.get("activation", "tanh") != "tanh":
                raise AnalysisError(f"unsupported activation {mlp['activation']!r}")
            if mlp.get("output_activation", "identity") not in ("identity", "tanh"):
                raise AnalysisError(f"unsupported output activation {mlp['output_activation']!r}")
            spec = cls(
                sizes=sizes,
                output_activation=mlp.get("output_activation", "identity"),
                output_scale=float(mlp.get("output_scale", 1.0)),
                input_scale=np.asarray(mlp.get("input_scale", [1.0] * sizes[0]), dtype=np.float32),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise AnalysisError(f"vector layout does not describe an MLP ({exc})") from None
        if spec.input_scale.shape != (sizes[0],) or not (
            np.isfinite(spec.input_scale).all() and np.isfinite(spec.output_scale)
        ):
            raise AnalysisError(
                f"an MLP's input_scale must be {sizes[0]} finite numbers and its output_scale finite"
            )
        if spec.num_params != int(layout.get("dim", spec.num_params)):
            dim = layout.get("dim")
            raise AnalysisError(
                f"vector layout sizes {sizes} make {spec.num_params} weights, the vectors have {dim}"
            )
        return spec

    @property
    def num_params(self) -> int:
        return sum(o * i + o for i, o in zip(self.sizes[:-1], self.sizes[1:]))

    @property
    def activation_floats(self) -> int:
        """Activations one sample costs (every layer's outputs), for chunking to a memory budget."""
        return sum(self.sizes[1:])

    @property
    def input_floats(self) -> int:
        return self.sizes[0]

    @property
    def output_floats(self) -> int:
        return self.sizes[-1]

    @property
    def flops_per_sample(self) -> int:
        """Floating-point operations of one evaluation on one sample: the products and bias adds of
        every layer and its activation."""
        return sum(2 * i * o + 2 * o for i, o in zip(self.sizes[:-1], self.sizes[1:]))

    def filters(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, bool]]:
        """Views of stacked flat vectors (G, P) for filter normalisation: per tensor, (G, out, -1)
        and whether it is a weight matrix (normalised per output row) or a bias (zeroed)."""
        return [part for w, b in self.layers(flat) for part in ((w, True), (b.transpose(1, 2), False))]

    def layers(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight (G, out, in), bias (G, 1, out)) views of stacked flat vectors (G, P)."""
        out, offset, g = [], 0, flat.shape[0]
        for i, o in zip(self.sizes[:-1], self.sizes[1:]):
            w = flat[:, offset : offset + o * i].view(g, o, i)
            offset += o * i
            out.append((w, flat[:, offset : offset + o].view(g, 1, o)))
            offset += o
        return out

    def forward(
        self, flat: torch.Tensor, inputs: torch.Tensor, workspace: Workspace | None = None
    ) -> torch.Tensor:
        """Outputs (G, S, out) of G networks (rows of ``flat``) on S inputs (S, in) or (G, S, in).

        With a ``workspace`` the hidden activations land in its reused buffers, so the result is
        only valid until the next call with the same workspace. Where autograd records (grad mode
        on and ``flat`` or ``inputs`` requiring grad) the workspace is not used: the same operations
        then write fresh tensors (autograd cannot record into ``out=``), so the result is
        differentiable, twice too (Hessian-vector products), with the same values."""
        recording = torch.is_grad_enabled() and (flat.requires_grad or inputs.requires_grad)
        ws = None if recording else workspace if workspace is not None else Workspace()
        g = flat.shape[0]
        h = inputs * torch.as_tensor(self.input_scale, dtype=inputs.dtype, device=inputs.device)
        layers = self.layers(flat)

        def buffer(n: int, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor | None:
            return None if ws is None else ws.take((id(self), n), shape, like)

        for n, (w, b) in enumerate(layers):
            width = w.shape[1]
            if h.dim() == 2:  # shared inputs: one broadcast matmul over [h, 1] that adds the bias too
                h = torch.cat([h, h.new_ones(len(h), 1)], dim=1)
                h = torch.matmul(
                    h,
                    torch.cat([w, b.transpose(1, 2)], dim=2).transpose(1, 2),
                    out=buffer(n, (g, len(h), width), h),
                )
            elif width == 1:  # a batched GEMV runs ~2.5x faster as w (1, in) @ hᵀ (in, S)
                s = h.shape[1]
                h = torch.baddbmm(b, w, h.expand(g, s, -1).transpose(1, 2), out=buffer(n, (g, 1, s), h))
                h = h.transpose(1, 2)
            else:
                s = h.shape[1]
                h = torch.baddbmm(b, h.expand(g, s, -1), w.transpose(1, 2), out=buffer(n, (g, s, width), h))
            if n < len(layers) - 1:
                tanh_(h)
        if self.output_activation == "tanh":
            tanh_(h)
        return h * self.output_scale if self.output_scale != 1.0 else h


@njit(parallel=True, cache=True, fastmath={"reassoc", "contract"}, error_model="numpy")
def _tanh_flat(x):
    for i in prange(x.shape[0]):
        x[i] = tanh32(x[i])


def tanh_(h: torch.Tensor) -> torch.Tensor:
    """h ← tanh(h). A float32 CPU tensor outside autograd goes through
    :func:`telemetry.fast_tanh.tanh32` on numba's threads (within 6.5 ulp; about 1 G/s a core on
    every x86 CPU, where torch's own float32 tanh runs at 0.3-0.5 G/s on AVX2-only ones and 4-5 G/s
    on others: this path is never the slow one); anything else through torch's."""
    if h.device.type == "cpu" and h.dtype == torch.float32 and h.is_contiguous() and not h.requires_grad:
        _tanh_flat(h.numpy().reshape(-1))
        return h
    return h.tanh_()


class Workspace:
    """Activation buffers reused from one chunk of grid points to the next: fresh multi-megabyte
    tensors per chunk cost page faults that take about as long as the matmuls themselves."""

    def __init__(self) -> None:
        self._buffers: dict = {}

    def take(self, key, shape: tuple[int, ...], like: torch.Tensor) -> torch.Tensor:
        n = math.prod(shape)
        buf = self._buffers.get(key)
        if buf is None or buf.numel() < n or buf.dtype != like.dtype or buf.device != like.device:
            buf = self._buffers[key] = torch.empty(n, dtype=like.dtype, device=like.device)
        return buf[:n].view(shape)


def check_device(name: str) -> str:
    """``name`` if it is one of :data:`DEVICES`, else an :class:`AnalysisError`."""
    if name not in DEVICES:
        raise AnalysisError(f"unknown device {name!r} ({' or '.join(DEVICES)})")
    return name


def torch_device(name: str) -> torch.device:
    """The torch device ``name`` ("cpu" or "cuda"), refused if it is not available here."""
    if check_device(name) == "cuda" and not torch.cuda.is_available():
        raise AnalysisError("--device cuda: no CUDA device is available")
    return torch.device(name)


class ProgramNetwork:
    """A recorded network program (:mod:`analysis.programs`, for networks that are not the trainer's
    plain MLPs) behind :class:`MLPSpec`'s interface: :meth:`forward` takes the inputs side by side
    (state, then action, as the losses build them) and splits them into the program's inputs; a
    program with several outputs (e.g. twin Q-heads) shows output ``output``."""

    def __init__(self, program, output: int = 0) -> None:
        if not 0 <= output < program.num_outputs:
            raise AnalysisError(f"the network has {program.num_outputs} output(s); output {output} asked")
        self.program, self.output = program, output
        self.num_params = program.dim
        self._input_sizes = [math.prod(shape) for shape in program.input_shapes]  # per sample
        self.input_floats = sum(self._input_sizes)
        self.activation_floats = program.activations
        self.output_floats = math.prod(program.output_shapes[output])

    def forward(
        self, flat: torch.Tensor, inputs: torch.Tensor, workspace: Workspace | None = None
    ) -> torch.Tensor:
        """Outputs (G, S, out) of G networks (rows of ``flat``) on S inputs (S, in) or (1, S, in)."""
        if inputs.dim() == 3:  # one set of inputs per weight row: only a single row here
            if len(flat) != 1:
                raise AnalysisError("per-row inputs are supported for a single weight row only")
            inputs = inputs[0]
        parts, start = [], 0
        for size, shape in zip(self._input_sizes, self.program.input_shapes):
            parts.append(inputs[:, start : start + size].reshape(len(inputs), *shape))
            start += size
        if start != inputs.shape[1]:
            raise AnalysisError(f"the network takes {start} input values per sample, got {inputs.shape[1]}")
        # in chunks of samples whose intermediate values fit the memory budget: the values are the
        # same, each sample's evaluation is independent of the others'
        wide = flat.dtype == torch.float64 or (torch.is_grad_enabled() and flat.requires_grad)
        pair = self.program.activations * (flat.element_size() * (3 if wide else 1))
        what = self.program.source or f"the {self.program.name!r} program"
        chunk = budgets.sample_chunk(len(flat), pair, len(inputs), what)
        outs = [
            self.program.forward(flat, *(p[a : a + chunk] for p in parts), output=self.output)
            for a in range(0, max(1, len(inputs)), chunk)
        ]
        out = outs[0] if len(outs) == 1 else torch.cat(outs, dim=1)
        return out.reshape(len(flat), len(inputs), -1)

    @property
    def flops_per_sample(self) -> int:
        """Floating-point operations of one evaluation on one sample (the meta pass's estimate)."""
        return self.program.flops

    def filters(self, flat: torch.Tensor) -> list[tuple[torch.Tensor, bool]]:
        """As :meth:`MLPSpec.filters`: tensors of two or more dimensions are weights (normalised per
        output row, Li et al.), the rest (biases, norm scales) are zeroed."""
        g = flat.shape[0]
        return [
            (flat[:, t["offset"] : t["offset"] + t["size"]].view(g, t["shape"][0] if t["shape"] else 1, -1),
             len(t["shape"]) >= 2)
            for t in self.program.tensors
        ]  # fmt: skip
