"""Telemetry: bit-exact round trips, third-party readers, crash salvage, bad input, backpressure."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import landscape.cli
from telemetry import (
    CorruptRecordingError,
    FieldSpec,
    ForeignRecordingError,
    NotARecordingError,
    Recorder,
    RecorderError,
    RecordingError,
    RecordingExistsError,
    RecordingNotFoundError,
    RecordingWarning,
    StreamNotFoundError,
    TruncatedRecordingError,
    UnsupportedVersionError,
    open_recording,
    recover_recording,
)
from telemetry.format import VECTOR_CHUNK_BYTES, sequence
from telemetry.scan import walk

RERUN = [sys.executable, "-m", "rerun"]
SPECIAL = np.array([np.nan, -0.0, 0.0, 5e-324, -2.2e-308, np.inf, -np.inf, 1.5])
SPECIAL32 = np.array([np.nan, -0.0, 1e-45, -1e-40, np.inf, 3.25], dtype=np.float32)
FIELDS = [
    FieldSpec("td_error"),
    FieldSpec("state", (7,)),
    FieldSpec("action", (3,), "float32"),
    FieldSpec("terminal", (), "bool"),
    FieldSpec("count", (), "int64"),
]


def _nan_with_payload():
    return np.frombuffer(np.uint64(0x7FF8DEADBEEF0001).tobytes(), dtype=np.float64)[0]


def _write_run(path: Path, steps=300, dim=50, weights_every=10, rrd=True, **kw):
    """A small run whose every value is a known function of the step; returns the values."""
    rng = np.random.default_rng(0)
    td = rng.normal(size=steps)
    td[: len(SPECIAL)] = SPECIAL
    td[len(SPECIAL)] = _nan_with_payload()
    state = rng.normal(size=(steps, 7))
    state[0, :] = [np.nan, -0.0, 5e-324, np.inf, -np.inf, 0.0, 1.0]
    action = rng.normal(size=(steps, 3)).astype(np.float32)
    action[0] = SPECIAL32[:3]
    terminal = rng.random(steps) < 0.3
    vectors = rng.normal(size=(steps, dim)).astype(np.float32)
    vectors[0, : len(SPECIAL32)] = SPECIAL32
    rec = Recorder(
        path,
        rrd_path=path.with_suffix(".rrd") if rrd else None,
        config={"lr": 1e-3, "layers": [64, 64]},
        seed=11,
        weights_every=weights_every,
        **kw,
    )
    with rec:
        rec.add_step_stream("train", FIELDS)
        rec.add_vector_stream("actor", dim, {"tensors": [{"name": "w", "shape": [dim]}]})
        rec.start()
        for s in range(steps):
            episode, sim_time = s // 100, (s % 100) * 0.01
            rec.record_step(
                "train",
                s,
                episode,
                sim_time,
                td_error=td[s],
                state=state[s],
                action=action[s],
                terminal=terminal[s],
                count=-s,
            )
            if rec.wants_vector(s, episode_end=(s % 100 == 99)):
                rec.record_vector("actor", s, episode, sim_time, vectors[s])
        rec.event("diverged", "loss is NaN", steps - 1, (steps - 1) // 100, 0.99)
    return dict(td=td, state=state, action=action, terminal=terminal, vectors=vectors, run_id=rec.run_id)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    values = _write_run(path)
    return path, values


def _bits(a):
    a = np.ascontiguousarray(a)
    return a.view(np.uint64 if a.dtype == np.float64 else np.uint32)


# --- Round trip ----------------------------------------------------------------------------------


def test_every_stream_round_trips_bit_exact(run):
    path, v = run
    with open_recording(path) as rec:
        s = rec.scalars("train")
        assert s["step"].tolist() == list(range(300))
        assert s["episode"].tolist() == [i // 100 for i in range(300)]
        np.testing.assert_array_equal(s["sim_time"], [(i % 100) * 0.01 for i in range(300)])
        np.testing.assert_array_equal(_bits(s["td_error"]), _bits(v["td"]))  # NaN payload, -0.0, denormals
        np.testing.assert_array_equal(_bits(s["state"]), _bits(v["state"]))
        assert s["action"].dtype == np.float32
        np.testing.assert_array_equal(_bits(s["action"]), _bits(v["action"]))
        np.testing.assert_array_equal(s["terminal"], v["terminal"])
        np.testing.assert_array_equal(s["count"], -np.arange(300))
        assert np.all(np.diff(s["wall_time"]) >= 0)
        steps, matrix = rec.vectors("actor")
        expected_steps = [i for i in range(300) if i % 10 == 0 or i % 100 == 99]
        assert steps.tolist() == expected_steps
        assert matrix.dtype == np.float32 and matrix.shape == (len(expected_steps), 50)
        np.testing.assert_array_equal(_bits(matrix), _bits(v["vectors"][expected_steps]))
        assert rec.events() == [
            dict(
                step=299,
                episode=2,
                sim_time=0.99,
                wall_time=rec.events()[0]["wall_time"],
                kind="diverged",
                message="loss is NaN",
            )
        ]
        assert rec.run_id == v["run_id"] and rec.seed == 11
        assert rec.config == {"lr": 1e-3, "layers": [64, 64]}
        assert json.loads(rec.attachment("config.json")) == rec.config
        assert rec.layouts["actor"] == {"dim": 50, "tensors": [{"name": "w", "shape": [50]}]}
        assert "numpy" in rec.metadata["versions"]
        assert not rec.salvaged


def test_vector_filters_stride_and_batches(run):
    path, v = run
    with open_recording(path) as rec:
        steps, m = rec.vectors("actor", steps=(100, 199))
        assert steps.tolist() == [100, 110, 120, 130, 140, 150, 160, 170, 180, 190, 199]
        steps, m = rec.vectors("actor", episodes=(2, 2), stride=3)
        assert steps.tolist() == [200, 230, 260, 290]
        np.testing.assert_array_equal(m, v["vectors"][[200, 230, 260, 290]])
        batches = list(rec.iter_vectors("actor", batch_size=7))
        assert [len(b[0]) for b in batches] == [7, 7, 7, 7, 5]
        all_steps, all_m = rec.vectors("actor")
        np.testing.assert_array_equal(np.concatenate([b[1] for b in batches]), all_m)
        assert rec.vector_timelines("actor")["episode"].tolist() == [int(s) // 100 for s in all_steps]


def test_step_streams_and_vectors_never_share_a_chunk(tmp_path):
    path = tmp_path / "every.mcap"
    _write_run(path, steps=3000, weights_every=1, rrd=False, block_rows=256)
    with open(path, "rb") as f:
        layout = walk(f, path)
    topics = {cid: channel.topic for cid, channel in layout.channels.items()}
    kinds = [{topics[c].startswith("/vectors/") for c in chunk.channels} for chunk in layout.chunks]
    assert len(layout.chunks) > 10
    assert all(len(k) == 1 for k in kinds)  # so reading scalars never decompresses weights


def test_vectorised_vector_records_equal_the_one_message_encoder():
    from telemetry.wire import encode_vector, vector_records

    rng = np.random.default_rng(2)
    matrix = rng.normal(size=(5, 300)).astype(np.float32)
    matrix[0, :6] = SPECIAL32
    steps, episodes = np.array([0, 7, 2**40, 9, 10], np.uint64), np.array([0, 1, 2, 3, 2**31], np.uint32)
    sim, wall = rng.random(5), 1.7e9 + rng.random(5)
    records = vector_records(steps, episodes, sim, wall, list(matrix))
    for i in range(5):
        expected = encode_vector(int(steps[i]), int(episodes[i]), sim[i], wall[i], matrix[i])
        assert records[i].tobytes() == expected


def test_sequence_is_the_step_modulo_2_to_the_32(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "late.mcap"
    steps = [2**32 - 1, 2**32, 2**32 + 5, 2**40 + 7]
    with Recorder(path, weights_every=1) as rec:
        rec.add_step_stream("train", [FieldSpec("x")])
        rec.add_vector_stream("w", 3)
        rec.start()
        for s in steps:
            rec.record_step("train", s, 0, 0.0, x=1.0)
            rec.record_vector("w", s, 0, 0.0, np.zeros(3, np.float32))
        rec.event("diverged", "late", steps[-1], 0, 0.0)
    sequences: dict[str, list[int]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            sequences.setdefault(channel.topic, []).append(message.sequence)
    expected = [s % 2**32 for s in steps]
    assert sequences == {"/train": expected, "/vectors/w": expected, "/events": expected[-1:]}
    assert [sequence(s) for s in steps] == expected
    assert sequence(np.array(steps, np.uint64)).tolist() == expected


# --- Third-party readers -------------------------------------------------------------------------


def test_third_party_read_with_only_mcap_and_protobuf(run):
    """Follows docs/recording-format.md: decode with the schemas stored in the file."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    path, v = run
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["rl_landscape.run"]["format_version"] == "1"
        classes = {}
        td, actor = [], []
        for schema, channel, message in reader.iter_messages(topics=["/train", "/vectors/actor"]):
            if schema.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            msg = classes[schema.id].FromString(message.data)
            if channel.topic == "/train":
                td.append(msg.td_error)
                assert list(msg.state) == pytest.approx(list(v["state"][msg.step]), nan_ok=True)
                assert msg.terminal == bool(v["terminal"][msg.step])
                assert msg.count == -msg.step
                assert msg.episode == msg.step // 100
            else:
                actor.append(np.array(msg.values, dtype=np.float32))
    np.testing.assert_array_equal(_bits(np.array(td)), _bits(v["td"]))
    assert len(actor) == 33
    np.testing.assert_array_equal(_bits(actor[0]), _bits(v["vectors"][0]))


def test_rerun_verifies_the_rrd_and_converts_the_mcap(run, tmp_path):
    path, _ = run
    out = subprocess.run(
        [*RERUN, "rrd", "verify", str(path.with_suffix(".rrd"))], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    converted = tmp_path / "converted.rrd"
    out = subprocess.run(
        [*RERUN, "mcap", "convert", str(path), "-o", str(converted)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert converted.stat().st_size > 1000
    stats = subprocess.run([*RERUN, "rrd", "stats", str(converted)], capture_output=True, text=True)
    assert stats.returncode == 0


def test_rrd_holds_the_vector_norms_not_the_raw_vectors_by_default(run):
    import rerun as rr

    path, _ = run
    store = rr.chunk.RrdReader(str(path.with_suffix(".rrd"))).store()
    names = {str(c.entity_path) for c in store.stream()}
    assert "/vectors/actor/norm" in names and "/vectors/actor" not in names
    import pyarrow as pa

    chunks = store.stream().filter(content="/vectors/actor/norm", is_static=False)
    batches = [c.to_record_batch() for c in chunks]
    table = pa.Table.from_batches(batches)
    scalars = next(n for n in table.column_names if "scalars" in n.lower())
    norms = dict(zip(table.column("step").to_pylist(), table.column(scalars).to_pylist()))
    with open_recording(path) as rec:
        steps, matrix = rec.vectors("actor")
    finite = np.isfinite(matrix).all(axis=1)
    expected = np.linalg.norm(matrix[finite].astype(np.float64), axis=1)
    np.testing.assert_allclose([norms[s][0] for s in steps[finite]], expected, rtol=1e-12)


def test_rrd_holds_the_raw_vectors_losslessly_when_asked(tmp_path):
    import rerun as rr

    path = tmp_path / "run.mcap"
    v = _write_run(path, rrd_vectors=True)
    reader = rr.chunk.RrdReader(str(path.with_suffix(".rrd")))
    store = reader.store()
    batches = [c.to_record_batch() for c in store.stream().filter(content="/vectors/actor", is_static=False)]
    import pyarrow as pa

    table = pa.Table.from_batches(batches)
    value_cols = [n for n in table.column_names if "values" in n]
    step_col = table.column("step").to_pylist()
    rows = {
        s: np.array(x, dtype=np.float32) for s, x in zip(step_col, table.column(value_cols[0]).to_pylist())
    }
    assert sorted(rows)[:3] == [0, 10, 20]
    np.testing.assert_array_equal(_bits(rows[0]), _bits(v["vectors"][0]))
    names = {str(c.entity_path) for c in store.stream()}
    assert {"/train/td_error", "/train/state", "/vectors/actor/norm"} <= names


_SINGLE_VECTOR_HANDOFFS = """
import sys
import numpy as np
from telemetry import FieldSpec, Recorder
rec = Recorder(
    sys.argv[1], rrd_path=sys.argv[1] + ".rrd", weights_every=1, flush_interval=0.0, rrd_vectors=True
)
rec.add_step_stream("train", [FieldSpec("x")])
rec.add_vector_stream("w", 5)
rec.start()
for s in range(3):  # flush_interval 0: every step hands off a block holding exactly one vector
    rec.record_vector("w", s, 0, 0.0, np.arange(5, dtype=np.float32) + s)
    rec.record_step("train", s, 0, 0.0, x=float(s))
rec.close()
"""


def test_single_vector_hand_offs_reach_the_rrd_intact(tmp_path):
    # A one-vector block is a view at an unaligned offset inside the MCAP records; the .rrd writer
    # must copy it (arrow aborts the whole process on unaligned float32 buffers). In a subprocess,
    # so that such an abort fails this test instead of killing the test run.
    import pyarrow as pa
    import rerun as rr

    path = tmp_path / "one.mcap"
    out = subprocess.run(
        [sys.executable, "-c", _SINGLE_VECTOR_HANDOFFS, str(path)], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    store = rr.chunk.RrdReader(str(path) + ".rrd").store()
    table = pa.Table.from_batches(
        [c.to_record_batch() for c in store.stream().filter(content="/vectors/w", is_static=False)]
    )
    values = next(n for n in table.column_names if "values" in n)
    rows = dict(zip(table.column("step").to_pylist(), table.column(values).to_pylist()))
    assert rows == {s: (np.arange(5) + s).tolist() for s in range(3)}
    with open_recording(path) as rec:
        steps, matrix = rec.vectors("w")
    assert steps.tolist() == [0, 1, 2] and matrix.tolist() == [(np.arange(5) + s).tolist() for s in range(3)]


# --- Crashes, interrupts and recovery ------------------------------------------------------------

_WRITER = textwrap.dedent(
    """
    import faulthandler, signal, sys, time, numpy as np
    from telemetry import Recorder, FieldSpec
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # stacks on demand, if it ever hangs
    # A process started in the background by a non-interactive shell (`pytest &`) inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler: ask for one, as a terminal has.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    rec = Recorder(sys.argv[1], rrd_path=sys.argv[1] + ".rrd", weights_every=50)
    rec.add_step_stream("train", [FieldSpec("x"), FieldSpec("state", (7,))])
    rec.add_vector_stream("w", 200)
    rec.start()
    rate = 2000.0
    t0 = time.monotonic()
    try:
        for s in range(10**9):
            while time.monotonic() - t0 < s / rate:
                time.sleep(0.0005)
            rec.record_step("train", s, s // 1000, 0.0, x=float(s), state=np.zeros(7))
            if rec.wants_vector(s):
                rec.record_vector("w", s, s // 1000, 0.0, np.full(200, s, np.float32))
            if s % 100 == 0:
                print(s, flush=True)
    finally:
        rec.close()
    """
)


def _start_writer(tmp_path: Path):
    script = tmp_path / "writer.py"
    script.write_text(_WRITER)
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path)],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "writer.err").open("w"),  # a file: a full stderr pipe could stall the writer
        text=True,
        env=env,
    )
    last, t0 = 0, time.monotonic()
    while last < 5000 and time.monotonic() - t0 < 60:  # ~2.5 s of recording, however slow the start
        line = proc.stdout.readline()
        if line:
            last = int(line)
    return proc, path, last


@pytest.mark.slow
def test_sigkill_loses_at_most_about_a_second_and_recovers(tmp_path):
    proc, path, last_printed = _start_writer(tmp_path)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with pytest.warns(RecordingWarning, match="no footer"), open_recording(path) as rec:
        assert rec.salvaged
        steps = rec.scalars("train")["step"]
        assert last_printed > 4000
        assert steps.max() >= last_printed - 1.5 * 2000  # ~1 s flush interval at 2000 steps/s
        np.testing.assert_array_equal(steps, np.arange(len(steps)))  # no holes
        assert len(rec.vectors("w")[0]) > 0
    with pytest.raises(TruncatedRecordingError):
        open_recording(path, salvage=False)
    fixed = tmp_path / "fixed.mcap"
    assert landscape.cli.main(["recover", str(path), "-o", str(fixed)]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(fixed) as rec:
            assert not rec.salvaged
            np.testing.assert_array_equal(rec.scalars("train")["step"], steps)
    from mcap.reader import make_reader

    with open(fixed, "rb") as f:  # a third-party reader agrees the file is complete and valid
        summary = make_reader(f, validate_crcs=True).get_summary()
        assert summary.statistics.message_count > len(steps)
    # The .rrd of the killed run is readable too (no footer: stream it).
    out = subprocess.run([*RERUN, "rrd", "stats", str(path) + ".rrd"], capture_output=True, text=True)
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_ctrl_c_finishes_both_files_cleanly(tmp_path):
    proc, path, _ = _start_writer(tmp_path)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)  # the writer's thread stacks go to its stderr
        time.sleep(1)
        with open(tmp_path / "writer.err", "a") as err:  # and each thread's signal masks
            for task in Path(f"/proc/{proc.pid}/task").glob("*"):
                lines = (task / "status").read_text().splitlines()
                err.write(
                    f"{task.name}: " + " ".join(x for x in lines if x.startswith(("Name", "Sig"))) + "\n"
                )
        proc.kill()
        proc.wait()
        pytest.fail(f"no exit 30 s after Ctrl-C; thread stacks:\n{(tmp_path / 'writer.err').read_text()}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(path) as rec:
            assert not rec.salvaged and len(rec.scalars("train")["step"]) > 4000
    out = subprocess.run([*RERUN, "rrd", "verify", str(path) + ".rrd"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


# --- Bad input ------------------------------------------------------------------------------------


def _flip_byte_in_first_chunk(src: Path, dst: Path):
    data = bytearray(src.read_bytes())
    with open(src, "rb") as f:
        chunk = walk(f, src).chunks[0]
    data[chunk.offset + 9 + chunk.length - 20] ^= 0x01
    dst.write_bytes(bytes(data))


def _foreign_mcap(path: Path):
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="someone else")
        sid = w.register_schema("std_msgs/String", "ros2msg", b"string data")
        cid = w.register_channel("/chatter", "cdr", sid)
        for i in range(10):
            w.add_message(cid, i, b"\x00\x01\x00\x00hello", i)
        w.finish()


def _newer_version(src: Path, dst: Path):
    data = src.read_bytes()
    needle = b"format_version\x01\x00\x00\x001"
    assert data.count(needle) >= 1
    dst.write_bytes(data.replace(needle, b"format_version\x01\x00\x00\x009"))


BAD_INPUTS = {
    "missing": (RecordingNotFoundError, "no such file", lambda p, src: p),
    "directory": (RecordingNotFoundError, "directory", lambda p, src: (p.mkdir(), p)[1]),
    "empty": (NotARecordingError, "empty", lambda p, src: (p.write_bytes(b""), p)[1]),
    "random": (NotARecordingError, "not an MCAP", lambda p, src: (p.write_bytes(os.urandom(5000)), p)[1]),
    "truncated-header": (
        CorruptRecordingError,
        "truncated",
        lambda p, src: (p.write_bytes(src.read_bytes()[:60]), p)[1],
    ),
    "flipped": (CorruptRecordingError, "damaged", lambda p, src: (_flip_byte_in_first_chunk(src, p), p)[1]),
    "foreign": (ForeignRecordingError, "not an rl-landscape", lambda p, src: (_foreign_mcap(p), p)[1]),
    "newer": (UnsupportedVersionError, "newer", lambda p, src: (_newer_version(src, p), p)[1]),
}


@pytest.mark.parametrize("kind", sorted(BAD_INPUTS))
def test_bad_recordings_raise_a_recording_error_naming_the_file(kind, run, tmp_path):
    error, text, make = BAD_INPUTS[kind]
    path = make(tmp_path / f"bad-{kind}.mcap", run[0])
    with pytest.raises(error, match=text) as info, open_recording(path) as rec:
        rec.verify()
        rec.scalars("train")
    assert isinstance(info.value, RecordingError)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("kind", sorted(BAD_INPUTS))
def test_bad_recordings_give_one_line_and_exit_2_from_the_cli(kind, run, tmp_path, cli):
    _, text, make = BAD_INPUTS[kind]
    path = make(tmp_path / f"bad-{kind}.mcap", run[0])
    for args in (["inspect", str(path)], ["recover", str(path), "-o", str(tmp_path / "out.mcap")]):
        out = cli(*args)
        if kind == "flipped" and args[0] == "recover":
            assert out.returncode == 0  # recovery drops the damaged chunk and keeps the rest
            assert "dropped 1 damaged" in out.stdout
            continue
        assert out.returncode == 2, (args, out.stdout, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in out.stderr
        assert str(path) in lines[0] and text.lower() in lines[0].lower()


def test_truncated_recording_salvages_in_python_and_exits_2_in_inspect(tmp_path, cli):
    whole = tmp_path / "whole.mcap"
    _write_run(whole, steps=3000, rrd=False, block_rows=256)
    data = whole.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: len(data) * 2 // 3])
    with pytest.warns(RecordingWarning) as caught, open_recording(path) as rec:
        n = len(rec.scalars("train")["step"])
    assert len(caught) == 1 and 256 <= n < 3000
    out = cli("inspect", str(path))
    assert out.returncode == 2 and "no footer" in out.stderr and "Traceback" not in out.stderr


def test_a_warning_about_a_damaged_recording_is_one_readable_line(tmp_path, cli):
    whole = tmp_path / "whole.mcap"
    _write_run(whole, steps=3000, rrd=False, block_rows=256)
    path = tmp_path / "cut.mcap"
    path.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    out = cli("analyze", path, "-o", tmp_path / "cut.analysis.rrd", "--no-progress")
    lines = out.stderr.strip().splitlines()
    assert lines[0] == f"landscape analyze: warning: {path}: " + lines[0].split(f"{path}: ", 1)[1]
    assert "no footer" in lines[0]
    assert all(line.startswith("landscape analyze: ") for line in lines), lines  # no source lines


MISSING = {  # lookup -> (what it names, a name it must list as existing)
    "scalars": (lambda rec: rec.scalars("nope"), "step stream", "train"),
    "vectors": (lambda rec: rec.vectors("nope"), "vector stream", "actor"),
    "iter_vectors": (lambda rec: next(rec.iter_vectors("nope")), "vector stream", "actor"),
    "vector_timelines": (lambda rec: rec.vector_timelines("nope"), "vector stream", "actor"),
    "attachment": (lambda rec: rec.attachment("nope"), "attachment", "config.json"),
    "topic": (lambda rec: rec._channel_id("nope"), "topic", "/vectors/actor"),
}


@pytest.mark.parametrize("lookup", sorted(MISSING))
def test_missing_streams_raise_stream_not_found_naming_what_exists(lookup, run):
    get, kind, existing = MISSING[lookup]
    with open_recording(run[0]) as rec, pytest.raises(StreamNotFoundError) as info:
        get(rec)
    error = info.value
    assert isinstance(error, RecordingError) and not isinstance(error, KeyError)
    assert (error.kind, error.name, error.path) == (kind, "nope", run[0])
    assert existing in error.available
    assert str(error).startswith(f"{run[0]}: no {kind} 'nope'") and repr(existing) in str(error)


def test_bad_chunks_is_on_every_recording(run, tmp_path):
    with open_recording(run[0]) as rec:
        assert not rec.salvaged and rec.bad_chunks == 0 and rec.lost_bytes == 0
    whole = tmp_path / "whole.mcap"
    _write_run(whole, steps=3000, rrd=False, block_rows=256)
    with open(whole, "rb") as f:
        chunks = walk(f, whole).chunks
    data = bytearray(whole.read_bytes())
    data[chunks[1].offset + 9 + chunks[1].length - 20] ^= 0x01
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[: len(data) * 2 // 3]))
    with pytest.warns(RecordingWarning, match="skipped 1 that fail their CRC"), open_recording(cut) as rec:
        assert rec.salvaged and rec.bad_chunks == 1 and rec.lost_bytes > 0
        with pytest.raises(StreamNotFoundError, match="'actor'"):
            rec.vectors("nope")
    report = recover_recording(cut, tmp_path / "fixed.mcap")
    assert report.chunks_dropped == 1 and report.bytes_lost > 0
    with open_recording(tmp_path / "fixed.mcap") as rec:
        assert not rec.salvaged and rec.bad_chunks == 0


def test_recover_streams_a_large_recording_in_the_documented_format(tmp_path):
    """Tens of MB of vectors, cut short: recovery holds about one chunk at a time, writes vector
    chunks uncompressed and step and event chunks with zstd, and mcap's reader checks every CRC."""
    import shutil
    import tracemalloc

    from mcap.reader import make_reader

    from telemetry.wire import decode_vector_head

    dim, count = 10_000, 1200  # 48 MB of float32 vectors: about a dozen 4 MB vector chunks
    whole, broken, fixed = tmp_path / "whole.mcap", tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    row = np.arange(dim, dtype=np.float32)
    with Recorder(whole, weights_every=1, block_rows=256) as rec:
        rec.add_step_stream("train", [FieldSpec("x"), FieldSpec("state", (7,))])
        rec.add_vector_stream("actor", dim)
        rec.start()
        for s in range(count):
            rec.record_step("train", s, s // 100, 0.0, x=float(s), state=np.full(7, s))
            rec.record_vector("actor", s, s // 100, 0.0, row + s)
            if s == 10:
                rec.event("diverged", "early", s, 0, 0.0)
    shutil.copy(whole, broken)
    os.truncate(broken, broken.stat().st_size * 9 // 10)  # cut inside a chunk: no summary, no footer
    size = broken.stat().st_size
    assert size > 10 * VECTOR_CHUNK_BYTES

    tracemalloc.start()
    try:
        report = recover_recording(broken, fixed)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    print(f"recovering {size / 1e6:.1f} MB: peak traced memory {peak / 1e6:.1f} MB")
    # One chunk read and one writable copy of its records (~4 MB each); buffering the file would take
    # ten times more.
    assert peak < 3 * VECTOR_CHUNK_BYTES < size / 3
    assert report.chunks_dropped == 0 and report.bytes_lost > 0 and report.chunks_kept > 10

    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {cid: channel.topic for cid, channel in summary.channels.items()}
    compression: dict[str, set[str]] = {}
    for index in summary.chunk_indexes:
        (cid,) = index.message_index_offsets  # one channel per chunk
        compression.setdefault(topics[cid], set()).add(index.compression)
    assert compression == {"/train": {"zstd"}, "/vectors/actor": {""}, "/events": {"zstd"}}
    assert len(summary.chunk_indexes) == report.chunks_kept  # one output chunk per input chunk

    counts: dict[str, int] = {}
    with open(fixed, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/vectors/actor":
                assert message.sequence == sequence(decode_vector_head(message.data)[0])
    assert sum(counts.values()) == report.messages == summary.statistics.message_count
    with pytest.warns(RecordingWarning), open_recording(broken) as salvaged, open_recording(fixed) as rec:
        assert counts == {t: n for t, n in salvaged.message_counts().items() if n}
        np.testing.assert_array_equal(rec.scalars("train")["x"], salvaged.scalars("train")["x"])
        batches = zip(rec.iter_vectors("actor"), salvaged.iter_vectors("actor"), strict=True)
        for (steps, matrix), (steps0, matrix0) in batches:
            np.testing.assert_array_equal(steps, steps0)
            np.testing.assert_array_equal(matrix, matrix0)
        assert rec.events() == salvaged.events() and json.loads(rec.attachment("config.json")) == {}
        assert rec.metadata == salvaged.metadata and not rec.salvaged


def test_nothing_is_overwritten_without_being_asked(run, tmp_path, cli):
    path = tmp_path / "exists.mcap"
    path.write_bytes(b"precious")
    rec = Recorder(path)
    rec.add_step_stream("train", [FieldSpec("x")])
    with pytest.raises(RecordingExistsError, match="refusing to overwrite"):
        rec.start()
    assert path.read_bytes() == b"precious"
    rrd_exists = tmp_path / "b.rrd"
    rrd_exists.write_bytes(b"old rrd")
    rec = Recorder(tmp_path / "b.mcap", rrd_path=rrd_exists)
    rec.add_step_stream("train", [FieldSpec("x")])
    with pytest.raises(RecordingExistsError):
        rec.start()
    assert rrd_exists.read_bytes() == b"old rrd" and not (tmp_path / "b.mcap").exists()
    with pytest.raises(RecordingExistsError):
        recover_recording(run[0], path)
    assert path.read_bytes() == b"precious"
    with pytest.raises(RecordingExistsError, match="input"):
        recover_recording(run[0], run[0], overwrite=True)
    out = cli("recover", str(run[0]), "-o", str(path))
    assert out.returncode == 2 and path.read_bytes() == b"precious"
    assert landscape.cli.main(["recover", str(run[0]), "-o", str(path), "--force"]) == 0
    with open_recording(path) as rec:
        assert len(rec.scalars("train")["step"]) == 300


# --- Threads: backpressure and writer failures ----------------------------------------------------


def test_a_slow_writer_makes_the_producer_wait_and_loses_nothing(tmp_path, monkeypatch):
    from telemetry import sinks

    original = sinks.McapSink.write

    def slow_write(self, batch):
        time.sleep(0.05)
        original(self, batch)

    monkeypatch.setattr(sinks.McapSink, "write", slow_write)
    path = tmp_path / "slow.mcap"
    rec = Recorder(path, block_rows=16, queue_blocks=1)
    rec.add_step_stream("train", [FieldSpec("x")])
    rec.start()
    for s in range(16 * 30):
        rec.record_step("train", s, 0, 0.0, x=float(s))
    rec.close()
    assert rec.producer_wait_s > 0.5  # 30 blocks × 50 ms through a queue of one
    with open_recording(path) as r:
        np.testing.assert_array_equal(r.scalars("train")["x"], np.arange(16 * 30, dtype=float))


def test_a_writer_failure_surfaces_in_the_producer(tmp_path, monkeypatch):
    from telemetry import sinks

    def broken_write(self, batch):
        raise OSError("No space left on device")

    monkeypatch.setattr(sinks.McapSink, "write", broken_write)
    rec = Recorder(tmp_path / "full.mcap", block_rows=8)
    rec.add_step_stream("train", [FieldSpec("x")])
    rec.start()
    with pytest.raises(RecorderError, match="No space left on device"):
        for s in range(10_000):
            rec.record_step("train", s, 0, 0.0, x=1.0)
            time.sleep(0.0001)
    with pytest.raises(RecorderError):
        rec.close()


def test_missing_fields_are_refused(tmp_path):
    rec = Recorder(tmp_path / "f.mcap")
    rec.add_step_stream("train", [FieldSpec("x"), FieldSpec("y")])
    rec.start()
    with pytest.raises(ValueError, match="missing"):
        rec.record_step("train", 0, 0, 0.0, x=1.0)
    rec.close()


def test_attachments_declared_before_start_are_written_with_the_metadata(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "att.mcap"
    rec = Recorder(path, config={"a": 1})
    rec.add_step_stream("s", [FieldSpec("x")])
    rec.add_attachment("program/actor.json", "application/json", b'{"ops": []}')
    with pytest.raises(ValueError, match="taken"):
        rec.add_attachment("config.json", "application/json", b"{}")
    rec.start()
    with pytest.raises(RuntimeError, match="before start"):
        rec.add_attachment("late.json", "application/json", b"{}")
    rec.record_step("s", 0, 0, 0.0, x=1.0)
    rec.close()
    with open_recording(path) as r:
        assert r.attachment("program/actor.json") == b'{"ops": []}'
    with open(path, "rb") as f:  # a third-party reader sees it too
        names = {a.name: a.media_type for a in make_reader(f).iter_attachments()}
    assert names == {"config.json": "application/json", "program/actor.json": "application/json"}


# --- The .rrd's layout ---------------------------------------------------------------------------


def _rrd_column(path: Path, entity: str, column: str, static: bool | None = None) -> list:
    """Every value of one component column of ``entity`` in a .rrd, in chunk order."""
    import rerun as rr

    store = rr.chunk.RrdReader(str(path)).store()
    chunks = [c for c in store.stream().filter(content=entity) if static is None or c.is_static == static]
    return [v for c in chunks for v in c.to_record_batch().column(column).to_pylist()]


def _rrd_view_names(path: Path) -> set[str]:
    """The names of the views of the blueprint embedded in a .rrd."""
    import rerun as rr

    reader = rr.chunk.RrdReader(str(path))
    store = reader.store(store=reader.blueprints()[0])
    column = "ViewBlueprint:display_name"
    batches = [c.to_record_batch() for c in store.stream() if str(c.entity_path).startswith("/view/")]
    return {
        n for b in batches if column in b.schema.names for row in b.column(column).to_pylist() for n in row
    }


def _tabs(bp) -> dict:
    """Tab name → the views under it (depth first) of a blueprint built in Python."""
    import rerun.blueprint as rrb

    def views(item):
        if isinstance(item, rrb.View):
            return [item]
        return [v for child in item.contents for v in views(child)]

    return {tab.name: views(tab) for tab in bp.root_container.contents}


def test_default_layout_groups_fields_by_stream_and_shows_the_whole_run(tmp_path):
    from telemetry.rerun_sink import blueprint

    rec = Recorder(tmp_path / "d.mcap")
    rec.add_step_stream("train", FIELDS)
    rec.add_vector_stream("actor", 5)
    rec.add_vector_stream("critic", 5)
    tabs = _tabs(blueprint(rec._run_spec()))
    assert list(tabs) == ["Training", "Run"]  # every field is plotted: no "Other fields" tab
    training = tabs["Training"]
    assert [v.name for v in training] == [f.name for f in FIELDS] + ["Vector norms ‖v‖"]
    assert training[1].contents == ["+ /train/state"]  # an array is one plot of its elements
    assert training[-1].contents == ["+ /vectors/actor/norm", "+ /vectors/critic/norm"]
    for view in training:  # x axis: the whole run, not the viewer's window around the time cursor
        view_range = view.properties["TimeAxis"].view_range.as_arrow_array().to_pylist()
        assert view_range == [{"start": None, "end": None}]  # both ends unbounded


def _views_run(path: Path, views, steps: int = 300) -> np.ndarray:
    rng = np.random.default_rng(3)
    state = rng.normal(size=(steps, 7))
    rec = Recorder(path, rrd_path=path.with_suffix(".rrd"), views=views, block_rows=100, weights_every=50)
    with rec:
        rec.add_step_stream("train", [FieldSpec("state", (7,)), FieldSpec("u", (2,)), FieldSpec("loss")])
        rec.add_vector_stream("w", 4)
        rec.start()
        for s in range(steps):
            rec.record_step(
                "train", s, s // 100, 0.1 * s, state=state[s], u=np.clip(state[s, :2], -1, 1), loss=s
            )
            if rec.wants_vector(s):
                rec.record_vector("w", s, s // 100, 0.1 * s, np.ones(4, np.float32))
    return state


def test_producer_layout_reaches_the_rrd_parts_lines_names_and_views(tmp_path):
    from telemetry.layout import Plot, PlotRow, RunViews

    views = RunViews(
        rows=(
            PlotRow(
                "State",
                (Plot("Head a", ("train/state/a",)), Plot("Tail b", ("train/state/b",))),
            ),
            PlotRow("Control", (Plot("Input u, limit ±1", ("train/u",), (("+1", 1.0), ("-1", -1.0))),)),
        ),
        parts={"train/state": {"a": (0, 4), "b": (4, 7)}},
        names={"train/state/a": ("a0", "a1", "a2", "a3"), "train/u": ("left", "right")},
    )
    path = tmp_path / "v.mcap"
    state = _views_run(path, views)
    rrd = path.with_suffix(".rrd")
    out = subprocess.run([*RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    import rerun as rr

    names = {str(c.entity_path) for c in rr.chunk.RrdReader(str(rrd)).store().stream()}
    assert {"/train/state/a", "/train/state/b", "/lines/train/u"} <= names and "/train/state" not in names
    head = np.array(_rrd_column(rrd, "/train/state/a", "Scalars:scalars", static=False))
    np.testing.assert_array_equal(head, state[:, :4])  # a part holds exactly its elements
    assert _rrd_column(rrd, "/train/state/a", "SeriesLines:names", static=True) == [["a0", "a1", "a2", "a3"]]
    assert _rrd_column(rrd, "/train/state/b", "SeriesLines:names", static=True) == [
        ["state[4]", "state[5]", "state[6]"]
    ]
    # The limit lines: at the first and last step of each of the three hand-offs, so over the run.
    import pyarrow as pa

    store = rr.chunk.RrdReader(str(rrd)).store()
    lines = pa.Table.from_batches(
        [c.to_record_batch() for c in store.stream().filter(content="/lines/train/u", is_static=False)]
    )
    steps = lines.column("step").to_pylist()
    assert min(steps) == 0 and max(steps) == 299
    assert all(v == [1.0, -1.0] for v in lines.column("Scalars:scalars").to_pylist())
    assert _rrd_column(rrd, "/lines/train/u", "SeriesLines:names", static=True) == [["+1", "-1"]]
    # The blueprint in the file: the producer's plots, then what they leave out (loss, the norm).
    assert {"Head a", "Tail b", "Input u, limit ±1", "train/loss", "vectors/w/norm"} <= _rrd_view_names(rrd)


def test_bad_views_are_refused_before_any_file_exists(tmp_path):
    from telemetry.layout import Plot, PlotRow, RunViews

    def row(*entities):
        return (PlotRow("r", (Plot("p", entities),)),)

    bad = {
        "not in the run": RunViews(row("train/nope")),
        "array field": RunViews(row("train/loss"), parts={"train/loss": {"a": (0, 1)}}),
        "start < stop": RunViews(row("train/u"), parts={"train/state": {"a": (3, 9)}}),
        "names": RunViews(row("train/u"), names={"train/u": ("only one",)}),
        "parts of": RunViews(row("train/state"), parts={"train/state": {"a": (0, 3)}, "x/y": {"b": (0, 1)}}),
    }
    for message, views in bad.items():
        path = tmp_path / f"{len(message)}.mcap"
        with pytest.raises(ValueError, match=message):
            _views_run(path, views, steps=3)
        assert not path.exists() and not path.with_suffix(".rrd").exists()


# --- Selections that skip chunks by their index ----------------------------------------------------


def _train_indexes(path: Path) -> list[tuple[int, int]]:
    """(offset, body length) of each MessageIndex record of the ``train`` channel."""
    with open(path, "rb") as f:
        layout = walk(f, path)
    cid = next(c for c, ch in layout.channels.items() if ch.topic == "/train")
    out, data = [], path.read_bytes()
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = data[pos], int.from_bytes(data[pos + 1 : pos + 9], "little")
        if opcode == 0x07 and int.from_bytes(data[pos + 9 : pos + 11], "little") == cid:
            out.append((pos, length))
        pos += 9 + length
    return out


@pytest.mark.parametrize("forgery", ["entries length", "one more entry"])
def test_a_forged_index_count_never_shifts_the_rows_taken(tmp_path, forgery):
    """A selection skips the chunks that hold none of its rows by the counts their message indexes
    state; a count that is not the chunk's own is either not trusted (its stated length disagrees)
    or caught (the chunk's size disagrees, so it is read and its records counted): the rows taken
    are the recorded ones, or the file is refused, never other rows."""
    path = tmp_path / "run.mcap"
    values = _write_run(path, steps=3000, rrd=False, block_rows=500)
    indexes = _train_indexes(path)
    assert len(indexes) >= 4
    pos, length = indexes[0]
    data = bytearray(path.read_bytes())
    if forgery == "entries length":  # the entries' length says one more entry than the record holds
        entries = int.from_bytes(data[pos + 11 : pos + 15], "little")
        data[pos + 11 : pos + 15] = (entries + 16).to_bytes(4, "little")
    else:  # one more (log time, offset) entry, both lengths raised to match
        data[pos + 1 : pos + 9] = (length + 16).to_bytes(8, "little")
        entries = int.from_bytes(data[pos + 11 : pos + 15], "little")
        data[pos + 11 : pos + 15] = (entries + 16).to_bytes(4, "little")
        data[pos + 9 + length : pos + 9 + length] = bytes(16)
    forged = tmp_path / "forged.mcap"
    forged.write_bytes(bytes(data))
    rows = np.array([0, 1499, 2999])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            with open_recording(forged) as recording:
                taken = recording.take("train", rows)
        except CorruptRecordingError as exc:
            assert "index says" in str(exc) or "records" in str(exc)
            return
    np.testing.assert_array_equal(taken["count"], -rows)
    np.testing.assert_array_equal(_bits(taken["td_error"]), _bits(values["td"][rows]))
