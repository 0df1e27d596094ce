"""The batched evaluator of recorded network programs (the format: :mod:`telemetry.programs`).

:meth:`Program.forward` takes weights (G, D) and inputs (S, ...) and returns (G, S, ...): the graph
evaluated as a function of one (weight vector, sample) pair, batched by ``torch.func.vmap`` over
samples (inner) and weight rows (outer), or directly with both as leading dims where every operation
allows it.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from analysis.networks import tanh_
from telemetry import programs as _format
from telemetry.programs import (
    CHECK_TOLERANCE,
    FORMAT,
    MAX_ACTIVATIONS,
    SUPPORTED_OPS,
    VERSION,
    ProgramError,
    _aten,
    _Ref,
    _refs,
    _values,
    export_program,
)

__all__ = [
    "CHECK_TOLERANCE",
    "FORMAT",
    "MAX_ACTIVATIONS",
    "SUPPORTED_OPS",
    "VERSION",
    "Program",
    "ProgramError",
    "export_program",
]


class Program(_format.Program):
    """A validated program (:class:`telemetry.programs.Program`) with the batched evaluator."""

    def _run_direct(self, weights, samples, consts, outputs: list[str]) -> tuple[torch.Tensor, ...]:
        """All (weight row, sample) pairs at once: every value carries two leading dims, (G or 1,
        S or 1), before its traced per-sample shape (with the traced batch dim of 1)."""
        needed = self._needed(tuple(outputs))
        plan = self.__dict__.get("_direct_plan")
        if plan is None:
            uses: dict[str, int] = {}
            for _, _, args, kwargs in self._nodes:
                for r in _refs(args) | _refs(list(kwargs.values())):
                    uses[r] = uses.get(r, 0) + 1
            for o in self._outputs:
                uses[o] = uses.get(o, 0) + 1
            ops = {name: op for name, op in self._ops}
            plan = self.__dict__["_direct_plan"] = (uses, ops)
        uses, ops = plan
        if any(op not in DIRECT_OPS for op in ops.values()):
            raise _NeedVmap("the graph has operations only vmap evaluates")
        g = len(weights)
        env: dict[str, Any] = {k: v.reshape(1, 1, *v.shape) for k, v in consts.items()}
        for node, offset, size, shape in self._params:
            env[node] = weights[:, offset : offset + size].view(g, 1, *shape)
        for (node, _), x in zip(self._inputs, samples):
            env[node] = x.reshape(1, len(x), 1, *x.shape[1:])
        device = weights.device
        for name, fn, args, kwargs in self._nodes:
            if fn is None or name not in needed:
                continue
            op = ops[name]
            a = _values(args, env, device)
            kw = dict(zip(kwargs, _values(list(kwargs.values()), env, device)))
            try:
                env[name] = self._direct_node(op, fn, a, kw, args, ops, uses)
            except (RuntimeError, ValueError, TypeError, ArithmeticError, IndexError) as exc:
                raise self.value_error(name, exc) from None
        result = []
        for o in outputs:
            v = env[o]
            result.append(v.expand(g, len(samples[0]), *v.shape[2:])[:, :, 0])
        return tuple(result)

    @staticmethod
    def _direct_node(op: str, fn, a: list, kw: dict, args: list, ops: dict, uses: dict):
        """One node's value in the direct evaluation: in place on its only argument where that is a
        fresh value used nowhere else."""
        first = args[0] if args else None
        if (
            op in _IN_PLACE
            and not kw
            and len(a) == 1
            and isinstance(first, _Ref)
            and ops.get(first.name) in _FRESH
            and uses.get(first.name) == 1
            and a[0].is_contiguous()
        ):
            return _IN_PLACE[op](a[0])
        return _direct_op(op, fn, a, kw)

    def point_bytes(self, num_samples: int) -> int:
        """Bytes of the float32 intermediate values of one weight row on ``num_samples`` samples
        (what chunking the rows of a grid to a memory budget needs)."""
        return 4 * self.activations * num_samples

    def forward(
        self, weights: torch.Tensor, *inputs: torch.Tensor, output: int | None = None, method: str = "auto"
    ):
        """Outputs of the G networks given by the rows of ``weights`` (G, D) float32 on S samples
        (each input (S, *input_shape), converted to the recorded dtype): (G, S, *output_shape) for
        output ``output``, or with ``output=None`` all of them (a tensor if the module returns
        a tensor, else a tuple). Only the operations that output needs are evaluated. Runs on the
        device of ``weights`` (inputs, buffers and constants are moved there).

        ``method``: "direct" evaluates the graph once with the weight rows and samples as two
        leading dims of every value (linear layers as batched matrix products with the bias fused),
        for graphs made only of the operations it knows (:data:`DIRECT_OPS`); "vmap" evaluates it
        per (weight row, sample) under ``torch.func.vmap`` (any supported graph); "auto" (default)
        is "direct" where it applies, else "vmap". Both give the same values.

        Exact and differentiable evaluation: float64 ``weights`` evaluate the whole graph in float64
        (floating inputs, buffers, constants and float32 dtype arguments converted), and where
        autograd records (grad mode on and the weights or an input requiring grad) the result is
        differentiable, twice too (Hessian-vector products). Both take the "vmap" path (its
        operations are pure; the direct evaluator writes in place and into ``out=`` buffers) and
        refuse ``method="direct"``."""
        if weights.dim() != 2 or weights.shape[1] != self.dim:
            raise ProgramError(f"{self.name}: weights must be (G, {self.dim}), got {tuple(weights.shape)}")
        if weights.dtype not in (torch.float32, torch.float64):
            raise ProgramError(f"{self.name}: weights must be float32 or float64, got {weights.dtype}")
        work = weights.dtype  # float64: the whole graph in float64
        wide = work == torch.float64
        if len(inputs) != self.num_inputs:
            raise ProgramError(f"{self.name}: {self.num_inputs} inputs needed, got {len(inputs)}")
        device = weights.device
        samples = []
        for i, (x, shape, dtype) in enumerate(zip(inputs, self.input_shapes, self.input_dtypes)):
            if x.dim() != len(shape) + 1 or tuple(x.shape[1:]) != shape:
                raise ProgramError(
                    f"{self.name}: input {i} must be (S, {', '.join(map(str, shape))}), got {tuple(x.shape)}"
                )
            samples.append(x.to(device=device, dtype=work if wide and dtype.is_floating_point else dtype))
        if len({len(x) for x in samples}) != 1:
            raise ProgramError(f"{self.name}: the inputs hold different numbers of samples")
        if output is None:
            names = self._outputs
        elif isinstance(output, int) and 0 <= output < self.num_outputs:
            names = [self._outputs[output]]
        else:
            raise ProgramError(f"{self.name}: output {output!r} is not one of 0..{self.num_outputs - 1}")
        consts = self._device_consts.get((device, work))
        if consts is None:
            consts = self._device_consts[device, work] = {
                k: v.to(device, work) if wide and v.is_floating_point() else v.to(device)
                for k, v in self._consts.items()
            }

        if method not in ("auto", "direct", "vmap"):
            raise ProgramError(f"{self.name}: method {method!r} is not 'auto', 'direct' or 'vmap'")
        # float64 and autograd take the vmap path: pure operations whose dtype arguments can be
        # retyped, where the direct evaluator writes in place and into out= (autograd cannot record that)
        pure = wide or (
            torch.is_grad_enabled() and (weights.requires_grad or any(x.requires_grad for x in samples))
        )
        if pure and method == "direct":
            raise ProgramError(f"{self.name}: the direct evaluation is for float32 values without gradients")

        def vmapped() -> tuple[torch.Tensor, ...]:
            nodes = self._nodes_in(work)

            def point(row, *sample):
                return tuple(self._run(row, sample, consts, names, nodes))

            per_sample = torch.func.vmap(point, in_dims=(None,) + (0,) * len(samples))
            batched = torch.func.vmap(per_sample, in_dims=(0,) + (None,) * len(samples))
            return batched(weights, *samples)

        result = None
        if pure:
            result = vmapped()
        else:
            with torch.no_grad():
                if method != "vmap":
                    try:
                        result = self._run_direct(weights, samples, consts, names)
                    except _NeedVmap as exc:
                        if method == "direct":
                            raise ProgramError(f"{self.name}: no direct evaluation: {exc}") from None
                if result is None:
                    result = vmapped()
        if output is not None or self.returns == "tensor":
            return result[0]
        return result


class _NeedVmap(Exception):
    """The direct evaluator does not handle this graph (the vmap one does)."""


#: Element-wise operations: the direct evaluator aligns their tensor arguments' per-sample dims.
_POINTWISE = _aten(
    """add.Tensor add.Scalar sub.Tensor sub.Scalar rsub.Scalar rsub.Tensor mul.Tensor mul.Scalar
    div.Tensor div.Scalar div.Tensor_mode neg.default abs.default reciprocal.default square.default
    sqrt.default rsqrt.default pow.Tensor_Scalar pow.Tensor_Tensor exp.default expm1.default
    log.default log1p.default sign.default maximum.default minimum.default clamp.default
    clamp.Tensor clamp_min.default clamp_max.default where.self gt.Scalar gt.Tensor ge.Scalar
    ge.Tensor lt.Scalar lt.Tensor le.Scalar le.Tensor eq.Scalar eq.Tensor ne.Scalar ne.Tensor
    logical_not.default relu.default tanh.default sigmoid.default softplus.default elu.default
    leaky_relu.default gelu.default silu.default mish.default hardtanh.default relu6.default
    hardswish.default hardsigmoid.default _to_copy.default to.dtype clone.default alias.default
    detach.default lift_fresh_copy.default"""
)
#: Unary activations the direct evaluator applies in place to a fresh, single-use input.
_IN_PLACE = {
    "aten.tanh.default": tanh_,  # numba's tanh32 on float32 CPU tensors, as the MLP path
    "aten.relu.default": torch.Tensor.relu_,
    "aten.sigmoid.default": torch.Tensor.sigmoid_,
}
#: Operations whose result is a new tensor that no other value shares.
_FRESH = frozenset(
    {
        "aten.linear.default",
        "aten.add.Tensor",
        "aten.sub.Tensor",
        "aten.mul.Tensor",
        "aten.div.Tensor",
        "aten.layer_norm.default",
    }
)
#: The operations the direct evaluator knows (others: vmap).
DIRECT_OPS = (
    _POINTWISE
    | _aten(
        """linear.default cat.default view.default reshape.default _unsafe_view.default
    unsqueeze.default squeeze.dim squeeze.dims flatten.using_ints layer_norm.default sum.dim_IntList
    mean.dim softmax.int log_softmax.int select.int slice.Tensor split.Tensor split_with_sizes.default
    chunk.default t.default transpose.int _assert_tensor_metadata.default"""
    )
    | {"getitem"}
)


def _dim(d: int, rank: int) -> int:
    """A per-sample dim of a value of per-sample ``rank`` as a dim of its (G, S, ...) tensor."""
    if not -rank <= d < rank:
        raise _NeedVmap(f"dim {d} of a rank-{rank} value")
    return d % rank + 2


def _pad(x: Any, rank: int) -> Any:
    if not isinstance(x, torch.Tensor) or x.dim() - 2 == rank:
        return x
    return x.reshape(*x.shape[:2], *([1] * (rank - x.dim() + 2)), *x.shape[2:])


def _direct_linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor | None) -> torch.Tensor:
    if (
        w.dim() != 4
        or w.shape[1] != 1
        or x.dim() < 3
        or (b is not None and (b.dim() != 3 or b.shape[1] != 1))
    ):
        raise _NeedVmap("a linear layer whose weights depend on the samples")
    gx, sx, *px = x.shape
    gw, _, out, inner = w.shape
    g = max(gx, gw, 1 if b is None else b.shape[0])
    m = sx * math.prod(px[:-1])
    xm = x.reshape(gx, m, inner).expand(g, m, inner)
    wm = w.reshape(gw, out, inner).expand(g, out, inner)
    bias = None if b is None else b.expand(g, 1, out)
    if out == 1:  # a batched GEMV runs faster as w (1, in) @ xᵀ (in, m) than as x @ wᵀ
        wx = (
            torch.bmm(wm, xm.transpose(1, 2)) if bias is None else torch.baddbmm(bias, wm, xm.transpose(1, 2))
        )
        return wx.reshape(g, sx, *px[:-1], 1)
    if g > 1 and m * inner * out >= _LARGE_MATMUL:  # one GEMM per weight row: as fast as a plain loop
        y = torch.empty(g, m, out, dtype=x.dtype, device=x.device)
        for k in range(g):
            if bias is None:
                torch.mm(xm[k], wm[k].T, out=y[k])
            else:
                torch.addmm(bias[k, 0], xm[k], wm[k].T, out=y[k])
        return y.view(g, sx, *px[:-1], out)
    wt = wm.transpose(1, 2)
    y = torch.bmm(xm, wt) if bias is None else torch.baddbmm(bias, xm, wt)
    return y.view(g, sx, *px[:-1], out)


#: Multiply-adds of one weight row's linear layer above which rows are multiplied one at a time (a
#: batched product of such large matrices is slower than separate GEMMs on the CPU).
_LARGE_MATMUL = 2**20


def _direct_op(op: str, fn, args: list, kwargs: dict):
    """One operation on values with two leading (weight row, sample) dims."""
    if op in _POINTWISE:
        tensors = [a for a in [*args, *kwargs.values()] if isinstance(a, torch.Tensor)]
        rank = max(t.dim() - 2 for t in tensors)
        return fn(*[_pad(a, rank) for a in args], **{k: _pad(v, rank) for k, v in kwargs.items()})
    x = args[0]
    rank = x.dim() - 2 if isinstance(x, torch.Tensor) else 0
    rest = args[1:]
    if op == "aten.linear.default":
        return _direct_linear(x, args[1], args[2] if len(args) > 2 else kwargs.get("bias"))
    if op == "aten.cat.default":
        dim = args[1] if len(args) > 1 else kwargs.get("dim", 0)
        parts = x
        g = max(p.shape[0] for p in parts)
        s = max(p.shape[1] for p in parts)
        parts = [p.expand(g, s, *p.shape[2:]) for p in parts if p.numel() or p.dim() > 3]
        return torch.cat(parts, dim=_dim(dim, parts[0].dim() - 2))
    if kwargs:
        raise _NeedVmap(f"{op} with keyword arguments")
    if op in ("aten.view.default", "aten.reshape.default", "aten._unsafe_view.default"):
        return x.reshape(*x.shape[:2], *rest[0])
    if op == "aten.unsqueeze.default":
        return x.unsqueeze(_dim(rest[0], rank + 1))
    if op == "aten.squeeze.dim":
        return x.squeeze(_dim(rest[0], rank))
    if op == "aten.squeeze.dims":
        return x.squeeze(tuple(_dim(d, rank) for d in rest[0]))
    if op == "aten.flatten.using_ints":
        start, end = (rest + [0, -1][len(rest) :])[:2]
        return x.flatten(_dim(start, rank), _dim(end, rank)) if rank else x.reshape(*x.shape[:2], 1)
    if op == "aten.layer_norm.default":
        shape, w, b, eps = [*rest, None, None, 1e-5][:4]
        y = torch.nn.functional.layer_norm(x, shape, None, None, eps)
        if w is not None:
            y = y * _pad(w, rank)
        return y + _pad(b, rank) if b is not None else y
    if op in ("aten.sum.dim_IntList", "aten.mean.dim"):
        dims = rest[0] if rest and rest[0] is not None else list(range(rank))
        dims = [dims] if isinstance(dims, int) else dims
        return fn(x, [_dim(d, rank) for d in dims], *rest[1:])
    if op in (
        "aten.softmax.int",
        "aten.log_softmax.int",
        "aten.select.int",
        "aten.slice.Tensor",
        "aten.split.Tensor",
        "aten.split_with_sizes.default",
        "aten.chunk.default",
    ):
        if op in ("aten.split.Tensor", "aten.split_with_sizes.default", "aten.chunk.default"):
            return fn(x, rest[0], _dim(rest[1] if len(rest) > 1 else 0, rank))
        return fn(x, _dim(rest[0] if rest else 0, rank), *rest[1:])
    if op == "aten.transpose.int":
        return x.transpose(_dim(rest[0], rank), _dim(rest[1], rank))
    if op == "aten.t.default":
        return x if rank < 2 else x.transpose(2, 3)
    if op == "getitem":
        return x[rest[0]]
    raise _NeedVmap(f"operation {op}")
