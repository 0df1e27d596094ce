"""A recording's metadata as data from anywhere: JSON parsed within stated limits and the run
record's fields checked for type and range before anything uses them.

Every check raises :class:`MetadataError` (a ``ValueError``) with a message that names the field;
:class:`telemetry.Recording` turns it into a one-line :class:`telemetry.CorruptRecordingError`.
"""

from __future__ import annotations

import json
import math
from typing import Any

#: The most bytes one metadata JSON document (config, stream specs, a layout) may have.
MAX_JSON_BYTES = 16 * 2**20
#: The deepest nesting of objects and arrays a metadata document may have.
MAX_DEPTH = 64
#: The most digits of one integer in a metadata document (Python's own limit is 4,300).
MAX_INT_DIGITS = 40
#: The most characters of a run id, stream or field name.
MAX_NAME = 256
#: The largest vector dimension a recording may declare (a vector is held in memory whole).
MAX_VECTOR_DIM = 2**31 - 1
#: The most values one step field may hold.
MAX_FIELD_SIZE = 2**24


class MetadataError(ValueError):
    """A metadata document or field that is not what the recording format specifies."""


def _integer(text: str) -> int:
    digits = len(text.lstrip("-"))
    if digits > MAX_INT_DIGITS:
        raise MetadataError(f"an integer of {digits} digits (at most {MAX_INT_DIGITS})")
    return int(text)


def _depth(value: Any) -> int:
    """The nesting depth of parsed JSON, without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list)):
            deepest = max(deepest, depth)
            if depth > MAX_DEPTH:
                return depth
            stack.extend((child, depth + 1) for child in (item.values() if isinstance(item, dict) else item))
    return deepest


def parse_json(text: str | bytes, what: str, *, max_bytes: int = MAX_JSON_BYTES) -> Any:
    """``text`` parsed as JSON within the limits above (``max_bytes`` for this document), or a
    :class:`MetadataError` naming ``what``."""
    if len(text) > max_bytes:
        raise MetadataError(f"{what}: {len(text):,} bytes of JSON (at most {max_bytes:,})")
    try:
        value = json.loads(text, parse_int=_integer)
    except RecursionError:
        raise MetadataError(f"{what}: JSON nested deeper than {MAX_DEPTH} levels") from None
    except MetadataError as exc:
        raise MetadataError(f"{what}: {exc}") from None
    except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
        raise MetadataError(f"{what}: not valid JSON ({str(exc).splitlines()[0]})") from None
    if _depth(value) > MAX_DEPTH:
        raise MetadataError(f"{what}: JSON nested deeper than {MAX_DEPTH} levels")
    return value


def mapping(value: Any, what: str) -> dict:
    """``value`` if it is a JSON object with string keys, else a :class:`MetadataError`."""
    if not isinstance(value, dict):
        raise MetadataError(f"{what}: expected an object, got {type(value).__name__}")
    return value


def name(value: Any, what: str) -> str:
    """``value`` if it is a non-empty string of at most :data:`MAX_NAME` characters."""
    if not isinstance(value, str) or not value or len(value) > MAX_NAME:
        shown = repr(value) if len(repr(value)) < 60 else repr(value)[:57] + "..."
        raise MetadataError(f"{what}: expected a name of 1 to {MAX_NAME} characters, got {shown}")
    return value


def count(value: Any, what: str, *, low: int = 0, high: int) -> int:
    """``value`` as an integer in [low, high]: an int, or a string or whole float holding one."""
    if isinstance(value, bool):
        raise MetadataError(f"{what}: expected an integer, got {value!r}")
    if isinstance(value, str):
        try:
            value = _integer(value.strip())
        except ValueError:
            raise MetadataError(f"{what}: expected an integer, got {value[:40]!r}") from None
    if isinstance(value, float):
        if not math.isfinite(value) or value != int(value):
            raise MetadataError(f"{what}: expected an integer, got {value!r}")
        value = int(value)
    if not isinstance(value, int) or not low <= value <= high:
        raise MetadataError(f"{what}: expected an integer from {low} to {high:,}, got {value!r}")
    return value


def step_streams(value: Any) -> dict[str, list[dict]]:
    """The run record's ``step_streams``: stream name → list of {name, shape, dtype} fields."""
    streams = mapping(value, "step_streams")
    for stream, fields in streams.items():
        name(stream, "step_streams")
        if not isinstance(fields, list):
            raise MetadataError(f"step stream {stream!r}: expected a list of fields")
        for field in fields:
            field = mapping(field, f"a field of step stream {stream!r}")
            label = f"step stream {stream!r}, field {field.get('name')!r}"
            name(field.get("name"), label)
            shape = field.get("shape", [])
            if not isinstance(shape, list):
                raise MetadataError(f"{label}: shape must be a list")
            for n in shape:
                count(n, f"{label}: shape", low=1, high=MAX_FIELD_SIZE)
            if not isinstance(field.get("dtype", "float64"), str):
                raise MetadataError(f"{label}: dtype must be a string")
    return streams


def vector_streams(value: Any) -> dict[str, int]:
    """The run record's ``vector_streams``: stream name → its vector's dimension."""
    return {
        name(stream, "vector_streams"): count(
            dim, f"vector stream {stream!r}: dim", low=1, high=MAX_VECTOR_DIM
        )
        for stream, dim in mapping(value, "vector_streams").items()
    }


def number(value: Any, what: str, *, low: float, high: float = math.inf, low_open: bool = False) -> float:
    """``value`` as a finite number in [low, high] (``low_open``: in (low, high])."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MetadataError(f"{what}: expected a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise MetadataError(f"{what}: expected a finite number, got {value!r}")
    if (value <= low if low_open else value < low) or value > high:
        bound = f"above {low:g}" if low_open else f"from {low:g}"
        raise MetadataError(f"{what}: expected a number {bound}{'' if high == math.inf else f' to {high:g}'}"
                            f", got {value!r}")  # fmt: skip
    return float(value)


def _one_of(*choices: str):
    def check(value: Any, what: str) -> Any:
        if value not in choices:
            raise MetadataError(
                f"{what}: expected one of {', '.join(map(repr, choices))}, got {str(value)[:40]!r}"
            )
        return value

    return check


#: The longest list of numbers a config field may hold.
MAX_LIST = 4096

#: The config fields the analyzers read, by path, and what each must be where the config states it
#: (the rest of a config is the user's and is only archived).
CONFIG_FIELDS = {
    ("objective",): _one_of("reward", "cost"),
    ("gamma",): lambda v, what: number(v, what, low=0.0, high=1.0),
    ("saturation_threshold",): lambda v, what: number(v, what, low=0.0, high=1.0, low_open=True),
    ("task", "dt"): lambda v, what: number(v, what, low=0.0, low_open=True),
    ("task", "max_torque"): lambda v, what: number(v, what, low=0.0, low_open=True),
    ("task", "time_unit"): _one_of("s", "steps"),
    ("agent", "gamma"): lambda v, what: number(v, what, low=0.0, high=1.0),
    ("agent", "cost_scale"): lambda v, what: number(v, what, low=0.0, low_open=True),
    ("env", "id"): lambda v, what: name(v, what),
    ("env", "kwargs"): lambda v, what: mapping(v, what),
    ("env", "action_scale"): lambda v, what: finite_numbers(v, what),
    ("env", "action_bias"): lambda v, what: finite_numbers(v, what),
}


def finite_numbers(value: Any, what: str) -> list:
    """``value`` if it is a list of finite numbers (at most :data:`MAX_LIST` of them)."""
    if not isinstance(value, list) or len(value) > MAX_LIST:
        raise MetadataError(f"{what}: expected a list of at most {MAX_LIST} numbers")
    for i, v in enumerate(value):
        number(v, f"{what}[{i}]", low=-math.inf)
    return value


def config(value: Any) -> dict:
    """The run's config: an object whose fields in :data:`CONFIG_FIELDS` have their types and ranges."""
    checked = mapping(value, "config")
    for path, check in CONFIG_FIELDS.items():
        node, where = checked, []
        for key in path:
            if where:
                mapping(node, ".".join(where))
            if key not in node:
                break
            node = node[key]
            where.append(key)
        else:
            if node is not None:
                check(node, ".".join(path))
    return checked


def layout(value: Any, stream: str, dim: int) -> dict:
    """A vector stream's layout: an object whose ``dim`` is the recorded dimension (filled in where the
    layout does not say)."""
    what = f"layout of {stream!r}"
    entry = mapping(value, what)
    if count(entry.setdefault("dim", dim), f"{what}: dim", low=1, high=MAX_VECTOR_DIM) != dim:
        raise MetadataError(f"{what}: dim {entry['dim']} but the stream's vectors have {dim} values")
    return entry


__all__ = [
    "MAX_DEPTH",
    "MAX_INT_DIGITS",
    "MAX_JSON_BYTES",
    "MetadataError",
    "config",
    "count",
    "layout",
    "mapping",
    "name",
    "number",
    "parse_json",
    "step_streams",
    "vector_streams",
]
