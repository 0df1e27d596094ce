"""analysis.mlp_hessian: the layer-by-layer Hessian-vector products against autograd's double backward
of the same loss written out in plain torch, and the block Lanczos that uses them.

The reference losses here are built with ``torch.nn.functional`` from the flat vector, not with the
analyzer's networks; the reference products and Hessians are autograd's."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import analysis.hessian as hessian
from analysis.hessian import curvature, hessian_operator, lanczos_ends
from analysis.losses import critic_match_loss, critic_training_loss
from analysis.mlp_hessian import MLPResidualHessian, supports
from analysis.networks import MLPSpec

SIZES = [5, 9, 7, 1]


def _spec(output_activation: str, output_scale: float, sizes: list[int] = SIZES) -> MLPSpec:
    scale = np.linspace(0.5, 2.0, sizes[0]).astype(np.float32)
    return MLPSpec(sizes, output_activation, output_scale, scale)


def _plain_residual(spec: MLPSpec, x: torch.Tensor, y: torch.Tensor):
    """r_t(w) = J(x_t; w) − y_t from the flat vector with F.linear: the reference."""

    def residual(w: torch.Tensor) -> torch.Tensor:
        h, offset, sizes = x * torch.as_tensor(spec.input_scale, dtype=torch.float64), 0, spec.sizes
        for n, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
            weight = w[offset : offset + o * i].view(o, i)
            bias = w[offset + o * i : offset + o * i + o]
            offset += o * i + o
            h = F.linear(h, weight, bias)
            if n < len(sizes) - 2 or spec.output_activation == "tanh":
                h = torch.tanh(h)
        return spec.output_scale * h[:, 0] - y

    return residual


def _plain_loss(spec: MLPSpec, x: torch.Tensor, y: torch.Tensor, training_loss: dict | None):
    """mean_t ℓ(r_t(w)) with ℓ = r², ½ r² or torch's Huber."""
    residual = _plain_residual(spec, x, y)

    def f(w: torch.Tensor) -> torch.Tensor:
        r = residual(w)
        if training_loss is None:
            return (r * r).mean()
        if training_loss["kind"] == "half_squared":
            return 0.5 * (r * r).mean()
        return F.huber_loss(r, torch.zeros_like(r), delta=training_loss["kappa"], reduction="mean")

    return f


LOSSES = [None, {"kind": "half_squared"}, {"kind": "huber", "kappa": 0.4}]


@pytest.mark.parametrize("training_loss", LOSSES, ids=["squared", "half_squared", "huber"])
@pytest.mark.parametrize("output", [("identity", 1.0), ("tanh", 2.5)], ids=["identity", "tanh-scaled"])
def test_products_equal_autograds_double_backward(training_loss, output):
    spec = _spec(*output)
    rng = np.random.default_rng(1)
    x = torch.tensor(rng.standard_normal((40, SIZES[0])))
    y = torch.tensor(rng.standard_normal(40))
    w0 = rng.standard_normal(spec.num_params) * 0.7
    op = MLPResidualHessian(spec, x, y, training_loss, w0)
    f = _plain_loss(spec, x, y, training_loss)
    w = torch.tensor(w0, requires_grad=True)
    value = f(w)
    (grad,) = torch.autograd.grad(value, w, create_graph=True)
    assert op.value == pytest.approx(value.item(), rel=1e-13)
    np.testing.assert_allclose(
        op.gradient, grad.detach().numpy(), rtol=0, atol=1e-13 * grad.abs().max().item()
    )
    v = torch.tensor(rng.standard_normal((3, spec.num_params)))
    expected = torch.stack([torch.autograd.grad(grad, w, row, retain_graph=True)[0] for row in v])
    got = op.block_products(v)
    scale = float(expected.abs().max())
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12 * scale)
    assert op.products == 3
    if training_loss and training_loss["kind"] == "huber":  # both of Huber's pieces are exercised
        r = _plain_residual(spec, x, y)(w.detach()).abs()
        assert (r < 0.4).any() and (r > 0.4).any()


def test_the_dense_hessian_column_by_column():
    """All D products of the unit vectors: the full Hessian, against torch.autograd.functional.hessian."""
    spec = _spec("identity", 1.0)
    rng = np.random.default_rng(2)
    x, y = torch.tensor(rng.standard_normal((25, SIZES[0]))), torch.tensor(rng.standard_normal(25))
    w0 = rng.standard_normal(spec.num_params)
    dense = torch.autograd.functional.hessian(_plain_loss(spec, x, y, None), torch.tensor(w0))
    got = MLPResidualHessian(spec, x, y, None, w0).block_products(
        torch.eye(spec.num_params, dtype=torch.float64)
    )
    torch.testing.assert_close(got, dense, rtol=0, atol=1e-12 * float(dense.abs().max()))


@pytest.mark.parametrize("training_loss", LOSSES, ids=["squared", "half_squared", "huber"])
@pytest.mark.parametrize("output", [("identity", 1.0), ("tanh", 2.5)], ids=["identity", "tanh-scaled"])
@pytest.mark.parametrize("sizes", [SIZES, [3, 4, 6, 5, 1], [4, 1]], ids=["low-rank", "dense", "linear"])
def test_the_exact_trace_is_the_dense_hessians(training_loss, output, sizes, monkeypatch):
    """Three nets: M stays low-rank + diagonal (5-9-7-1), turns dense (3-4-6-5-1), one layer (4-1)."""
    spec = _spec(*output, sizes=sizes)
    rng = np.random.default_rng(8)
    x, y = torch.tensor(rng.standard_normal((33, sizes[0]))), torch.tensor(rng.standard_normal(33))
    w0 = rng.standard_normal(spec.num_params) * 0.8
    dense = torch.autograd.functional.hessian(_plain_loss(spec, x, y, training_loss), torch.tensor(w0))
    exact, scale = float(torch.trace(dense)), float(dense.abs().max())
    op = MLPResidualHessian(spec, x, y, training_loss, w0)
    assert op.trace() == pytest.approx(exact, rel=1e-12, abs=1e-12 * scale)
    monkeypatch.setattr("analysis.mlp_hessian.TRACE_FLOATS", max(sizes) ** 2 * 5)  # chunks of 5 samples
    assert op.trace() == pytest.approx(exact, rel=1e-12, abs=1e-12 * scale)


def test_the_analyzers_critic_losses_take_this_path_and_others_do_not():
    spec = _spec("identity", 1.0)
    rng = np.random.default_rng(3)
    x, y = torch.tensor(rng.standard_normal((30, SIZES[0]))), torch.tensor(rng.standard_normal(30))
    w0 = rng.standard_normal(spec.num_params)
    match = hessian.OneRow(critic_match_loss(spec, x, y))
    huber = hessian.OneRow(critic_training_loss(spec, x, y, {"kind": "huber", "kappa": 1.0}))
    assert isinstance(hessian_operator(match, w0), hessian.BlockOperator)
    assert isinstance(hessian_operator(huber, w0), hessian.BlockOperator)
    assert isinstance(hessian_operator(lambda w: (w**4).sum(), w0), hessian.HessianOperator)
    assert not supports(MLPSpec([5, 4, 2], "identity", 1.0, np.ones(5, np.float32)), None)  # two outputs
    assert not supports(spec, {"kind": "log_cosh"})
    # the same numbers as double backward through the analyzer's own forward pass
    for f in (match, huber):
        fast, slow = hessian_operator(f, w0), hessian.HessianOperator(f, w0)
        v = rng.standard_normal(spec.num_params)
        np.testing.assert_allclose(fast @ v, slow @ v, rtol=0, atol=1e-11 * np.abs(slow @ v).max())


def _quadratic_op(eigenvalues: np.ndarray, seed: int = 0) -> tuple[np.ndarray, hessian.HessianOperator]:
    dim = len(eigenvalues)
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((dim, dim)))
    a = (q * eigenvalues) @ q.T
    at = torch.tensor(0.5 * (a + a.T))
    return a, hessian.HessianOperator(lambda w: 0.5 * w @ at @ w, np.zeros(dim))


@pytest.mark.parametrize("block", [1, 2, 3])
def test_block_lanczos_finds_both_ends(block):
    eig = np.concatenate([[-9.0, -4.0], np.linspace(-2.0, 3.0, 190), [5.0, 5.01, 7.0, 11.0]])
    a, op = _quadratic_op(eig, seed=4)
    top, vectors, low, low_vector = lanczos_ends(op, 4, block=block)
    np.testing.assert_allclose(top, [11.0, 7.0, 5.01, 5.0], rtol=1e-10)
    assert low == pytest.approx(-9.0, rel=1e-10)
    for value, vector in [*zip(top, vectors), (low, low_vector)]:
        assert np.linalg.norm(a @ vector - value * vector) <= 1e-8 * 11.0
    if block == 1:  # one Krylov space for both ends, never restarted: fewer products than ARPACK's two
        lanczos = op.products
        op.products = 0
        values, _ = hessian.extreme_eigenpairs(op, 4, "LA")
        hessian.extreme_eigenpairs(op, 1, "SA", top=float(values[0]))
        assert lanczos < op.products


def test_an_invariant_krylov_space_restarts_in_a_fresh_direction():
    """A Hessian of rank 3 in 60 dimensions: the Krylov space is invariant after three products,
    yet the top 5 (three eigenvalues and two zeros) and λ_min come out exactly."""
    eig = np.zeros(60)
    eig[:3] = [4.0, -2.0, 1.5]
    _, op = _quadratic_op(eig, seed=5)
    top, _, low, _ = lanczos_ends(op, 5, block=2)
    np.testing.assert_allclose(top, [4.0, 1.5, 0.0, 0.0, 0.0], rtol=0, atol=1e-12)
    assert low == pytest.approx(-2.0, abs=1e-12)


def test_a_basis_too_large_falls_back_to_arpack(monkeypatch):
    eig = np.concatenate([[-3.0], np.linspace(-1.0, 1.0, 150), [2.0, 2.0001]])
    _, op = _quadratic_op(eig, seed=6)
    assert lanczos_ends(op, 2, block=2) is not None
    monkeypatch.setattr(hessian, "LANCZOS_BASIS", 12)
    assert lanczos_ends(op, 2, block=2) is None  # unconverged at 12 vectors
    a, _ = _quadratic_op(eig, seed=6)
    at = torch.tensor(0.5 * (a + a.T))
    result = curvature(lambda w: 0.5 * w @ at @ w, np.zeros(len(eig)), k=2, trace_probes=0)
    np.testing.assert_allclose(result.eigenvalues, [2.0001, 2.0], rtol=1e-9)
    assert result.lambda_min == pytest.approx(-3.0, rel=1e-9)
