"""A recording's metadata from someone else: each kind of hostile or damaged run record and layout
refused in one line naming the file (exit 2 from the CLI), nothing written, nothing run.

The files are real recordings written by the Recorder, with one metadata record changed as the
writer stores it (the rest of the file is what the Recorder wrote)."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agents.networks import layout as mlp_layout
from telemetry import CorruptRecordingError, FieldSpec, Recorder, open_recording
from telemetry.format import RUN_METADATA, layout_metadata
from telemetry.mcap_writer import ChunkedMcapWriter
from telemetry.metadata import MAX_DEPTH, MAX_INT_DIGITS, MetadataError, parse_json

DIM = mlp_layout("critic", 4, 0.5)["dim"]


@contextlib.contextmanager
def tampered_writes(*, run=None, layout=None, program=None) -> Iterator[None]:
    """In the block, what the Recorder writes passed through changes as the writer stores it: the
    run record through ``run`` and the critic's layout record through ``layout`` (dict of strings →
    dict of strings), the critic's program attachment through ``program`` (bytes → bytes)."""
    add_metadata, add_attachment = ChunkedMcapWriter.add_metadata, ChunkedMcapWriter.add_attachment

    def metadata(self, name, data):
        if name == RUN_METADATA and run is not None:
            data = run(dict(data))
        if name == layout_metadata("critic") and layout is not None:
            data = layout(dict(data))
        return add_metadata(self, name, data)

    def attachment(self, create_time, log_time, name, media_type, data):
        if name == "program/critic.json" and program is not None:
            data = program(data)
        return add_attachment(self, create_time, log_time, name, media_type, data)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ChunkedMcapWriter, "add_metadata", metadata)
        patch.setattr(ChunkedMcapWriter, "add_attachment", attachment)
        yield


def _recording(path: Path, change=None, layout_change=None) -> Path:
    """A small real recording, its run record passed through ``change`` and the critic's layout
    record through ``layout_change`` (:func:`tampered_writes`)."""
    with tampered_writes(run=change, layout=layout_change):
        rec = Recorder(path, config={"task": {"dt": 0.01}}, seed=3)
        rec.add_step_stream("train", [FieldSpec("state", (7,)), FieldSpec("td_error")])
        rec.add_vector_stream("critic", DIM, mlp_layout("critic", 4, 0.5))
        rec.start()
        for s in range(20):
            rec.record_step("train", s, 0, s * 0.01, state=np.full(7, s * 0.1), td_error=0.1 * s)
        for s in (5, 10, 19):
            rec.record_vector("critic", s, 0, s * 0.01, np.full(DIM, s * 0.01, np.float32))
        rec.close()
    return path


def _set(key: str, value: str):
    def change(run: dict) -> dict:
        run[key] = value
        return run

    return change


def _drop(key: str):
    def change(run: dict) -> dict:
        run.pop(key)
        return run

    return change


def _deep(n: int) -> str:
    return '{"a":' * n + "1" + "}" * n


CASES = {
    "config nested 100,000 deep": (_set("config", _deep(100_000)), "nested deeper than"),
    "config nested just past the limit": (_set("config", _deep(MAX_DEPTH + 1)), "nested deeper than"),
    "an integer of 5,000 digits": (_set("config", '{"n": ' + "9" * 5000 + "}"), "5000 digits"),
    "config not JSON": (_set("config", "{'python': True}"), "config: not valid JSON"),
    "config a string": (_set("config", '"a string"'), "config: expected an object, got str"),
    "config a list": (_set("config", "[1, 2]"), "config: expected an object, got list"),
    "versions a number": (_set("versions", "3"), "versions: expected an object, got int"),
    "seed NaN": (_set("seed", "NaN"), "seed: expected an integer, got 'NaN'"),
    "seed 1e999": (_set("seed", "1e999"), "seed: expected an integer"),
    "no run id": (_drop("run_id"), "no 'run_id'"),
    "run id 10,000 characters": (_set("run_id", "x" * 10_000), "run_id: expected a name"),
    "vector length 1e999": (_set("vector_streams", '{"critic": 1e999}'), "vector stream 'critic': dim"),
    "vector length -5": (_set("vector_streams", '{"critic": -5}'), "from 1 to"),
    "vector length a string": (_set("vector_streams", '{"critic": "many"}'), "expected an integer"),
    "vector streams a list": (_set("vector_streams", '["critic"]'), "vector_streams: expected an object"),
    "step streams a list": (_set("step_streams", '["train"]'), "step_streams: expected an object"),
    "a field's shape negative": (
        _set("step_streams", '{"train": [{"name": "state", "shape": [-7], "dtype": "float64"}]}'),
        "shape: expected an integer from 1",
    ),
    "a field's shape 2**40": (
        _set("step_streams", '{"train": [{"name": "state", "shape": [1099511627776], "dtype": "float64"}]}'),
        "shape: expected an integer from 1",
    ),
    "a field's dtype not a type": (
        _set("step_streams", '{"train": [{"name": "state", "shape": [7], "dtype": "object"}]}'),
        "dtype must be one of",
    ),
    "a field without a name": (_set("step_streams", '{"train": [{"shape": [7]}]}'), "expected a name"),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_a_hostile_run_record_is_refused_in_one_line(case, tmp_path):
    change, message = CASES[case]
    path = _recording(tmp_path / "run.mcap", change)
    with pytest.raises(CorruptRecordingError, match="run metadata is malformed") as err:
        open_recording(path)
    text = str(err.value)
    assert str(path) in text and message in text and "\n" not in text


LAYOUTS = {
    "layout not JSON": (lambda d: {**d, "layout": "{not json"}, "layout of 'critic': not valid JSON"),
    "layout nested deep": (lambda d: {**d, "layout": _deep(10_000)}, "nested deeper than"),
    "layout a list": (lambda d: {**d, "layout": "[]"}, "layout of 'critic': expected an object"),
    "layout dim forged": (
        lambda d: {**d, "layout": json.dumps({**json.loads(d["layout"]), "dim": DIM + 1})},
        f"dim {DIM + 1} but the stream's vectors have {DIM} values",
    ),
    "no layout text": (lambda d: {"name": d["name"]}, "no 'layout'"),
}


@pytest.mark.parametrize("case", LAYOUTS, ids=list(LAYOUTS))
def test_a_hostile_layout_is_refused_in_one_line(case, tmp_path):
    change, message = LAYOUTS[case]
    path = _recording(tmp_path / "run.mcap", layout_change=change)
    with pytest.raises(CorruptRecordingError) as err:
        open_recording(path)
    assert message in str(err.value) and str(path) in str(err.value) and "\n" not in str(err.value)


def _mlp_change(**changes):
    def change(d: dict) -> dict:
        layout = json.loads(d["layout"])
        layout["mlp"].update(changes)
        return {**d, "layout": json.dumps(layout)}

    return change


MLPS = {
    "negative sizes": (_mlp_change(sizes=[10, -4, 1]), "sizes must be 2 or more widths"),
    "sizes that do not add up": (_mlp_change(sizes=[10, 5, 1]), f"make 61 weights, the vectors have {DIM}"),
    "sizes not numbers": (_mlp_change(sizes=["ten", 4, 1]), "does not describe an MLP"),
    "an unknown output activation": (_mlp_change(output_activation="softmax"), "output activation"),
    "an input scale of the wrong length": (_mlp_change(input_scale=[1.0, 2.0]), "input_scale must be 10"),
}


@pytest.mark.parametrize("case", MLPS, ids=list(MLPS))
def test_a_forged_mlp_layout_is_refused_by_the_cli_in_one_line(case, tmp_path, cli):
    """`landscape analyze` of a forged layout: exit 2, one line naming the problem, nothing written."""
    change, message = MLPS[case]
    path = _recording(tmp_path / "run.mcap", layout_change=change)
    before = sorted(p.name for p in tmp_path.iterdir())
    proc = cli("analyze", path, "-o", tmp_path / "out.rrd", "--no-progress")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


def test_the_cli_refuses_a_hostile_run_record_in_one_line(tmp_path, cli):
    """``inspect`` as a real process (the console script's own error handling), ``analyze`` in this
    process: no traceback, one line."""
    path = _recording(tmp_path / "run.mcap", _set("config", _deep(100_000)))
    command = [sys.executable, "-m", "landscape.cli", "inspect", str(path)]
    for proc in (subprocess.run(command, capture_output=True, text=True, timeout=120),
                 cli("analyze", path, "--no-progress")):  # fmt: skip
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, (proc.args, proc.stderr)
        (line,) = lines
        assert str(path) in line and "nested deeper than" in line


def test_parse_json_limits():
    assert parse_json('{"a": [1, 2.5, "x", null, true]}', "doc") == {"a": [1, 2.5, "x", None, True]}
    assert parse_json("9" * MAX_INT_DIGITS, "doc") == int("9" * MAX_INT_DIGITS)
    with pytest.raises(MetadataError, match="digits"):
        parse_json("9" * (MAX_INT_DIGITS + 1), "doc")
    assert parse_json(_deep(MAX_DEPTH - 1), "doc")
    with pytest.raises(MetadataError, match="doc: 11 bytes of JSON"):
        parse_json('{"a": "bc"}', "doc", max_bytes=10)


def test_an_honest_recording_still_opens(tmp_path):
    path = _recording(tmp_path / "run.mcap")
    with open_recording(path) as rec:
        assert rec.seed == 3 and rec.vector_streams == {"critic": DIM} and rec.layouts["critic"]["dim"] == DIM
        assert len(rec.scalars("train")["step"]) == 20


def _with_first_chunk(path: Path, chunk) -> Path:
    """``path`` with its first Chunk record replaced by ``chunk`` (an ``mcap.records.Chunk``)."""
    from mcap.data_stream import RecordBuilder

    from telemetry.scan import walk

    raw = path.read_bytes()
    with open(path, "rb") as f:
        first = walk(f, path).chunks[0]
    builder = RecordBuilder()
    chunk.write(builder)
    end = first.offset + 9 + first.length
    forged = path.with_name("forged.mcap")
    forged.write_bytes(raw[: first.offset] + builder.end() + raw[end:])
    return forged


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_a_compression_bomb_is_refused_before_it_is_inflated(compression, tmp_path, cli):
    """A chunk that says 100 bytes but whose frame inflates to 1 GiB: refused in one line, and the
    gigabyte is never allocated (the decompressor is held to the chunk's stated size)."""
    import resource

    import lz4.frame
    import zstandard
    from mcap.records import Chunk

    path = _recording(tmp_path / "run.mcap")
    zeros = b"\0" * 2**30
    data = zstandard.ZstdCompressor().compress(zeros) if compression == "zstd" else lz4.frame.compress(zeros)
    del zeros
    forged = _with_first_chunk(path, Chunk(compression, data, 0, 0, 0, 100))
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    done = cli("inspect", forged)
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert str(forged) in line and "the chunk says 100" in line
    grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_before) / 1024
    assert grew_mb < 500, f"{grew_mb:.0f} MB"
