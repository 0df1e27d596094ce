"""Curvature of the analyzer's losses at a recorded checkpoint: the Hessian's extreme eigenvalues
(Lanczos), its trace (Hutchinson) and the plane of its top two eigenvectors, all in float64.

* Hessian-vector products, for a block of directions at once: written out layer by layer for the
  critic's residual losses on a recorded MLP (:mod:`analysis.mlp_hessian`, Pearlmutter's
  R-operator), and by double backward for everything else (users' programs, the actor's losses):
  the gradient graph g(w) = ∇f(w) is built once at w0 (``create_graph=True``) and each product
  H v = ∇_w (g(w) · v) is one backward pass through it.
* Eigenvalues: both ends from one block Krylov space (:func:`lanczos_ends`: block Lanczos with full
  reorthogonalisation, never restarted), the k largest algebraic eigenvalues and λ_min. Power
  iteration would converge to the largest-*magnitude* eigenvalue, which can be a negative one;
  Lanczos gives both ends. Where the basis would grow too large, ARPACK's implicitly restarted
  Lanczos (``scipy.sparse.linalg.eigsh``, :func:`extreme_eigenpairs`) takes over.
* Trace: exact for the critic's residual losses on a recorded MLP (:meth:`MLPResidualHessian.trace`,
  the diagonal of the Hessian carried down the layers; standard error 0), else Hutchinson's
  estimator, the mean of zᵀ H z over Rademacher probes z (each entry ±1), with its standard error
  std(zᵀ H z) / √n. Exact for a diagonal H, since then zᵀ H z = Σ H_ii z_i².
* :func:`hessian_spectrum`: all of that for the paper's losses as :mod:`analysis.losses` defines
  them and the landscapes show them (the same functions, evaluated in float64 with autograd):
  the critic match loss mean_t (J(x_t, u_t; w) − y_t)² on the recorded samples, and the actor loss
  mean_x Ĵ(x, π_w(x)) under a frozen critic checkpoint (negated for a recorded return).
* :func:`hessian_plane`: the plane through the checkpoint spanned by the top two eigenvectors, as a
  :class:`analysis.planes.Plane` of kind ``"hessian"`` that the landscapes can be evaluated on.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh

from analysis.errors import AnalysisError
from analysis.executor import INLINE, Executor
from analysis.grids import DEFAULT_PROBES, DEFAULT_SAMPLES, LossData, actor_weight_loss, critic_weight_loss
from analysis.losses import WeightLoss
from analysis.mlp_hessian import MLPResidualHessian, supports
from analysis.planes import Plane, _project
from analysis.recorded import Checkpoints, TrainRows, checkpoints, objective, spread, train_steps
from telemetry import Recording
from telemetry.errors import first_line

#: The networks whose Hessian :func:`hessian_spectrum` computes.
NETWORKS = ("critic", "actor")
#: Rademacher probes of Hutchinson's trace estimate by default.
DEFAULT_TRACE_PROBES = 64
#: ARPACK's stopping tolerance: a Ritz pair is accepted when its residual ‖H v − θ v‖ is at most
#: this times |θ| (see :func:`extreme_eigenpairs` for why λ_min is computed on a shifted operator).
LANCZOS_TOL = 1e-10
#: Up to this dimension H is built column by column (D products) and diagonalised densely: exact,
#: and ARPACK needs a Krylov space wider than k anyway.
DENSE_DIM = 32
#: Directions per block of the block Lanczos (:func:`lanczos_ends`) and of Hutchinson's probes: a
#: small block keeps its activations inside a core's cache.
LANCZOS_BLOCK = 2
#: The most vectors, and bytes, a Lanczos basis may hold before falling back to ARPACK.
LANCZOS_BASIS = 1024
LANCZOS_BYTES = 256 * 2**20


class HessianOperator(LinearOperator):
    """H = ∇²f(w0) of a scalar torch function ``f`` of one flat weight vector (D,), as a symmetric
    float64 ``LinearOperator``. ``f`` is called once, on w0 in float64 with autograd recording; each
    product is one backward pass through the retained gradient graph. Attributes: ``value`` f(w0),
    ``gradient`` ∇f(w0) (D,), ``products`` (Hessian-vector products computed so far)."""

    def __init__(self, f: Callable[[torch.Tensor], torch.Tensor], w0: np.ndarray | torch.Tensor) -> None:
        w = torch.as_tensor(w0).detach().to(dtype=torch.float64, device="cpu").reshape(-1).clone()
        w.requires_grad_(True)
        with torch.enable_grad():
            value = f(w)
            if not isinstance(value, torch.Tensor) or value.numel() != 1:
                raise AnalysisError("the loss must return one number (a scalar tensor)")
            if not value.requires_grad:
                raise AnalysisError("the loss does not depend differentiably on the weights")
            try:
                (grad,) = torch.autograd.grad(value.reshape(()), w, create_graph=True)
            except RuntimeError as exc:
                raise _not_differentiable(exc) from None
        super().__init__(np.float64, (w.numel(), w.numel()))
        self.value = float(value.detach())
        self.gradient = grad.detach().numpy().copy()
        if not (np.isfinite(self.value) and np.isfinite(self.gradient).all()):
            raise AnalysisError(f"the loss or its gradient is not finite at this point (loss {self.value:g})")
        self.products = 0
        self._w, self._grad = w, grad

    def _matvec(self, v: np.ndarray) -> np.ndarray:
        self.products += 1
        if not self._grad.requires_grad:  # f is at most linear in w: H = 0
            return np.zeros(self.shape[0])
        v = torch.as_tensor(np.ascontiguousarray(v, dtype=np.float64).reshape(-1))
        try:
            (hv,) = torch.autograd.grad(
                self._grad, self._w, v, retain_graph=True, allow_unused=True, materialize_grads=True
            )
        except RuntimeError as exc:
            raise _not_differentiable(exc) from None
        return hv.numpy().copy()

    def _rmatvec(self, v: np.ndarray) -> np.ndarray:
        return self._matvec(v)  # H is symmetric

    def block_products(self, v: torch.Tensor) -> torch.Tensor:
        """H V for directions V (B, D) float64, one backward pass each (batching the double backward
        does not make a direction cheaper on the CPU: docs/benchmarks.md)."""
        return torch.stack([torch.from_numpy(self._matvec(row.numpy())) for row in v.to(torch.float64)])


@contextlib.contextmanager
def naming(path) -> Iterator[None]:
    """An :class:`AnalysisError` of the block with the recording's ``path`` in front, where it does
    not name it yet."""
    try:
        yield
    except AnalysisError as exc:
        if str(path) in str(exc):
            raise
        raise AnalysisError(f"{path}: {exc}") from None


def _not_differentiable(exc: RuntimeError) -> AnalysisError:
    """A network whose operations torch cannot differentiate twice (e.g. a recorded program's
    ``hardsigmoid``): no Hessian, in one line."""
    return AnalysisError(
        f"the loss cannot be differentiated twice, so it has no Hessian here ({first_line(exc)})"
    )


class BlockOperator(LinearOperator):
    """An operator with ``block_products`` (:class:`analysis.mlp_hessian.MLPResidualHessian`) as a
    scipy ``LinearOperator`` (ARPACK's fallback, :func:`hutchinson_trace`)."""

    def __init__(self, op) -> None:
        super().__init__(np.float64, op.shape)
        self.op, self.value, self.gradient = op, op.value, op.gradient

    @property
    def products(self) -> int:
        return self.op.products

    def block_products(self, v: torch.Tensor) -> torch.Tensor:
        return self.op.block_products(v)

    def exact_trace(self) -> float:
        return self.op.trace()

    def _matvec(self, v: np.ndarray) -> np.ndarray:
        return self.op.block_products(torch.as_tensor(np.asarray(v, dtype=np.float64).reshape(1, -1)))[
            0
        ].numpy()

    def _matmat(self, v: np.ndarray) -> np.ndarray:
        return (
            self.op.block_products(torch.as_tensor(np.ascontiguousarray(np.asarray(v, dtype=np.float64).T)))
            .numpy()
            .T
        )

    def _rmatvec(self, v: np.ndarray) -> np.ndarray:
        return self._matvec(v)


def hessian_operator(
    f: Callable[[torch.Tensor], torch.Tensor], w0: np.ndarray | torch.Tensor
) -> LinearOperator:
    """H = ∇²f(w0) as an operator with ``block_products``: written out layer by layer
    (:mod:`analysis.mlp_hessian`) where ``f`` is a critic residual loss of a recorded MLP, by double
    backward (:class:`HessianOperator`) for everything else."""
    residual = getattr(getattr(f, "loss", None), "residual", None)
    if residual is None or not supports(residual.spec, residual.training_loss):
        return HessianOperator(f, w0)
    op = BlockOperator(
        MLPResidualHessian(residual.spec, residual.inputs, residual.targets, residual.training_loss, w0)
    )
    if not (np.isfinite(op.value) and np.isfinite(op.gradient).all()):
        raise AnalysisError(f"the loss or its gradient is not finite at this point (loss {op.value:g})")
    return op


def _sign_fixed(vectors: np.ndarray) -> np.ndarray:
    """Rows with their largest-|.| entry positive (scikit-learn's svd_flip convention), so that
    eigenvectors come out the same from run to run."""
    vectors = np.array(vectors, dtype=np.float64, ndmin=2)
    signs = np.sign(vectors[np.arange(len(vectors)), np.argmax(np.abs(vectors), axis=1)])
    return vectors * np.where(signs == 0, 1.0, signs)[:, None]


def extreme_eigenpairs(
    op: LinearOperator,
    k: int,
    which: str = "LA",
    *,
    tol: float = LANCZOS_TOL,
    seed: int = 0,
    top: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The k largest (``which="LA"``, returned descending) or smallest (``"SA"``, ascending)
    algebraic eigenvalues of the symmetric ``op`` and their unit eigenvectors as rows (k, D), by
    Lanczos (ARPACK, start vector drawn from ``seed``); densely (D products) up to :data:`DENSE_DIM`.

    ARPACK accepts a Ritz value θ when its residual is below ``tol``·|θ|, so an eigenvalue near 0
    (the common λ_min of a loss Hessian, with its nearly flat bottom) would need a residual far
    below the spectrum's scale: several times the products, or no convergence. "SA" therefore runs
    on H − σ I with σ = ``top``, the largest algebraic eigenvalue (computed first if not given):
    its spectrum is ≤ 0 and the wanted end λ_min − σ is as large as the spectrum is wide. Krylov
    spaces are shift-invariant, so only the stopping test changes: λ_min comes out to about
    ``tol`` times the spectrum's width."""
    dim = op.shape[0]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= dim:
        raise AnalysisError(f"k must be an integer from 1 to the {dim} weights, got {k!r}")
    if which not in ("LA", "SA"):
        raise AnalysisError(f"which must be 'LA' or 'SA', got {which!r}")
    if dim <= DENSE_DIM or k >= dim - 1:
        h = op @ np.eye(dim)
        values, vectors = np.linalg.eigh(0.5 * (h + h.T))
        order = np.argsort(values)[::-1][:k] if which == "LA" else np.argsort(values)[:k]
        return values[order], _sign_fixed(vectors[:, order].T)
    shift = 0.0
    if which == "SA":
        shift = float(extreme_eigenpairs(op, 1, "LA", tol=tol, seed=seed)[0][0]) if top is None else top
        op = LinearOperator(op.shape, matvec=lambda v, a=op: a @ v - shift * v, dtype=np.float64)
    try:
        values, vectors = eigsh(
            op, k=k, which=which, tol=tol, v0=np.random.default_rng(seed).standard_normal(dim)
        )
    except ArpackNoConvergence as exc:
        raise AnalysisError(
            f"Lanczos ({which}, k={k}) did not converge to tol={tol:g} "
            f"({len(exc.eigenvalues)} of {k} eigenvalues); try a larger tol"
        ) from None
    values = values + shift
    order = np.argsort(values)[::-1] if which == "LA" else np.argsort(values)
    return values[order], _sign_fixed(vectors[:, order].T)


def _orthonormal_block(
    w: torch.Tensor, basis: torch.Tensor, scale: float, rng: np.random.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows Q (b, D) orthonormal to ``basis`` and each other, and R (b, b) with Wᵀ ≈ Qᵀ R, from the
    block W (b, D) already orthogonalised against ``basis``. Directions of W below 1e-12 ``scale``
    (the Krylov space is invariant there: a breakdown) are replaced by random ones with a zero row
    of R, so the iteration goes on in a fresh part of the space."""
    q, r = torch.linalg.qr(w.T)
    if bool((r.diagonal().abs() > 1e-12 * scale).all()):
        return q.T, r
    u, sigma, vh = torch.linalg.svd(w.T, full_matrices=False)
    kept = sigma > 1e-12 * scale
    rows, coupling = [u[:, kept].T], [sigma[kept, None] * vh[kept]]
    for _ in range(int((~kept).sum())):
        z = torch.from_numpy(rng.standard_normal(w.shape[1]))
        for _ in range(2):
            for block in (basis, *rows):
                z -= block.T @ (block @ z)
        rows.append((z / torch.linalg.vector_norm(z))[None])
        coupling.append(torch.zeros(1, len(w), dtype=w.dtype))
    return torch.cat(rows), torch.cat(coupling)


def lanczos_ends(
    op, k: int, *, tol: float = LANCZOS_TOL, seed: int = 0, block: int = LANCZOS_BLOCK, lowest: bool = True
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray] | None:
    """The k largest algebraic eigenpairs (descending, vectors as rows) and the smallest one of the
    symmetric ``op`` (with ``block_products``), from one block Krylov space: block Lanczos with
    full reorthogonalisation (classical Gram–Schmidt twice), ``block`` products at a time, the
    start block drawn from ``seed``. Never restarted, so both ends come from the same products (two
    implicitly restarted ARPACK runs repeat work), and in torch throughout (numpy's BLAS threads,
    spinning after a call, would slow torch's next product).

    A Ritz pair (θ, y) is accepted by ARPACK's test: ‖H y − θ y‖ ≤ ``tol``·|θ| for the top k, and
    ≤ ``tol``·(θ_max − θ_min) for λ_min (as :func:`extreme_eigenpairs` shifts it). None where the
    basis would pass :data:`LANCZOS_BASIS` vectors or :data:`LANCZOS_BYTES` unconverged (the caller
    falls back to ARPACK, whose restarts keep memory small). ``lowest=False``: the top k only (λ_min
    and its vector are then those of the space at that point, unconverged)."""
    dim = op.shape[0]
    # whole blocks, and room beyond the basis for a breakdown's fresh directions
    cap = min(dim - block, LANCZOS_BASIS, max(LANCZOS_BYTES // (8 * dim), k + 2 * block))
    cap -= cap % block
    if cap <= k:
        return None
    rng = np.random.default_rng(seed)
    q0, _ = torch.linalg.qr(torch.from_numpy(rng.standard_normal((dim, block))))
    basis = torch.empty(cap + block, dim, dtype=torch.float64)
    basis[:block] = q0.T
    t = torch.zeros(cap + block, cap + block, dtype=torch.float64)
    m, check = 0, k + 1
    b = block
    while True:
        w = op.block_products(basis[m : m + b])
        scale = float(torch.linalg.vector_norm(w, dim=1).max())
        known = basis[: m + b]
        for _ in range(2):  # a second pass only where the first lost digits ("twice is enough")
            before = torch.linalg.vector_norm(w, dim=1)
            c = known @ w.T
            w -= c.T @ known
            t[: m + b, m : m + b] += c
            if bool((torch.linalg.vector_norm(w, dim=1) > 0.5 * before).all()):
                break
        m += b
        rows, coupling = _orthonormal_block(w, known, max(scale, 1e-300), rng)
        basis[m : m + b], t[m : m + b, m - b : m] = rows, coupling
        if m < check and m < cap:
            continue
        check = max(m + 4 * block, int(1.08 * m))  # an eigh of the projection per few blocks
        theta, s = torch.linalg.eigh(0.5 * (t[:m, :m] + t[:m, :m].T))
        residual = torch.linalg.vector_norm(coupling @ s[m - b : m], dim=0)
        top, low = torch.arange(m - 1, m - 1 - min(k, m), -1), 0
        width = float(theta[-1] - theta[0])
        done = len(top) == k and bool((residual[top] <= tol * theta[top].abs()).all())
        if done and (not lowest or float(residual[low]) <= tol * width):
            vectors = (s[:, top].T @ basis[:m]).numpy()
            low_vector = (s[:, low] @ basis[:m]).numpy()
            return (
                theta[top].numpy().copy(),
                _sign_fixed(vectors),
                float(theta[low]),
                _sign_fixed(low_vector)[0],
            )
        if m >= cap:
            return None


def hutchinson_trace(
    op: LinearOperator, probes: int = DEFAULT_TRACE_PROBES, seed: int = 0
) -> tuple[float, float]:
    """Hutchinson's estimate of tr(H): the mean of zᵀ H z over ``probes`` (≥ 2) Rademacher vectors z
    drawn from ``seed``, and its standard error (sample standard deviation / √probes)."""
    if isinstance(probes, bool) or not isinstance(probes, (int, np.integer)) or probes < 2:
        raise AnalysisError(f"the trace needs at least 2 probes (for its standard error), got {probes!r}")
    rng = np.random.default_rng(seed)
    z = np.stack([rng.integers(0, 2, size=op.shape[0]).astype(np.float64) * 2.0 - 1.0 for _ in range(probes)])
    if hasattr(op, "block_products"):
        blocks = [torch.from_numpy(z[i : i + LANCZOS_BLOCK]) for i in range(0, probes, LANCZOS_BLOCK)]
        hz = torch.cat([op.block_products(b) for b in blocks]).numpy()
    else:
        hz = np.stack([op @ row for row in z])
    quads = np.einsum("ij,ij->i", z, hz)
    return float(quads.mean()), float(quads.std(ddof=1) / np.sqrt(probes))


@dataclass
class Curvature:
    """The Hessian of a loss at one point: see :func:`curvature`."""

    value: float  # f(w0)
    eigenvalues: np.ndarray  # (k,) the k largest algebraic eigenvalues, descending
    eigenvectors: np.ndarray  # (k, D) their unit eigenvectors, float64
    lambda_min: float  # the smallest algebraic eigenvalue
    min_eigenvector: np.ndarray  # (D,) its unit eigenvector
    trace: float  # exact, or Hutchinson's estimate (NaN without probes)
    trace_stderr: float  # its standard error (0 where exact, NaN without probes)
    products: int  # Hessian-vector products it took


def curvature(
    f: Callable[[torch.Tensor], torch.Tensor],
    w0: np.ndarray | torch.Tensor,
    k: int = 5,
    *,
    trace_probes: int = DEFAULT_TRACE_PROBES,
    seed: int = 0,
    tol: float = LANCZOS_TOL,
) -> Curvature:
    """The top-``k`` eigenpairs of H = ∇²f(w0), its smallest eigenvalue λ_min (both from
    :func:`lanczos_ends`) and its trace (exact for a critic residual loss on a recorded MLP, else
    Hutchinson over ``trace_probes`` Rademacher probes; 0 skips it), from Hessian-vector products of
    ``f`` (a scalar torch function of the flat weights (D,), :func:`hessian_operator`) in float64 at
    ``w0``. ``seed`` draws the Lanczos start vectors and the probes."""
    op = hessian_operator(f, w0)
    dim = op.shape[0]
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 1 <= k <= dim:
        raise AnalysisError(f"k must be an integer from 1 to the {dim} weights, got {k!r}")
    ends = None if dim <= DENSE_DIM or k >= dim - 1 else lanczos_ends(op, k, tol=tol, seed=seed)
    if ends is None:  # dense, or ARPACK where the Lanczos basis would grow too large
        values, vectors = extreme_eigenpairs(op, k, "LA", tol=tol, seed=seed)
        low, low_vectors = extreme_eigenpairs(op, 1, "SA", tol=tol, seed=seed, top=float(values[0]))
        ends = values, vectors, float(low[0]), low_vectors[0]
    values, vectors, low, low_vector = ends
    if not trace_probes:
        trace, stderr = np.nan, np.nan
    elif hasattr(op, "exact_trace"):
        trace, stderr = op.exact_trace(), 0.0
    else:
        trace, stderr = hutchinson_trace(op, trace_probes, seed)
    return Curvature(op.value, values, vectors, low, low_vector, trace, stderr, op.products)


# --- the analyzer's losses at a recorded checkpoint ------------------------------------------------


@dataclass
class HessianSpectrum:
    """The Hessian of one of the paper's losses at one recorded checkpoint (float64)."""

    network: str  # "critic" or "actor"
    stream: str  # the vector stream whose checkpoint it is ("critic", "critic2", "actor", ...)
    step: int  # the recorded step of that checkpoint
    eigenvalues: np.ndarray  # (k,) the k largest algebraic eigenvalues, descending
    eigenvectors: np.ndarray  # (k, D) their unit eigenvectors
    lambda_max: float  # eigenvalues[0]
    lambda_min: float  # the smallest algebraic eigenvalue
    min_eigenvector: np.ndarray  # (D,) its unit eigenvector (the most negative curvature if λ_min < 0)
    trace: float  # tr(H): exact, or Hutchinson's estimate (NaN for trace_probes=0)
    trace_stderr: float  # its standard error (0 where exact, NaN for trace_probes=0)
    ratio: float | None  # lambda_min / lambda_max (Li et al.'s non-convexity measure); None if λ_max = 0
    sample_steps: np.ndarray  # recorded steps of the samples (critic) or probe states (actor)
    loss: float  # the loss at the checkpoint
    description: str  # the loss, in words
    critic_step: int | None = None  # actor: the step of the frozen critic checkpoint


def _checkpoint_index(ckpt: Checkpoints, step: int | None, path) -> int:
    """The checkpoint used for ``step``: the final one for None, else the latest recorded at or
    before ``step`` (the last one recorded at that step if several)."""
    if step is None:
        return len(ckpt.steps) - 1
    earlier = np.flatnonzero(ckpt.steps <= step)
    if not len(earlier):
        raise AnalysisError(
            f"{path}: no {ckpt.network!r} checkpoint at or before step {step} "
            f"(the first is at step {int(ckpt.steps.min())})"
        )
    latest = ckpt.steps[earlier].max()
    return int(earlier[ckpt.steps[earlier] == latest][-1])


def _rows(train: TrainRows, n: int, sample_rows) -> np.ndarray:
    """``spread(N, n)`` of the N recorded steps (as the landscapes choose them), or ``sample_rows``."""
    total = len(train)
    if sample_rows is None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise AnalysisError(f"the number of samples must be a positive integer, got {n!r}")
        return spread(total, n)
    rows = np.asarray(sample_rows)
    if rows.ndim != 1 or not len(rows) or not np.issubdtype(rows.dtype, np.integer):
        raise AnalysisError("sample_rows must be a non-empty list of row indices of the train stream")
    if rows.min() < 0 or rows.max() >= total:
        raise AnalysisError(f"sample_rows must index the {total} recorded training steps (0..{total - 1})")
    return rows.astype(np.int64)


def _float64(recording: Recording, ckpt: Checkpoints, train: TrainRows, rows: np.ndarray) -> LossData:
    """The paper's loss data at ``rows``, in float64 on the CPU (where the Hessian-vector products run)."""
    return LossData(recording, ckpt, train, rows, torch.device("cpu"), "paper", None, torch.float64)


@dataclass(frozen=True)
class OneRow:
    """A batched :class:`analysis.losses.WeightLoss` as the scalar function of one flat weight vector
    (D,) that :func:`curvature` differentiates; picklable (a Hessian handed to an executor)."""

    loss: WeightLoss

    def __call__(self, w: torch.Tensor) -> torch.Tensor:
        return self.loss(w[None])[0]


@dataclass
class _Point:
    """One network's loss at one recorded checkpoint, ready to differentiate."""

    ckpt: Checkpoints
    index: int
    loss: WeightLoss
    sample_steps: np.ndarray
    description: str
    critic_step: int | None

    @property
    def f(self) -> OneRow:
        return OneRow(self.loss)


def _point(
    recording: Recording,
    network: str,
    step: int | None,
    *,
    samples: int,
    probes: int,
    critic: str,
    critic_output: int,
    sample_rows,
) -> _Point:
    if network not in NETWORKS:
        raise AnalysisError(
            f"network must be 'critic' or 'actor', got {network!r} "
            "(another recorded critic: network='critic', critic=its stream, e.g. 'critic2')"
        )
    train = train_steps(recording)
    if network == "critic":
        ckpt = checkpoints(recording, critic, critic_output)
        index = _checkpoint_index(ckpt, step, recording.path)
        rows = _rows(train, samples, sample_rows)
        loss = critic_weight_loss(_float64(recording, ckpt, train, rows))
        what = (
            f"the paper's critic match loss, mean (J(x, u; w) − y)² over {len(rows)} recorded "
            f"(state, action, TD target) samples, at the {critic!r} checkpoint of step {ckpt.steps[index]}"
        )
        return _Point(ckpt, index, loss, train.at("step", rows), what, None)
    ckpt = checkpoints(recording, "actor")
    index = _checkpoint_index(ckpt, step, recording.path)
    judge = checkpoints(recording, critic, critic_output)
    # the critic as it was when the actor had these weights; the final one for the final actor, as
    # the actor landscape freezes it
    j = _checkpoint_index(judge, None if step is None else int(ckpt.steps[index]), recording.path)
    rows = _rows(train, probes, sample_rows)
    sense = objective(recording)
    loss = actor_weight_loss(_float64(recording, ckpt, train, rows), judge, j)
    value = "mean Ĵ(x, π_w(x))" if sense == "cost" else "−mean Q(x, π_w(x)) (a return, negated)"
    what = (
        f"the paper's actor loss, {value} over {len(rows)} recorded probe states, the {critic!r} "
        f"checkpoint of step {judge.steps[j]} frozen, at the actor checkpoint of step {ckpt.steps[index]}"
    )
    return _Point(ckpt, index, loss, train.at("step", rows), what, int(judge.steps[j]))


def hessian_spectrum(
    recording: Recording,
    network: str = "critic",
    step: int | None = None,
    k: int = 5,
    *,
    samples: int = DEFAULT_SAMPLES,
    probes: int = DEFAULT_PROBES,
    critic: str = "critic",
    critic_output: int = 0,
    sample_rows=None,
    trace_probes: int = DEFAULT_TRACE_PROBES,
    seed: int = 0,
    tol: float = LANCZOS_TOL,
    executor: Executor | None = None,
) -> HessianSpectrum:
    """The Hessian (float64, by Hessian-vector products) of the paper's loss of ``network`` at one
    recorded checkpoint: its ``k`` largest eigenvalues and eigenvectors, λ_min, and its trace.

    * ``step``: None for the final checkpoint, else the latest checkpoint recorded at or before that
      step (an :class:`AnalysisError` if there is none); ``HessianSpectrum.step`` says which.
    * ``network="critic"``: the critic match loss mean_t (J(x_t, u_t; w) − y_t)² (as
      :func:`analysis.losses.critic_match_loss`) of the recorded critic ``critic`` (output
      ``critic_output`` of a multi-output one), over the recorded (state, action, TD target) of the
      ``train`` rows ``spread(N, samples)`` (those of :func:`analysis.critic_landscape`).
    * ``network="actor"``: the actor loss mean_x Ĵ(x, π_w(x)) (as :func:`analysis.losses.actor_loss`;
      −mean_x Q(x, π_w(x)) where the recording's objective is "reward") over the states of the rows
      ``spread(N, probes)``, under the ``critic`` checkpoint frozen: the final one for ``step=None``
      (as :func:`analysis.actor_landscape`), else the latest at or before the actor checkpoint's step.
    * ``sample_rows``: indices into the ``train`` stream to use instead of the spread rows (e.g. only
      the steps up to ``step``: the spread rows cover the whole run, as the landscapes' do).

    The weights, samples and frozen critic are converted to float64 and the network evaluated with
    autograd through the same code as the landscapes (:class:`analysis.networks.MLPSpec` or the
    recorded program). ``trace_probes``, ``seed``, ``tol``: as :func:`curvature`. ``executor``: where
    the products and Lanczos run (:mod:`analysis.executor`, e.g. a Ray task; default here), waited for."""
    point = _point(
        recording,
        network,
        step,
        samples=samples,
        probes=probes,
        critic=critic,
        critic_output=critic_output,
        sample_rows=sample_rows,
    )
    weights, run = point.ckpt.weights[point.index], executor or INLINE
    with naming(recording.path):  # the inline executor computes it at once
        pending = run.submit(curvature, point.f, weights, k, trace_probes=trace_probes, seed=seed, tol=tol)
        result = pending.result()
    top = float(result.eigenvalues[0])
    return HessianSpectrum(
        network=network,
        stream=point.ckpt.network,
        step=int(point.ckpt.steps[point.index]),
        eigenvalues=result.eigenvalues,
        eigenvectors=result.eigenvectors,
        lambda_max=top,
        lambda_min=result.lambda_min,
        min_eigenvector=result.min_eigenvector,
        trace=result.trace,
        trace_stderr=result.trace_stderr,
        ratio=None if top == 0 else result.lambda_min / top,
        sample_steps=point.sample_steps,
        loss=result.value,
        description=point.description + "; Hessian in float64",
        critic_step=point.critic_step,
    )


def _top_eigenpairs(f, w0: np.ndarray, k: int, tol: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest eigenpairs of the Hessian of ``f`` at ``w0`` (:func:`extreme_eigenpairs`)."""
    op = hessian_operator(f, w0)
    ends = None if op.shape[0] <= DENSE_DIM else lanczos_ends(op, k, tol=tol, seed=seed, lowest=False)
    return extreme_eigenpairs(op, k, "LA", tol=tol, seed=seed) if ends is None else ends[:2]


def hessian_plane(
    recording: Recording,
    network: str = "critic",
    step: int | None = None,
    *,
    samples: int = DEFAULT_SAMPLES,
    probes: int = DEFAULT_PROBES,
    critic: str = "critic",
    critic_output: int = 0,
    sample_rows=None,
    seed: int = 0,
    tol: float = LANCZOS_TOL,
    executor: Executor | None = None,
) -> Plane:
    """The plane through the checkpoint of :func:`hessian_spectrum` (same arguments) spanned by the
    unit eigenvectors of the two largest algebraic eigenvalues of its Hessian (orthonormal), with
    every recorded checkpoint of the network projected onto it: ``coords`` (w_i − w_r) · δ,
    ``residuals`` ‖d − P d‖ / ‖d‖ as for a PCA plane (the checkpoint itself sits at (0, 0)), and
    ``explained_variance_ratio`` the share of the centred trajectory's variance along each direction
    (what it is for a PCA plane; NaN if the network never moved). ``kind`` is ``"hessian"``; pass it
    as ``plane=`` to :func:`analysis.critic_landscape` / :func:`analysis.actor_landscape`.
    ``executor``: where the Lanczos runs, as in :func:`hessian_spectrum`."""
    point = _point(
        recording,
        network,
        step,
        samples=samples,
        probes=probes,
        critic=critic,
        critic_output=critic_output,
        sample_rows=sample_rows,
    )
    origin = point.ckpt.weights[point.index].astype(np.float64)
    with naming(recording.path):
        _, vectors = (executor or INLINE).submit(_top_eigenpairs, point.f, origin, 2, tol, seed).result()
    # orthonormal to round-off already; made exact so that coordinates are plain dot products
    q, r = np.linalg.qr(vectors.T)
    directions = _sign_fixed((q * np.sign(np.diag(r))).T)
    d = point.ckpt.weights.astype(np.float64) - origin
    coords, residuals = _project(d, directions)
    total = float(np.var(d, axis=0, ddof=1).sum()) if len(d) > 1 else 0.0
    ratio = np.var(coords, axis=0, ddof=1) / total if total > 0 else np.full(2, np.nan)
    return Plane(origin, directions, ratio, coords, residuals, kind="hessian")
