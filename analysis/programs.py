"""A network's computation as plain JSON data, and a batched evaluator of it.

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
:meth:`Program.forward` takes weights (G, D) and inputs (S, ...) and returns (G, S, ...).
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

from analysis.errors import AnalysisError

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


class ProgramError(AnalysisError):
    """A module that cannot be recorded as a program, or a recorded program that is refused."""


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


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
                f"{name}: calling it on the example inputs failed: {_first_line(exc)}"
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
            raise ProgramError(f"{name}: cannot be exported by torch.export: {_first_line(exc)}") from None
    data = _program_dict(ep, params, inputs, returns, name)
    program = Program.from_json(data, source=name)
    got = program.forward(
        torch.nn.utils.parameters_to_vector([p for _, p in params]).detach().float()[None]
        if params
        else torch.zeros(1, 0),
        *inputs,
    )
    got_list = [got] if returns == "tensor" else list(got)
    for i, (g, e) in enumerate(zip(got_list, expected_list)):
        e = e.detach()
        if g.shape[2:] != e.shape[1:] or not torch.allclose(
            g[0].to(e.dtype), e, rtol=CHECK_TOLERANCE, atol=CHECK_TOLERANCE, equal_nan=True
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
        self.tensors: list[dict] = []
        self.dim = 0
        self.num_inputs = 0
        self.num_outputs = 0
        self.returns = "tensor"
        self.input_shapes: list[tuple[int, ...]] = []
        self.input_dtypes: list[torch.dtype] = []
        self.output_shapes: list[tuple[int, ...]] = []
        self.activations = 0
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
                f"{source}: refused program: malformed ({type(exc).__name__}: {_first_line(exc)})"
            ) from None
        try:
            program._dry_run()
        except _Invalid as exc:
            raise ProgramError(f"{source}: refused program: {exc}") from None
        except Exception as exc:
            raise ProgramError(
                f"{source}: refused program: its graph does not evaluate ({_first_line(exc)})"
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

    # evaluation --------------------------------------------------------------------------------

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
                env[name] = fn(
                    *_values(args, env, device),
                    **dict(zip(kwargs, _values(list(kwargs.values()), env, device))),
                )
        return [env[o][0] for o in outputs]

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
        total = 0
        for name, fn, args, kwargs in self._nodes:
            if fn is None:
                continue
            out = fn(
                *_values(args, env, meta), **dict(zip(kwargs, _values(list(kwargs.values()), env, meta)))
            )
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
                env[name] = _IN_PLACE[op](a[0])
            else:
                env[name] = _direct_op(op, fn, a, kw)
        result = []
        for o in outputs:
            v = env[o]
            result.append(v.expand(g, len(samples[0]), *v.shape[2:])[:, :, 0])
        return tuple(result)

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
    "aten.tanh.default": torch.Tensor.tanh_,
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
