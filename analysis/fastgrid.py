"""The critic losses of a tanh MLP on a plane, with the plane's algebra (the fast path of the grid).

On a plane, a grid point's weights are w = o + αδ + βη, so the first layer's pre-activation is affine
in (α, β):

    W1(α, β) x + b1(α, β) = (W1ₒ x + b1ₒ) + α (W1_δ x + b1_δ) + β (W1_η x + b1_η)

Three products per sample (computed once, in float64) serve every grid point: the first layer costs
two multiply-adds per unit instead of a ``fan_in``-long dot product. What is left per (grid point,
sample) is irreducible: the tanh of every hidden unit and the matrix products of the later layers,
whose weights and inputs both change from point to point.

Each chunk of grid points runs in three stages:

1. numba, fused: ``h1 = tanh(P0 + α Pδ + β Pη)`` for every point of the chunk and every sample;
2. torch, the later hidden layers: one batched matrix product per layer (MKL), tanh in place;
3. numba, fused: the output unit's dot product with the tanh of the last hidden layer, the output
   activation and scale, the residual against the TD target, the per-sample loss and its mean.

tanh is :func:`telemetry.fast_tanh.tanh32` (within 6.5 ulp); values equal a point-by-point evaluation
to float32 rounding (tests hold them to the per-point path and to an independent re-implementation).

Opt-in (``evaluate_plane(..., algebra=True)``): for the paper's critic the algebra saves the first
layer's 10x64 product, a tenth of the FLOPs, and on 2-core CPUs the 64x64 products and the tanh it
leaves take as long as the batched grid's whole pass (measured 0.95x, ``benchmarks/landscape_bench.py``).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from telemetry.fast_tanh import tanh32

#: Per-sample loss kinds of stage 3 (see :func:`residual_kind`).
SQUARED, HUBER, HALF_SQUARED = 0, 1, 2
_JIT = dict(cache=True, fastmath={"reassoc", "contract"}, boundscheck=False, error_model="numpy")


@njit(parallel=True, **_JIT)
def _first_layer(p0, pd, pe, alphas, betas, activate, out):
    """out[g, s, k] = tanh(p0[s, k] + αᵍ pd[s, k] + βᵍ pe[s, k]) (or without the tanh)."""
    g_n, s_n, h_n = out.shape
    for g in prange(g_n):
        a, b = alphas[g], betas[g]
        for s in range(s_n):
            for k in range(h_n):
                z = p0[s, k] + a * pd[s, k] + b * pe[s, k]
                out[g, s, k] = tanh32(z) if activate else z


@njit(parallel=True, **_JIT)
def _output_loss(z, w_out, b_out, targets, tanh_output, scale, kind, kappa, out):
    """out[g] = mean_s ℓ(scale · act(Σ_k w_out[g, k] tanh(z[g, s, k]) + b_out[g]) − y_s)."""
    g_n, s_n, h_n = z.shape
    for g in prange(g_n):
        total = 0.0
        for s in range(s_n):
            v = np.float32(0.0)
            for k in range(h_n):
                v += w_out[g, k] * tanh32(z[g, s, k])
            v += b_out[g]
            if tanh_output:
                v = tanh32(v)
            e = np.float64(v * scale) - targets[s]
            if kind == SQUARED:
                total += e * e
            elif kind == HALF_SQUARED:
                total += 0.5 * e * e
            else:
                ae = abs(e)
                total += 0.5 * e * e if ae <= kappa else kappa * (ae - 0.5 * kappa)
        out[g] = total / s_n


def residual_kind(training_loss: dict | None) -> tuple[int, float]:
    """(kind, κ) of stage 3 for the paper's squared residual (None) or a recorded training loss."""
    if training_loss is None:
        return SQUARED, math.inf
    if training_loss.get("kind") == "huber":
        return HUBER, float(training_loss["kappa"])
    return HALF_SQUARED, math.inf


def applies(loss) -> bool:
    """Whether the fast path evaluates ``loss``: a critic residual loss (:class:`CriticResidual`) of a
    tanh MLP with one output and at least one hidden layer, on the CPU."""
    r = loss.residual
    sizes = getattr(r.spec, "sizes", None) if r is not None else None
    return sizes is not None and len(sizes) >= 3 and sizes[-1] == 1 and r.inputs.device.type == "cpu"


def critic_plane_losses(
    spec,
    origin: np.ndarray,
    directions: np.ndarray,
    alphas: np.ndarray,
    betas: np.ndarray,
    inputs: torch.Tensor,
    targets: torch.Tensor,
    training_loss: dict | None,
    chunk: int,
) -> np.ndarray:
    """The critic loss at (αᵢ, βᵢ) for each i of the flat ``alphas``/``betas`` (as float64), on the
    (S, in) ``inputs`` and (S,) TD ``targets``; the plane through ``origin`` along ``directions``."""
    sizes = spec.sizes
    n_in, h1 = sizes[0], sizes[1]
    plane = np.stack([origin, directions[0], directions[1]])  # (3, D) float64
    w1 = plane[:, : h1 * n_in].reshape(3, h1, n_in)
    b1 = plane[:, h1 * n_in : h1 * n_in + h1]
    x = inputs.double().numpy() * spec.input_scale.astype(np.float64)
    p0, pd, pe = (np.ascontiguousarray((x @ w1[i].T + b1[i]).astype(np.float32)) for i in range(3))
    y = targets.double().numpy()
    kind, kappa = residual_kind(training_loss)
    hidden = len(sizes) - 2
    offset = h1 * n_in + h1  # where the later layers start in the flat vector
    o_t, d_t = torch.as_tensor(origin[offset:]), torch.as_tensor(directions[:, offset:])
    coords = torch.as_tensor(np.stack([alphas, betas], axis=1), dtype=torch.float64)
    out = np.empty(len(alphas))
    n_s = len(x)
    buffers: dict = {}

    def take(key, shape):
        n = math.prod(shape)
        if key not in buffers or buffers[key].numel() < n:
            buffers[key] = torch.empty(n, dtype=torch.float32)
        return buffers[key][:n].view(shape)

    for start in range(0, len(alphas), chunk):
        stop = min(len(alphas), start + chunk)
        g = stop - start
        h = take("h1", (g, n_s, h1))
        _first_layer(p0, pd, pe, alphas[start:stop].astype(np.float32), betas[start:stop].astype(np.float32),
                     hidden > 1, h.numpy())  # fmt: skip
        rest = torch.addmm(o_t, coords[start:stop], d_t).float()  # (g, D - offset): this chunk's later layers
        pos, n_prev = 0, h1
        for layer, width in enumerate(sizes[2:-1], start=1):
            w = rest[:, pos : pos + width * n_prev].view(g, width, n_prev)
            b = rest[:, pos + width * n_prev : pos + width * n_prev + width].view(g, 1, width)
            pos += width * n_prev + width
            h = torch.baddbmm(b, h, w.transpose(1, 2), out=take(("z", layer), (g, n_s, width)))
            if layer < hidden - 1:
                h.tanh_()
            n_prev = width
        w_out = rest[:, pos : pos + n_prev].contiguous()
        b_out = rest[:, pos + n_prev].contiguous()
        _output_loss(h.numpy(), w_out.numpy(), b_out.numpy(), y, spec.output_activation == "tanh",
                     np.float32(spec.output_scale), kind, kappa, out[start:stop])  # fmt: skip
    return out
