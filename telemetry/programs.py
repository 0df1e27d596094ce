"""A network's computation as plain JSON data: the recording format's network programs.

The analyzers evaluate a user's actor and critic at thousands of weight vectors without the user's
code. :func:`export_program` turns a ``torch.nn.Module`` into a JSON-serialisable dict: the graph
``torch.export`` traces (ATen operations on the module's parameters, buffers and inputs), with every
operation checked against :data:`SUPPORTED_OPS`, buffers and constants stored inline as raw
little-endian bytes, and the parameters bound to slices of one flat float32 vector in
``module.named_parameters()`` order (what ``torch.nn.utils.parameters_to_vector`` gives).

:meth:`Program.from_json` is the only way back, and it never executes code from its input and never
unpickles anything: it checks every key, value and size of the dict, resolves each operation only
through ``getattr(torch.ops.aten, ...)`` for names in :data:`SUPPORTED_OPS`, and dry-runs the graph
on ``meta`` tensors (shapes only) before anything is evaluated. ``torch.export.save``/``load``
(pickle and sympy inside) are not used.

The format (``"format": "rl_landscape.program"``, ``"version": 1``)::

    name          str: what the program is (e.g. "critic"), for messages
    dim           int: length D of the flat float32 weight vector
    tensors       [{name, shape, offset, size}]: each parameter's slice of the vector (row-major)
    placeholders  the graph's inputs, in graph order, each one of
                  {node, kind: "parameter", target: <a tensors name>}
                  {node, kind: "buffer" | "constant", target: <FQN>, dtype, shape, data: <base64>}
                  {node, kind: "input", index, shape: [1, ...], dtype}
    nodes         [{name, op: <a SUPPORTED_OPS name>, args: [...], kwargs: {...}}], in graph order
    outputs       [{"node": name}, ...]: the module's outputs (a tensor, or the items of a tuple)
    returns       "tensor" | "tuple": what the module returns
    activations   int: elements of all intermediate values of one (weight vector, sample)

Arguments are JSON values: ``{"node": name}`` refers to an earlier placeholder or node's value;
ints, floats, bools, strings, null and lists stand for themselves; ``{"float": "inf" | "-inf" |
"nan"}``, ``{"dtype": "float32"}``, ``{"device": "cpu"}`` (replaced by the evaluation device),
``{"layout": "strided"}`` and ``{"memory_format": "contiguous_format"}`` are tagged values.
Buffer ``data`` is base64 of the raw little-endian bytes of a float32, float64, int64 or bool tensor.

The graph is traced at batch size 1 and is evaluated as a function of one (weight vector, sample)
pair, batched by ``torch.func.vmap`` over samples (inner) and weight rows (outer):
:mod:`analysis.programs` evaluates it so, on blocks of weight rows; here :meth:`Program.evaluate`
is the plain reference: one weight row, one sample at a time, node by node.
"""

from __future__ import annotations

import base64
import math
import operator
import re
import warnings
from typing import Any

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from telemetry.errors import first_line

FORMAT = "rl_landscape.program"
VERSION = 1


def _aten(names: str) -> frozenset[str]:
    """``"aten." + name`` for each space-separated overload name."""
    return frozenset("aten." + op for op in names.split())


#: The operations a program may use: ATen overloads by their ``str()`` name (plus ``getitem``, the
#: pick of one result of a multi-output op). Pure tensor functions only: no I/O, no randomness, no
#: in-place updates (``export_program`` functionalises the graph first).
SUPPORTED_OPS: frozenset[str] = _aten(
    # linear algebra
    "linear.default addmm.default mm.default matmul.default bmm.default baddbmm.default "
    "t.default transpose.int permute.default "
    # elementwise arithmetic
    "add.Tensor add.Scalar sub.Tensor sub.Scalar rsub.Scalar rsub.Tensor mul.Tensor mul.Scalar "
    "div.Tensor div.Scalar div.Tensor_mode neg.default abs.default reciprocal.default "
    "square.default sqrt.default rsqrt.default pow.Tensor_Scalar pow.Tensor_Tensor pow.Scalar "
    "exp.default expm1.default log.default log1p.default sign.default "
    "maximum.default minimum.default clamp.default clamp.Tensor clamp_min.default "
    "clamp_max.default where.self "
    "gt.Scalar gt.Tensor ge.Scalar ge.Tensor lt.Scalar lt.Tensor le.Scalar le.Tensor "
    "eq.Scalar eq.Tensor ne.Scalar ne.Tensor logical_not.default "
    # activations
    "relu.default tanh.default sigmoid.default softplus.default elu.default leaky_relu.default "
    "gelu.default silu.default mish.default hardtanh.default relu6.default hardswish.default "
    "hardsigmoid.default softmax.int log_softmax.int _softmax.default _log_softmax.default "
    # reductions and normalisation
    "mean.default mean.dim sum.default sum.dim_IntList amax.default amin.default max.dim "
    "min.dim linalg_vector_norm.default layer_norm.default native_layer_norm.default "
    "_native_batch_norm_legit_no_training.default "
    # shapes, views and copies
    "view.default reshape.default _unsafe_view.default unsqueeze.default squeeze.default "
    "squeeze.dim squeeze.dims expand.default flatten.using_ints select.int slice.Tensor "
    "split.Tensor split_with_sizes.default chunk.default unbind.int cat.default stack.default "
    "alias.default clone.default _to_copy.default to.dtype detach.default lift_fresh_copy.default "
    # constant tensors
    "ones.default zeros.default full.default scalar_tensor.default ones_like.default "
    "zeros_like.default full_like.default new_zeros.default new_ones.default "
    # a check of the traced input's metadata: skipped at evaluation
    "_assert_tensor_metadata.default"
) | {"getitem"}

#: Operations that evaluate to nothing (checks made while tracing).
_SKIPPED_OPS = frozenset({"aten._assert_tensor_metadata.default"})

#: Matrix products: their operands must be floating point (the meta pass does not check it, the
#: evaluation fails on integers and bools).
_FLOAT_ONLY_OPS = frozenset(
    f"aten.{n}" for n in ("mm.default", "bmm.default", "addmm.default", "matmul.default", "linear.default",
                          "baddbmm.default", "addmv.default", "mv.default", "dot.default", "einsum.default")
)  # fmt: skip

#: dtypes a buffer, a constant or an input may have, by name, with their little-endian numpy form.
BUFFER_DTYPES = {"float32": "<f4", "float64": "<f8", "int64": "<i8", "bool": "|b1"}
#: dtypes an argument may name.
_ARG_DTYPES = {name: getattr(torch, name) for name in ("float32", "float64", "int64", "int32", "bool")}
_LAYOUTS = {"strided": torch.strided}
_MEMORY_FORMATS = {
    "contiguous_format": torch.contiguous_format,
    "preserve_format": torch.preserve_format,
}
_DEVICE_RE = re.compile(r"^(cpu|cuda(:[0-9]+)?)$")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]{0,199}$")
#: Most elements one (weight vector, sample) may hold in intermediate values: a bound on what a
#: damaged program can make the evaluator allocate.
MAX_ACTIVATIONS = 1 << 28

_PLACEHOLDER_KEYS = {
    "parameter": {"node", "kind", "target"},
    "buffer": {"node", "kind", "target", "dtype", "shape", "data"},
    "constant": {"node", "kind", "target", "dtype", "shape", "data"},
    "input": {"node", "kind", "index", "shape", "dtype"},
}
_TOP_KEYS = {
    "format",
    "version",
    "name",
    "dim",
    "tensors",
    "placeholders",
    "nodes",
    "outputs",
    "returns",
    "activations",
}
#: Absolute and relative tolerance of export_program's check of the program against the module.
CHECK_TOLERANCE = 1e-5


class ProgramError(ValueError):
    """A module that cannot be recorded as a program, or a recorded program that is refused."""


# ---------------------------------------------------------------------------------------------
# export


def export_program(module: torch.nn.Module, example_inputs: tuple[torch.Tensor, ...], *, name: str) -> dict:
    """The JSON-serialisable program of ``module`` called on ``example_inputs`` (tensors with batch
    size 1, e.g. (1, obs_dim) and (1, act_dim)), checked by evaluating it back through
    :meth:`Program.from_json` against ``module(*example_inputs)`` (to :data:`CHECK_TOLERANCE`), so a
    module that exports is one the analyzers evaluate. :class:`ProgramError` (naming ``name``) if
    it cannot be exported, uses an operation outside :data:`SUPPORTED_OPS`, or does not reproduce."""
    inputs = tuple(example_inputs)
    if not inputs or not all(isinstance(x, torch.Tensor) for x in inputs):
        raise ProgramError(f"{name}: example inputs must be a non-empty tuple of tensors")
    for i, x in enumerate(inputs):
        if x.dim() == 0 or x.shape[0] != 1:
            raise ProgramError(
                f"{name}: example input {i} has shape {tuple(x.shape)}; a batch of one sample is needed"
            )
        if _dtype_name(x.dtype) not in BUFFER_DTYPES:
            raise ProgramError(f"{name}: example input {i} has dtype {x.dtype} (one of {_names()} needed)")
    params = list(module.named_parameters())
    for fqn, p in params:
        if p.dtype != torch.float32:
            raise ProgramError(f"{name}: parameter {fqn} is {p.dtype}; float32 parameters are needed")
    with torch.no_grad():
        try:
            expected = module(*inputs)
        except Exception as exc:
            raise ProgramError(
                f"{name}: calling it on the example inputs failed: {first_line(exc)}"
            ) from None
        if isinstance(expected, torch.Tensor):
            returns, expected_list = "tensor", [expected]
        elif (
            isinstance(expected, tuple | list)
            and expected
            and all(isinstance(t, torch.Tensor) for t in expected)
        ):
            returns, expected_list = "tuple", list(expected)
        else:
            raise ProgramError(
                f"{name}: it must return a tensor or a tuple of tensors, not {type(expected).__name__}"
            )
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ep = torch.export.export(module, inputs, strict=False).run_decompositions({})
        except Exception as exc:
            raise ProgramError(f"{name}: cannot be exported by torch.export: {first_line(exc)}") from None
    data = _program_dict(ep, params, inputs, returns, name)
    program = Program.from_json(data, source=name)
    row = torch.nn.utils.parameters_to_vector([p for _, p in params]).detach().float() if params else None
    got_list = program.evaluate(torch.zeros(0) if row is None else row, *inputs)
    for i, (g, e) in enumerate(zip(got_list, expected_list)):
        e = e.detach()
        if g.shape[1:] != e.shape[1:] or not torch.allclose(
            g.to(e.dtype), e, rtol=CHECK_TOLERANCE, atol=CHECK_TOLERANCE, equal_nan=True
        ):
            raise ProgramError(f"{name}: the exported program does not reproduce the module's output {i}")
    return data


def _program_dict(ep, params, inputs, returns: str, name: str) -> dict:
    sig = ep.graph_signature
    fqn_of_param = dict(sig.inputs_to_parameters)
    fqn_of_buffer = dict(sig.inputs_to_buffers)
    fqn_of_constant = dict(getattr(sig, "inputs_to_lifted_tensor_constants", {}))
    user_inputs = list(sig.user_inputs)
    bad_outputs = [o.kind.name for o in sig.output_specs if o.kind.name != "USER_OUTPUT"]
    if bad_outputs:
        raise ProgramError(f"{name}: it updates its state while computing ({bad_outputs[0].lower()})")
    tensors, offset = [], 0
    for fqn, p in params:
        size = p.numel()
        tensors.append({"name": fqn, "shape": list(p.shape), "offset": offset, "size": size})
        offset += size
    param_names = {t["name"] for t in tensors}
    state = ep.state_dict
    placeholders, nodes, outputs, activations = [], [], [], 0
    for node in ep.graph.nodes:
        if node.op == "placeholder":
            if node.name in fqn_of_param:
                fqn = fqn_of_param[node.name]
                if fqn not in param_names:
                    raise ProgramError(f"{name}: parameter {fqn} is not one of module.named_parameters()")
                placeholders.append({"node": node.name, "kind": "parameter", "target": fqn})
            elif node.name in fqn_of_buffer or node.name in fqn_of_constant:
                is_buffer = node.name in fqn_of_buffer
                fqn = fqn_of_buffer[node.name] if is_buffer else fqn_of_constant[node.name]
                value = state[fqn] if is_buffer and fqn in state else ep.constants.get(fqn)
                if not isinstance(value, torch.Tensor):
                    raise ProgramError(f"{name}: constant {fqn} is a {type(value).__name__}, not a tensor")
                entry = {"node": node.name, "kind": "buffer" if is_buffer else "constant", "target": fqn}
                placeholders.append({**entry, **_encode_tensor(value, f"{name}: buffer {fqn}")})
            elif node.name in user_inputs:
                index = user_inputs.index(node.name)
                x = inputs[index]
                placeholders.append(
                    {
                        "node": node.name,
                        "kind": "input",
                        "index": index,
                        "shape": list(x.shape),
                        "dtype": _dtype_name(x.dtype),
                    }
                )
            else:
                raise ProgramError(f"{name}: graph input {node.name} is of a kind that cannot be recorded")
        elif node.op == "call_function":
            op = "getitem" if node.target is operator.getitem else str(node.target)
            if not isinstance(node.target, torch._ops.OpOverload) and op != "getitem":
                raise ProgramError(f"{name}: call of {node.target!r} is not an ATen operation")
            if op not in SUPPORTED_OPS:
                raise ProgramError(
                    f"{name}: operation {op} is not supported "
                    "(supported: see analysis.programs.SUPPORTED_OPS)"
                )
            where = f"{name}: node {node.name} ({op})"
            nodes.append(
                {
                    "name": node.name,
                    "op": op,
                    "args": [_encode_arg(a, where) for a in node.args],
                    "kwargs": {k: _encode_arg(v, where) for k, v in node.kwargs.items()},
                }
            )
            val = node.meta.get("val")
            for v in val if isinstance(val, tuple | list) else [val]:
                if isinstance(v, torch.Tensor):
                    activations += v.numel()
        elif node.op == "output":
            (result,) = node.args
            for r in result if isinstance(result, tuple | list) else [result]:
                if not isinstance(r, torch.fx.Node):
                    raise ProgramError(
                        f"{name}: an output is a constant {type(r).__name__}, not a computed tensor"
                    )
                outputs.append({"node": r.name})
        else:
            raise ProgramError(f"{name}: graph node {node.name} is a {node.op} and cannot be recorded")
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": name,
        "dim": offset,
        "tensors": tensors,
        "placeholders": placeholders,
        "nodes": nodes,
        "outputs": outputs,
        "returns": returns,
        "activations": activations,
    }


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")


def _names() -> str:
    return ", ".join(BUFFER_DTYPES)


def _encode_tensor(value: torch.Tensor, where: str) -> dict:
    dtype = _dtype_name(value.dtype)
    if dtype not in BUFFER_DTYPES:
        raise ProgramError(f"{where} has dtype {value.dtype} (one of {_names()} can be recorded)")
    array = value.detach().cpu().contiguous().numpy().astype(BUFFER_DTYPES[dtype], copy=False)
    return {
        "dtype": dtype,
        "shape": list(value.shape),
        "data": base64.b64encode(array.tobytes()).decode("ascii"),
    }


def _encode_arg(a: Any, where: str) -> Any:
    if isinstance(a, torch.fx.Node):
        return {"node": a.name}
    if a is None or isinstance(a, bool | int | str):
        return a
    if isinstance(a, float):
        return a if math.isfinite(a) else {"float": str(a)}
    if isinstance(a, tuple | list):
        return [_encode_arg(v, where) for v in a]
    if isinstance(a, torch.dtype) and _dtype_name(a) in _ARG_DTYPES:
        return {"dtype": _dtype_name(a)}
    if isinstance(a, torch.device):
        return {"device": a.type}
    if isinstance(a, torch.layout) and a == torch.strided:
        return {"layout": "strided"}
    if isinstance(a, torch.memory_format):
        for key, value in _MEMORY_FORMATS.items():
            if a == value:
                return {"memory_format": key}
    raise ProgramError(f"{where}: an argument of type {type(a).__name__} ({a!r:.40}) cannot be recorded")


# ---------------------------------------------------------------------------------------------
# load and evaluate


class _Invalid(Exception):
    """What is wrong with a program dict (turned into a ProgramError naming the source)."""


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise _Invalid(message)


def _int(value: Any, what: str, minimum: int = 0) -> int:
    _require(type(value) is int and value >= minimum, f"{what} must be an integer ≥ {minimum}")
    return value


def _shape(value: Any, what: str) -> list[int]:
    _require(isinstance(value, list) and len(value) <= 16, f"{what} must be a list of at most 16 sizes")
    return [_int(s, f"{what} sizes") for s in value]


def _resolve(op: str):
    """The OpOverload of a SUPPORTED_OPS name, found only through ``torch.ops.aten``."""
    _require(isinstance(op, str) and op in SUPPORTED_OPS, f"operation {str(op)[:60]!r} is not supported")
    if op == "getitem":
        return operator.getitem
    _, packet, overload = op.split(".")
    fn = getattr(getattr(torch.ops.aten, packet), overload)
    _require(isinstance(fn, torch._ops.OpOverload), f"operation {op} is not an ATen operation here")
    return fn


class _Ref:
    """A reference to a value computed earlier in the graph."""

    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name


class _Device:
    """A device argument: the device the program is evaluated on."""


def _decode_arg(a: Any, known: set[str], depth: int = 0) -> Any:
    _require(depth < 8, "arguments are nested too deeply")
    if a is None or isinstance(a, bool | int | float):
        return a
    if isinstance(a, str):
        _require(len(a) <= 64, "a string argument is too long")
        return a
    if isinstance(a, list):
        _require(len(a) <= 4096, "a list argument is too long")
        return [_decode_arg(v, known, depth + 1) for v in a]
    _require(isinstance(a, dict) and len(a) == 1, f"argument {str(a)[:60]!r} is not a recognised encoding")
    ((tag, value),) = a.items()
    if tag == "node":
        _require(value in known, f"argument refers to {str(value)[:60]!r}, which is not an earlier value")
        return _Ref(value)
    if tag == "float":
        _require(value in ("inf", "-inf", "nan"), f"float {str(value)[:20]!r} is not inf, -inf or nan")
        return float(value)
    if tag == "dtype":
        _require(value in _ARG_DTYPES, f"dtype {str(value)[:20]!r} is not one of {', '.join(_ARG_DTYPES)}")
        return _ARG_DTYPES[value]
    if tag == "device":
        _require(isinstance(value, str) and bool(_DEVICE_RE.match(value)), f"device {str(value)[:20]!r}")
        return _Device()
    if tag == "layout":
        _require(value in _LAYOUTS, f"layout {str(value)[:20]!r} is not strided")
        return _LAYOUTS[value]
    if tag == "memory_format":
        _require(value in _MEMORY_FORMATS, f"memory format {str(value)[:30]!r} is not recognised")
        return _MEMORY_FORMATS[value]
    raise _Invalid(f"argument tag {str(tag)[:30]!r} is not recognised")


def _decode_tensor(entry: dict, what: str) -> torch.Tensor:
    dtype = entry["dtype"]
    _require(dtype in BUFFER_DTYPES, f"{what} has dtype {str(dtype)[:20]!r} (one of {_names()} allowed)")
    shape = _shape(entry["shape"], f"{what} shape")
    count = math.prod(shape)
    _require(count <= MAX_ACTIVATIONS, f"{what} is too large")
    data = entry["data"]
    _require(isinstance(data, str), f"{what} data must be a base64 string")
    try:
        raw = base64.b64decode(data.encode("ascii"), validate=True)
    except (ValueError, UnicodeEncodeError):
        raise _Invalid(f"{what} data is not base64") from None
    itemsize = np.dtype(BUFFER_DTYPES[dtype]).itemsize
    _require(
        len(raw) == count * itemsize,
        f"{what} holds {len(raw)} bytes, not the {count * itemsize} its dtype {dtype} and shape {shape} need",
    )
    if dtype == "bool":
        array = np.frombuffer(raw, dtype=np.uint8)
        _require(bool(np.all(array <= 1)), f"{what} holds bytes other than 0 and 1 for a bool tensor")
        array = array.astype(np.bool_)
    else:
        array = np.frombuffer(raw, dtype=BUFFER_DTYPES[dtype]).astype(BUFFER_DTYPES[dtype][1:], copy=True)
    return torch.from_numpy(array.reshape(shape))


class Program:
    """A validated program (see the module docstring): ``tensors`` (name, shape, offset, size of each
    parameter in the flat vector), ``dim`` (its length), ``num_inputs``, ``num_outputs``, ``name``,
    ``input_shapes`` (per sample, without the batch dim), ``output_shapes`` (per sample) and
    ``activations`` (elements of intermediate values per (weight vector, sample))."""

    def __init__(self) -> None:  # use from_json
        self.name = ""
        self.source = ""  # where it was read from, for messages
        self.tensors: list[dict] = []
        self.dim = 0
        self.num_inputs = 0
        self.num_outputs = 0
        self.returns = "tensor"
        self.input_shapes: list[tuple[int, ...]] = []
        self.input_dtypes: list[torch.dtype] = []
        self.output_shapes: list[tuple[int, ...]] = []
        self.activations = 0
        self.flops = 0
        self._params: list[tuple[str, int, int, tuple[int, ...]]] = []  # node, offset, size, shape
        self._consts: dict[str, torch.Tensor] = {}
        self._inputs: list[tuple[str, int]] = []  # node, index
        self._nodes: list[tuple[str, Any, list, dict]] = []  # name, fn (None: skipped), args, kwargs
        self._outputs: list[str] = []
        self._ops: list[tuple[str, str]] = []  # node, op name
        self._device_consts: dict[tuple[torch.device, torch.dtype], dict[str, torch.Tensor]] = {}

    @classmethod
    def from_json(cls, data: dict, *, source: str) -> Program:
        """The program ``data`` describes, after checking all of it; :class:`ProgramError` naming
        ``source`` (e.g. the recording and attachment) on anything unexpected. Nothing in ``data``
        is executed, imported or unpickled."""
        try:
            program = cls._build(data)
        except _Invalid as exc:
            raise ProgramError(f"{source}: refused program: {exc}") from None
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ProgramError(
                f"{source}: refused program: malformed ({type(exc).__name__}: {first_line(exc)})"
            ) from None
        program.source = source
        try:
            program._dry_run()
        except _Invalid as exc:
            raise ProgramError(f"{source}: refused program: {exc}") from None
        except Exception as exc:
            raise ProgramError(
                f"{source}: refused program: its graph does not evaluate ({first_line(exc)})"
            ) from None
        return program

    @classmethod
    def _build(cls, data: dict) -> Program:
        _require(isinstance(data, dict), "not a JSON object")
        _require(data.get("format") == FORMAT, f"format is not {FORMAT!r}")
        _require(
            data.get("version") == VERSION, f"version {str(data.get('version'))[:20]!r} is not {VERSION}"
        )
        extra = set(data) - _TOP_KEYS
        _require(not extra, f"unknown keys {sorted(map(str, extra))[:3]}")
        _require(not (_TOP_KEYS - set(data)), f"missing keys {sorted(_TOP_KEYS - set(data))}")
        p = cls()
        _require(isinstance(data["name"], str) and len(data["name"]) <= 200, "name must be a short string")
        p.name = data["name"]
        p.dim = _int(data["dim"], "dim")
        _require(data["returns"] in ("tensor", "tuple"), "returns must be 'tensor' or 'tuple'")
        p.returns = data["returns"]
        _int(data["activations"], "activations")

        tensors, offset = data["tensors"], 0
        _require(isinstance(tensors, list), "tensors must be a list")
        by_name = {}
        for t in tensors:
            _require(
                isinstance(t, dict) and set(t) == {"name", "shape", "offset", "size"}, "bad tensors entry"
            )
            _require(
                isinstance(t["name"], str) and t["name"] not in by_name, "tensor names must be unique strings"
            )
            shape = _shape(t["shape"], f"tensor {t['name']}")
            _require(
                _int(t["offset"], "offset") == offset, f"tensor {t['name']} does not start at offset {offset}"
            )
            _require(
                _int(t["size"], "size") == math.prod(shape), f"tensor {t['name']} size is not its shape's"
            )
            offset += t["size"]
            by_name[t["name"]] = t
            p.tensors.append({"name": t["name"], "shape": shape, "offset": t["offset"], "size": t["size"]})
        _require(offset == p.dim, f"the tensors add up to {offset} weights, not dim {p.dim}")

        known: set[str] = set()

        def define(node_name: Any) -> str:
            _require(isinstance(node_name, str) and bool(_NAME_RE.match(node_name)), "bad node name")
            _require(node_name not in known, f"node {node_name} is defined twice")
            known.add(node_name)
            return node_name

        placeholders = data["placeholders"]
        _require(isinstance(placeholders, list), "placeholders must be a list")
        indices = []
        for ph in placeholders:
            _require(isinstance(ph, dict) and ph.get("kind") in _PLACEHOLDER_KEYS, "bad placeholder kind")
            _require(set(ph) == _PLACEHOLDER_KEYS[ph["kind"]], f"placeholder keys {sorted(map(str, ph))}")
            node = define(ph["node"])
            kind = ph["kind"]
            if kind == "parameter":
                t = by_name.get(ph["target"])
                _require(t is not None, f"parameter {str(ph['target'])[:60]!r} is not in tensors")
                p._params.append((node, t["offset"], t["size"], tuple(t["shape"])))
            elif kind in ("buffer", "constant"):
                p._consts[node] = _decode_tensor(ph, f"{kind} {node}")
            else:
                shape = _shape(ph["shape"], f"input {node}")
                _require(len(shape) >= 1 and shape[0] == 1, f"input {node} must have batch size 1")
                _require(ph["dtype"] in BUFFER_DTYPES, f"input {node} dtype {str(ph['dtype'])[:20]!r}")
                indices.append(_int(ph["index"], "input index"))
                p._inputs.append((node, ph["index"]))
        _require(
            sorted(indices) == list(range(len(indices))) and indices, "inputs must be numbered 0, 1, ..."
        )
        p._inputs.sort(key=lambda item: item[1])
        p.num_inputs = len(p._inputs)
        by_node = {ph["node"]: ph for ph in placeholders if ph["kind"] == "input"}
        p.input_shapes = [tuple(by_node[node]["shape"][1:]) for node, _ in p._inputs]
        p.input_dtypes = [getattr(torch, by_node[node]["dtype"]) for node, _ in p._inputs]

        nodes = data["nodes"]
        _require(isinstance(nodes, list) and len(nodes) <= 100_000, "nodes must be a list")
        for n in nodes:
            _require(isinstance(n, dict) and set(n) == {"name", "op", "args", "kwargs"}, "bad node entry")
            fn = _resolve(n["op"])
            _require(
                isinstance(n["args"], list) and isinstance(n["kwargs"], dict), f"node {n['name']} arguments"
            )
            args = [_decode_arg(a, known) for a in n["args"]]
            kwargs = {}
            for k, v in n["kwargs"].items():
                _require(bool(_NAME_RE.match(k)), f"keyword {k[:30]!r}")
                kwargs[k] = _decode_arg(v, known)
            if n["op"] == "getitem":
                _require(
                    len(args) == 2 and isinstance(args[0], _Ref) and type(args[1]) is int and not kwargs,
                    "getitem takes a value and an index",
                )
            p._ops.append((n["name"], n["op"]))
            p._nodes.append((define(n["name"]), None if n["op"] in _SKIPPED_OPS else fn, args, kwargs))

        outputs = data["outputs"]
        _require(isinstance(outputs, list) and outputs, "outputs must be a non-empty list")
        for o in outputs:
            ref = _decode_arg(o, known)
            _require(isinstance(ref, _Ref), "outputs must refer to nodes")
            p._outputs.append(ref.name)
        _require(p.returns == "tuple" or len(p._outputs) == 1, "a program returning a tensor has one output")
        p.num_outputs = len(p._outputs)
        return p

    # evaluation, one sample at a time ------------------------------------------------------------

    def _run(
        self, row: torch.Tensor, samples, consts: dict, outputs: list[str], nodes: list | None = None
    ) -> list[torch.Tensor]:
        """The graph on one weight row (D,) and one sample per input (each without the batch dim),
        evaluating only what ``outputs`` need; the outputs without their batch dim of 1. ``nodes``:
        the graph's nodes with their arguments as :meth:`_nodes_in` gives them (default: as recorded)."""
        env: dict[str, Any] = dict(consts)
        for node, offset, size, shape in self._params:
            env[node] = row[offset : offset + size].view(shape)
        for (node, _), x in zip(self._inputs, samples):
            env[node] = x.unsqueeze(0)
        device, needed = row.device, self._needed(tuple(outputs))
        for name, fn, args, kwargs in self._nodes if nodes is None else nodes:
            if fn is not None and name in needed:
                try:
                    env[name] = fn(
                        *_values(args, env, device),
                        **dict(zip(kwargs, _values(list(kwargs.values()), env, device))),
                    )
                except (RuntimeError, ValueError, TypeError, ArithmeticError, IndexError) as exc:
                    raise self.value_error(name, exc) from None
        return [env[o][0] for o in outputs]

    def value_error(self, node: str, exc: Exception) -> ProgramError:
        """The refusal of a program whose node ``node`` failed on real values (what the shapes-only
        meta pass cannot see: an integer division by zero, a dtype a kernel lacks)."""
        op = dict(self._ops).get(node, "?")
        where = self.source or self.name
        return ProgramError(f"{where}: node {node} ({op}) fails on the recorded values: {first_line(exc)}")

    def _nodes_in(self, dtype: torch.dtype) -> list:
        """The nodes, for evaluating the graph in ``dtype``: float32 dtype arguments (e.g. a module's
        ``x.float()``) name the working precision, so they become ``dtype``."""
        cache = self.__dict__.setdefault("_nodes_cache", {torch.float32: self._nodes})
        if dtype not in cache:

            def retyped(a: Any) -> Any:
                if isinstance(a, list):
                    return [retyped(v) for v in a]
                return dtype if a is torch.float32 else a

            cache[dtype] = [
                (name, fn, retyped(args), {k: retyped(v) for k, v in kwargs.items()})
                for name, fn, args, kwargs in self._nodes
            ]
        return cache[dtype]

    def _needed(self, outputs: tuple[str, ...]) -> set[str]:
        cache = self.__dict__.setdefault("_needed_cache", {})
        if outputs not in cache:
            deps = {name: _refs(args) | _refs(list(kwargs.values())) for name, _, args, kwargs in self._nodes}
            needed, stack = set(), list(outputs)
            while stack:
                name = stack.pop()
                if name not in needed:
                    needed.add(name)
                    stack.extend(deps.get(name, ()))
            cache[outputs] = needed
        return cache[outputs]

    def _dry_run(self) -> None:
        """Evaluate every node on meta tensors (shapes only, nothing computed) to check the graph,
        count its intermediate values and find the per-sample output shapes."""
        meta = torch.device("meta")
        env: dict[str, Any] = {k: v.to(meta) for k, v in self._consts.items()}
        row = torch.empty(self.dim, device=meta)
        for node, offset, size, shape in self._params:
            env[node] = row[offset : offset + size].view(shape)
        for (node, _), shape, dtype in zip(self._inputs, self.input_shapes, self.input_dtypes):
            env[node] = torch.empty((1, *shape), dtype=dtype, device=meta)
        total, reads, ops = 0, 0, dict(self._ops)
        with FlopCounterMode(display=False) as products:  # counts the matrix products on meta tensors
            for name, fn, args, kwargs in self._nodes:
                if fn is None:
                    continue
                values = _values(args, env, meta)
                if ops[name] in _FLOAT_ONLY_OPS:
                    for v in values:
                        _require(
                            not isinstance(v, torch.Tensor) or v.dtype.is_floating_point,
                            f"node {name} ({ops[name]}) multiplies {getattr(v, 'dtype', '')} matrices",
                        )
                # a node reads each tensor it is given at least once (e.g. a sum over a weight tensor)
                reads += sum(v.numel() for v in values if isinstance(v, torch.Tensor))
                out = fn(*values, **dict(zip(kwargs, _values(list(kwargs.values()), env, meta))))
                env[name] = out
                for v in out if isinstance(out, tuple | list) else [out]:
                    if isinstance(v, torch.Tensor):
                        total += v.numel()
                _require(total <= MAX_ACTIVATIONS, "its intermediate values are too large")
        for o in self._outputs:
            out = env.get(o)
            _require(
                isinstance(out, torch.Tensor) and out.dim() >= 1 and out.shape[0] == 1,
                f"output {o} is not a tensor of one sample",
            )
        self.output_shapes = [tuple(env[o].shape[1:]) for o in self._outputs]
        self.activations = total
        # every element written or read costs at least one operation; matrix products cost 2·m·n·k
        self.flops = total + reads + products.get_total_flops()

    def evaluate(self, row: torch.Tensor, *inputs: torch.Tensor) -> list[torch.Tensor]:
        """Every output of the network given by the weight row ``row`` (D,) on the S samples of
        ``inputs`` (each (S, *input_shape)), one sample at a time: a list of (S, *output_shape)."""
        consts = {k: v.to(row.device) for k, v in self._consts.items()}
        inputs = [x.to(dtype) for x, dtype in zip(inputs, self.input_dtypes)]
        per_sample = [
            self._run(row, [x[s] for x in inputs], consts, self._outputs) for s in range(len(inputs[0]))
        ]
        return [torch.stack([outs[i] for outs in per_sample]) for i in range(self.num_outputs)]


def _values(args: list, env: dict, device: torch.device) -> list:
    """Decoded arguments with references replaced by their values and devices by ``device``."""
    out = []
    for a in args:
        if isinstance(a, _Ref):
            out.append(env[a.name])
        elif isinstance(a, _Device):
            out.append(device)
        elif isinstance(a, list):
            out.append(_values(a, env, device))
        else:
            out.append(a)
    return out


def _refs(args: list) -> set[str]:
    out = set()
    for a in args:
        if isinstance(a, _Ref):
            out.add(a.name)
        elif isinstance(a, list):
            out |= _refs(a)
    return out
