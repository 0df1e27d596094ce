"""Property-based fuzzing of the readers: real recordings mutated by Hypothesis (the program JSON, the
layouts, the run metadata; truncated, bit-flipped and overwritten bytes), each read by `landscape
inspect` and a small `landscape analyze`. For every mutation the reader either gives the unmutated
file's result (a flip the chunks' CRCs catch leaves nothing else possible) or refuses in one line
naming the file with exit 2: never a traceback, never a file written beside a refusal, never a peak
of memory past the budget.

The fast tier runs a few examples per strategy; ``-m slow`` runs many more."""

from __future__ import annotations

import json
import math
import resource
from pathlib import Path

import numpy as np
import pytest
from conftest import run_landscape
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from test_hostile_metadata import tampered_writes
from test_hostile_programs import Critic, _recording

#: Examples per strategy in the fast tier and in the slow tier.
FAST, SLOW = 5, 80
#: The readers' peak RSS (this process's) may not pass this (MB).
RSS_LIMIT_MB = 3000
ANALYZE = ["--resolution", "3", "--samples", "16", "--probes", "8", "--no-progress", "--max-memory", "256M"]

HOSTILE_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**50), 10**50) | st.floats(allow_nan=True)
    | st.text(max_size=20) | st.sampled_from(["aten.tanh.default", "builtins.exec", "float32", "bool"]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)  # fmt: skip


def _outcome(path: Path, *, fuzzed: bool = True) -> tuple:
    """What the readers make of ``path``: per command, (exit status, the result's digest or the
    refusal's line). A refusal must be one line naming the file, with nothing written."""
    out = path.parent / "fuzz.analysis.rrd"
    results = []
    for args in (["inspect", path], ["analyze", path, "-o", out, "--force", *ANALYZE]):
        before = sorted(p.name for p in path.parent.iterdir())
        peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        done = run_landscape(*args)
        assert "Traceback" not in done.stderr, done.stderr
        assert done.returncode in (0, 2), (done.returncode, done.stderr)
        if fuzzed:  # in the statistics (pytest --hypothesis-show-statistics)
            event(f"{args[0]}: exit {done.returncode}")
        # this process's high-water mark: a read may raise it, but not past the limit (where earlier
        # tests left it above the limit, a read may not raise it at all)
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        assert peak_mb <= max(peak_before, RSS_LIMIT_MB), f"peak RSS {peak_mb:.0f} MB"
        if done.returncode == 2:
            # the refusal in one line naming the file, after the salvage warning where the file
            # lost its end (inspect: the warning alone)
            lines = done.stderr.strip().splitlines()
            errors = [line for line in lines if ": warning: " not in line]
            assert len(errors) <= 1 and len(lines) - len(errors) <= 1, done.stderr
            assert lines and all(str(path) in line for line in lines), done.stderr
            assert sorted(p.name for p in path.parent.iterdir()) == before  # nothing written
            results.append((2, "refused"))
        elif args[0] == "analyze":
            with np.load(out.with_suffix(".npz")) as npz:
                results.append((0, round(float(np.nansum(npz["critic_values"])), 6)))
        else:
            results.append((0, done.stdout.split("\n", 1)[1]))  # all but the line naming the file
    return tuple(results)


@pytest.fixture(scope="module")
def original(tmp_path_factory) -> tuple[Path, bytes, tuple]:
    path = _recording(tmp_path_factory.mktemp("fuzz") / "run.mcap", Critic())
    return path, path.read_bytes(), _outcome(path, fuzzed=False)


def _rewritten(tmp: Path, *, program=None, run=None, layout=None) -> Path:
    """The original recording written again with the critic's program, the run record or the
    critic's layout record passed through the given changes (:func:`tampered_writes`)."""
    path = tmp / "mutated.mcap"
    path.unlink(missing_ok=True)
    with tampered_writes(run=run, layout=layout, program=program):
        _recording(path, Critic())
    return path


def _paths(value, prefix=()):
    """Every path into a JSON value, the value itself first."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _paths(v, (*prefix, i))


def _replaced(value, path, new):
    if not path:
        return new
    head, *rest = path
    copy = dict(value) if isinstance(value, dict) else list(value)
    copy[head] = _replaced(value[head], rest, new)
    return copy


def _json_mutation(data: st.DataObject, text: str) -> str:
    """``text`` (a JSON document) with one value somewhere in it replaced by a hostile one, or the
    text itself cut or made unreadable."""
    kind = data.draw(st.sampled_from(["replace", "cut", "deep"]))
    if kind == "cut":
        return text[: data.draw(st.integers(0, max(0, len(text) - 1)))]
    if kind == "deep":
        depth = data.draw(st.integers(60, 5000))
        return "[" * depth + "]" * depth
    value = json.loads(text)
    paths = list(_paths(value))
    where = paths[data.draw(st.integers(0, len(paths) - 1))]
    new = data.draw(HOSTILE_JSON)
    return json.dumps(_replaced(value, where, new), allow_nan=True)


def _strategy_settings(examples: int):
    return settings(
        max_examples=examples,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )


def _check_program(original, tmp_path, data):
    mutated = _rewritten(tmp_path, program=lambda raw: _json_mutation(data, raw.decode()).encode())
    _outcome(mutated)  # analysed (whatever it now computes) or refused in one line


def _check_metadata(original, tmp_path, data):
    target = data.draw(
        st.sampled_from(["config", "step_streams", "vector_streams", "seed", "run_id", "layout"])
    )
    if target == "layout":
        mutated = _rewritten(tmp_path, layout=lambda d: {**d, "layout": _json_mutation(data, d["layout"])})
    else:

        def run(d: dict) -> dict:
            text = d[target] if d.get(target) else "0"
            d[target] = _json_mutation(data, text) if text[:1] in "[{" else data.draw(st.text(max_size=30))
            return d

        mutated = _rewritten(tmp_path, run=run)
    _outcome(mutated)


def _check_bytes(original, tmp_path, data):
    _, raw, expected = original
    kind = data.draw(st.sampled_from(["truncate", "flip", "overwrite"]))
    position = data.draw(st.integers(0, len(raw) - 1))
    if kind == "truncate":
        mutated = raw[:position]
    elif kind == "flip":
        mutated = bytearray(raw)
        mutated[position] ^= 1 << data.draw(st.integers(0, 7))
    else:
        span = data.draw(st.binary(min_size=1, max_size=64))
        mutated = raw[:position] + span + raw[position + len(span) :]
    target = tmp_path / "mutated.mcap"
    target.write_bytes(bytes(mutated))
    outcome = _outcome(target)
    in_a_chunk = kind == "flip" and _inside_a_chunk(raw, position)
    if in_a_chunk:  # the chunk's CRC: the same result, or a refusal
        for got, want in zip(outcome, expected):
            assert got == want or got[0] == 2, (got, want)


def _inside_a_chunk(raw: bytes, position: int) -> bool:
    """Whether byte ``position`` lies in the records of a Chunk (the part its CRC covers)."""
    from telemetry.scan import RECORD_HEAD

    pos = 8
    while pos + RECORD_HEAD.size <= len(raw):
        opcode, length = RECORD_HEAD.unpack_from(raw, pos)
        if opcode == 0x06:  # Chunk: head of 8+8+8+4 bytes, the compression string, then the records
            body = pos + RECORD_HEAD.size
            compression_len = int.from_bytes(raw[body + 28 : body + 32], "little")
            records = body + 32 + compression_len + 8
            if records <= position < body + length:
                return True
        pos += RECORD_HEAD.size + length
        if length > len(raw) or math.isinf(length):
            return False
    return False


STRATEGIES = {"program": _check_program, "metadata": _check_metadata, "bytes": _check_bytes}


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_fuzzed_recordings_are_read_or_refused_in_one_line(original, tmp_path, strategy):
    check = STRATEGIES[strategy]
    _strategy_settings(FAST)(given(st.data())(lambda data: check(original, tmp_path, data)))()


@pytest.mark.slow
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_fuzzed_recordings_at_length(original, tmp_path, strategy):
    check = STRATEGIES[strategy]
    _strategy_settings(SLOW)(given(st.data())(lambda data: check(original, tmp_path, data)))()
