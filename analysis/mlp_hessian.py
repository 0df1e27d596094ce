"""Hessian-vector products of a critic residual loss on a recorded MLP, written out layer by layer.

The loss is L(w) = mean_t ℓ(J(x_t; w) − y_t) for a tanh MLP J (:class:`analysis.networks.MLPSpec`,
one output) on fixed samples, with ℓ(r) = r² (the paper's critic match loss), ½ r² or Huber(r; κ).
Its products H V for a block of directions V (B, D) are Pearlmutter's R-operator applied to the
gradient's backward pass: tangents of the forward pass (Ȧ_l, Ḣ_l), then of the backward pass
(Δ̇_l, Ġ_l), with the forward pass and gradient computed once at w0. Every product is a contiguous
matrix product over all B directions at once (autograd's double backward of the same loss runs on
transposed, strided operands).

Layout: samples × directions × units, (S, B, n), so each layer's products with W_l are one GEMM of
(S·B, n) and each product with a direction's V_l one GEMM against the B directions side by side.
"""

from __future__ import annotations

import numpy as np
import torch

from analysis.networks import MLPSpec

#: Floats of the per-sample matrices :meth:`MLPResidualHessian.trace` holds at once (64 MB).
TRACE_FLOATS = 8 * 2**20


def _slopes(loss: dict | None, residual: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ℓ'(r) and ℓ''(r) of the per-sample loss, elementwise."""
    kind = None if loss is None else loss.get("kind")
    if kind is None:
        return 2.0 * residual, torch.full_like(residual, 2.0)
    if kind == "half_squared":
        return residual, torch.ones_like(residual)
    kappa = float(loss["kappa"])  # huber: quadratic inside |r| < κ, linear outside (torch's choice)
    inside = residual.abs() < kappa
    return torch.where(inside, residual, kappa * residual.sign()), inside.to(residual.dtype)


def supports(spec: object, training_loss: dict | None) -> bool:
    """Whether :class:`MLPResidualHessian` computes this loss: a one-output tanh MLP and ℓ one of r²,
    ½ r², Huber."""
    kind = None if training_loss is None else training_loss.get("kind")
    return isinstance(spec, MLPSpec) and spec.sizes[-1] == 1 and kind in (None, "half_squared", "huber")


class MLPResidualHessian:
    """H = ∇²L(w0) of L(w) = mean_t ℓ(J(x_t; w) − y_t), float64: ``value``, ``gradient`` (D,),
    ``block_products(V)`` H V for directions V (B, D), ``products`` (directions multiplied so far).
    ``inputs`` (S, in), ``targets`` (S,), ``training_loss`` None for r², else as recorded."""

    def __init__(
        self,
        spec: MLPSpec,
        inputs: torch.Tensor,
        targets: torch.Tensor,
        training_loss: dict | None,
        w0: np.ndarray | torch.Tensor,
    ) -> None:
        if not supports(spec, training_loss):
            raise ValueError("not a one-output MLP with a squared, half-squared or Huber residual loss")
        f64 = torch.float64
        w = torch.as_tensor(w0).detach().to(dtype=f64, device="cpu").reshape(-1)
        self.spec, self.shape, self.products = spec, (w.numel(), w.numel()), 0
        self._layers = [(wl[0].contiguous(), bl[0, 0].contiguous()) for wl, bl in spec.layers(w[None])]
        self._transposed = [wl.T.contiguous() for wl, _ in self._layers]  # x @ Wᵀᵀ: BLAS's faster layout
        scale = torch.as_tensor(spec.input_scale, dtype=f64)
        h = inputs.detach().to(dtype=f64, device="cpu") * scale
        n = len(h)
        # forward: the layers' inputs H_{l-1}, σ'(A_l), σ''(A_l)
        self._inputs, self._d1, self._d2 = [], [], []
        last = len(self._layers) - 1
        for i, (wl, bl) in enumerate(self._layers):
            self._inputs.append(h)
            a = torch.addmm(bl, h, wl.T)
            if i < last or spec.output_activation == "tanh":
                h = torch.tanh(a)
                d1 = 1.0 - h * h
                self._d1.append(d1)
                self._d2.append(-2.0 * h * d1)
            else:
                h = a
                self._d1.append(None)
                self._d2.append(None)
        out = spec.output_scale * h[:, 0]
        residual = out - targets.detach().to(dtype=f64, device="cpu").reshape(-1)
        slope, curve = _slopes(training_loss, residual)
        per_sample = residual.square() if training_loss is None else None
        if training_loss is not None:
            kind = training_loss.get("kind")
            if kind == "half_squared":
                per_sample = 0.5 * residual.square()
            else:
                kappa = float(training_loss["kappa"])
                per_sample = torch.nn.functional.huber_loss(
                    residual, torch.zeros_like(residual), delta=kappa, reduction="none"
                )
        self.value = float(per_sample.mean())
        # dL/dout_t = ℓ'(r_t)/S and d²L/dout_t² = ℓ''(r_t)/S; out = s·H_L
        self._g_out = (spec.output_scale * slope / n)[:, None]  # (S, 1): dL/dH_L
        self._c_out = (spec.output_scale**2 * curve / n)[:, None]  # (S, 1): d²L/dH_L²
        # backward: Δ_l = G_l ⊙ σ'(A_l), G_{l-1} = Δ_l W_l; the gradient's blocks
        self._deltas: list[torch.Tensor] = [None] * len(self._layers)  # type: ignore[list-item]
        self._curl: list[torch.Tensor | None] = [None] * len(self._layers)  # G_l ⊙ σ''(A_l)
        grads = [None] * len(self._layers)
        g = self._g_out
        for i in range(last, -1, -1):
            delta = g if self._d1[i] is None else g * self._d1[i]
            self._deltas[i] = delta
            self._curl[i] = None if self._d2[i] is None else g * self._d2[i]
            grads[i] = (delta.T @ self._inputs[i], delta.sum(dim=0))
            g = delta @ self._layers[i][0]
        self.gradient = torch.cat([t.reshape(-1) for pair in grads for t in pair]).numpy()

    def _split(self, v: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer, a block of directions' (B, out, in) weight and (B, out) bias parts."""
        parts, offset, b = [], 0, len(v)
        for wl, _ in self._layers:
            o, i = wl.shape
            parts.append(
                (v[:, offset : offset + o * i].view(b, o, i), v[:, offset + o * i : offset + o * i + o])
            )
            offset += o * i + o
        return parts

    def block_products(self, v: torch.Tensor) -> torch.Tensor:
        """H V for directions V (B, D) float64: (B, D)."""
        v = v.to(torch.float64).contiguous()
        b = len(v)
        self.products += b
        parts = self._split(v)
        s = len(self._inputs[0])
        # forward tangents Ȧ_l = Ḣ_{l-1} W_lᵀ + H_{l-1} V_lᵀ + v_l and Ḣ_l = σ'(A_l) ⊙ Ȧ_l, as (S, B, n)
        h_dot = None  # Ḣ_0 = 0: the inputs do not depend on w
        h_dots, a_dots = [], []
        for i, ((wl, _), (vw, vb)) in enumerate(zip(self._layers, parts)):
            o, n_in = wl.shape
            a_dot = (self._inputs[i] @ vw.reshape(b * o, n_in).T).view(s, b, o)
            a_dot += vb
            if h_dot is not None:
                a_dot += (h_dot.reshape(s * b, n_in) @ wl.T).view(s, b, o)
            h_dots.append(h_dot)
            a_dots.append(a_dot)
            h_dot = a_dot if self._d1[i] is None else a_dot * self._d1[i][:, None, :]
        # backward tangents: Ġ_L = L'' ⊙ Ḣ_L; Δ̇_l = Ġ_l ⊙ σ' + G_l ⊙ σ'' ⊙ Ȧ_l; Ġ_{l-1} = Δ̇_l W_l + Δ_l V_l
        g_dot = self._c_out[:, None, :] * h_dot  # (S, B, 1)
        out = [None] * len(self._layers)
        for i in range(len(self._layers) - 1, -1, -1):
            wl, _ = self._layers[i]
            vw, _ = parts[i]
            o, n_in = wl.shape
            delta = self._deltas[i]
            if self._d1[i] is None:
                d_dot = g_dot
            else:
                d_dot = g_dot * self._d1[i][:, None, :] + self._curl[i][:, None, :] * a_dots[i]
            # (dW_l)˙ = Δ̇_lᵀ H_{l-1} + Δ_lᵀ Ḣ_{l-1}; (db_l)˙ = Σ_t Δ̇_l
            w_dot = (self._inputs[i].T @ d_dot.reshape(s, b * o)).view(n_in, b, o).permute(1, 2, 0)
            if h_dots[i] is not None:
                w_dot = w_dot + (delta.T @ h_dots[i].reshape(s, b * n_in)).view(o, b, n_in).permute(1, 0, 2)
            out[i] = (w_dot.reshape(b, -1), d_dot.sum(dim=0))  # reshape copies: (B, out·in) rows
            if i:
                g_dot = (d_dot.reshape(s * b, o) @ self._transposed[i].T).view(s, b, n_in)
                g_dot += (delta @ vw.permute(1, 0, 2).reshape(o, b * n_in)).view(s, b, n_in)
        return torch.cat([t for pair in out for t in pair], dim=1)

    def trace(self) -> float:
        """tr(H), exactly. A weight W_l[a, b] reaches sample t's loss only through the pre-activation
        A_l[a] = Σ_b W_l[a, b] H_{l-1}[b] + b_l[a], linearly, so ∂²L/∂W_l[a, b]² = Σ_t H_{l-1,t}[b]²
        M_{l,t}[a, a] with M_l = ∇²_{A_l} ℓ_t (the 1/S inside), and tr H = Σ_l Σ_t Σ_a M_{l,t}[a, a]
        (‖H_{l-1,t}‖² + 1). M goes down the layers as M_{l-1} = diag(σ') W_lᵀ M_l W_l diag(σ') +
        diag(σ'' ⊙ G_{l-1}), from M_L = ℓ''·(s σ')² + ℓ'·s σ'' at the output. Each M is kept as
        V diag(ω) Vᵀ + diag(c) per sample (the product with W_l adds W_l's rows as factors) until it
        has more factors than units, then dense; samples go in chunks of :data:`TRACE_FLOATS`."""
        last, total = len(self._layers) - 1, 0.0
        widest = max(w.shape[1] for w, _ in self._layers)
        chunk = max(1, TRACE_FLOATS // (widest * widest))
        for start in range(0, len(self._inputs[0]), chunk):
            rows = slice(start, start + chunk)
            c = self._c_out[rows]  # the diagonal part of M at the output's pre-activation
            if self._d1[last] is not None:
                c = c * self._d1[last][rows] ** 2 + self._curl[last][rows]
            factors = weights = dense = None
            for i in range(last, -1, -1):
                diagonal = c
                if factors is not None:
                    diagonal = diagonal + (factors.square() * weights[:, None, :]).sum(dim=2)
                if dense is not None:
                    diagonal = diagonal + dense.diagonal(dim1=1, dim2=2)
                lift = self._inputs[i][rows].square().sum(dim=1) + 1.0  # ‖H_{l-1}‖² + 1 (the bias)
                total += float((diagonal.sum(dim=1) * lift).sum())
                if not i:
                    break
                wl, d1 = self._layers[i][0], self._d1[i - 1][rows]
                if dense is not None:
                    dense = d1[:, :, None] * (wl.T @ (dense + torch.diag_embed(c)) @ wl) * d1[:, None, :]
                else:
                    parts = [wl.T.expand(len(c), -1, -1)]  # Wᵀ diag(c) W: W's rows, weighted by c
                    if factors is not None:
                        parts.append(wl.T @ factors)
                    factors = d1[:, :, None] * torch.cat(parts, dim=2)
                    weights = c if weights is None else torch.cat([c, weights], dim=1)
                    if factors.shape[2] >= factors.shape[1] and i > 1:  # as many factors as units
                        dense, factors, weights = (
                            (factors * weights[:, None, :]) @ factors.transpose(1, 2),
                            None,
                            None,
                        )
                c = self._curl[i - 1][rows]
        return total
