"""``landscape watch``: live landscapes of a recording written by another process while it is watched.

The writer is a real subprocess (a CleanRL-style loop recorded by ``ActorCriticRecorder``, paced so
that the watcher sees the file grow); the watcher reads the real file as it grows. Third-party
checks: the finished recording through the ``mcap`` package's own reader, the live ``.rrd`` through
``rerun rrd verify`` and Rerun's own reader.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from analysis.grids import GridOptions
from analysis.live import FIRST_PLANE, due_rows, live_surface, plane_size
from analysis.run import AnalysisOptions
from landscape.views.analysis import SurfaceScale, surface_mesh, surface_width
from landscape.watch import WatchOptions, watch
from telemetry import open_recording
from telemetry.recording import RecordingWarning

#: The writer: a 3-state, 1-action actor-critic learning online (TD(0) critic, deterministic policy
#: gradient actor), recorded transition by transition; STEPS transitions, a checkpoint every 20,
#: an episode every 100, SLEEP seconds a transition so that the file grows for a few seconds.
WRITER = """
import sys, time
import numpy as np, torch
from gymnasium.spaces import Box
from agents import ActorCriticRecorder

path, steps, pause = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
torch.manual_seed(0)
actor = torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh())

class Critic(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    def forward(self, s, a):
        return self.net(torch.cat([s, a], dim=1))

critic = Critic()
opt_c = torch.optim.SGD(critic.parameters(), lr=0.02)
opt_a = torch.optim.SGD(actor.parameters(), lr=0.01)
rng = np.random.default_rng(0)
box = Box(-10.0, 10.0, (3,), np.float32)
with ActorCriticRecorder(path, actor=actor, critic=critic, observation_space=box,
                         action_space=Box(-1.0, 1.0, (1,), np.float32), objective="cost", gamma=0.9,
                         weights_every=20, rrd=False) as rec:
    s = rng.normal(size=3).astype(np.float32)
    for t in range(steps):
        with torch.no_grad():
            a = actor(torch.as_tensor(s)[None])[0].numpy() + rng.normal(0, 0.1, 1).astype(np.float32)
        s2 = (0.9 * s + 0.1 * a[0] + rng.normal(0, 0.05, 3)).astype(np.float32)
        cost = float(s @ s + 0.1 * a[0] ** 2)
        end = (t + 1) % 100 == 0
        S, A, S2 = (torch.as_tensor(x)[None] for x in (s, a, s2))
        with torch.no_grad():
            y = cost + 0.9 * critic(S2, actor(S2))[0, 0]
        q = critic(S, A)[0, 0]
        opt_c.zero_grad(); ((q - y) ** 2).backward(); opt_c.step()
        opt_a.zero_grad(); critic(S, actor(S))[0, 0].backward(); opt_a.step()
        rec.record(s, a, cost, s2, False, end, td_target=float(y), critic_value=float(q.detach()))
        s = rng.normal(size=3).astype(np.float32) if end else s2
        time.sleep(pause)
"""
STEPS, EVERY = 1600, 4  # 81 checkpoints; live surfaces at every 4th


def start_writer(tmp_path: Path, steps: int = STEPS, pause: float = 0.004) -> tuple[subprocess.Popen, Path]:
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    path = tmp_path / "run.mcap"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(steps), str(pause)], env=env)
    return proc, path


def live_options(**kw) -> WatchOptions:
    return WatchOptions(**{"every": EVERY, "resolution": 9, "samples": 128, "probes": 32, "poll": 0.1, **kw})


FINAL = AnalysisOptions(resolution=9, samples=128, probes=32, timeline=3)


def rrd_rows(path: Path, entity: str) -> dict[int, np.ndarray]:
    """The vertex positions logged at ``entity`` per ``step``, by Rerun's own reader."""
    from rerun.chunk import RrdReader

    out = {}
    for chunk in RrdReader(str(path)).store().stream().filter(content=entity, is_static=False):
        batch = chunk.to_record_batch()
        names = batch.schema.names
        column = next(n for n in names if n.endswith("vertex_positions"))
        for step, vertices in zip(batch.column("step").to_pylist(), batch.column(column).to_pylist()):
            out[int(step)] = np.asarray(
                vertices[0] if vertices and isinstance(vertices[0][0], list) else vertices
            )
    return out


def test_due_rows_and_planes():
    assert due_rows(20, 4).tolist() == [3, 7, 11, 15, 19]
    assert due_rows(20, 1).tolist() == list(range(FIRST_PLANE - 1, 20))
    assert [plane_size(m) for m in (3, 6, 7, 14, 15, 16, 31)] == [4, 4, 8, 8, 16, 16, 32]


@pytest.mark.slow
def test_watch_follows_a_recording_being_written(tmp_path: Path, cli):
    writer, path = start_writer(tmp_path)
    live_rrd = tmp_path / "run.watch.rrd"
    try:
        result = watch(
            path, live_options(writer_pid=writer.pid), FINAL, live_rrd=live_rrd, say=lambda _: None
        )
    finally:
        writer.wait(timeout=120)
    assert writer.returncode == 0 and result.ended == "is finished"
    with open_recording(path, salvage=False) as recording:  # finished and whole
        steps = recording.vector_timelines("critic")["step"]
        train = recording.scalars("train")
    due = set(steps[due_rows(len(steps), EVERY)].tolist()) | {int(steps[-1])}
    for network in ("critic", "actor"):
        seen = result.steps[network]
        assert set(seen) <= due and seen == sorted(seen) and seen[-1] == int(steps[-1])
    # surfaces appeared while the file was still being written, and each due one was drawn or skipped
    assert sum(result.live) >= 4
    assert len(result.steps["critic"]) + len(result.steps["actor"]) + result.skipped == 2 * len(due)
    # the live .rrd: whole by Rerun's own checker, a surface at each step the watcher drew
    verify = subprocess.run([_rerun(), "rrd", "verify", str(live_rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    for network in ("critic", "actor"):
        rows = rrd_rows(live_rrd, f"analysis/timeline/{network}/surface")
        assert sorted(rows) == result.steps[network]
        assert all(v.shape == (81, 3) for v in rows.values())
    # the live critic surface of row 7: on the PCA plane of exactly the first 8 checkpoints (numpy's
    # SVD here), and its loss at the checkpoint = the torch critic's own match loss on its window
    with open_recording(path) as recording:
        live = live_surface(recording, "critic", 7, EVERY, GridOptions(resolution=9), samples=10_000)
        _, weights = recording.vectors("critic")
    d = weights[:8].astype(np.float64) - weights[7]
    _, _, vt = np.linalg.svd(d - d.mean(axis=0), full_matrices=False)
    basis = live.landscape.plane.directions
    np.testing.assert_allclose(np.abs(basis @ vt[:2].T), np.eye(2), atol=1e-8)
    lo, hi = live.window
    assert lo == steps[3] + 1 and hi == steps[7]
    inside = (train["step"] >= lo) & (train["step"] <= hi)
    critic = _critic(weights[7])
    with torch.no_grad():
        q = critic(*(torch.as_tensor(train[f][inside], dtype=torch.float32) for f in ("state", "action")))[
            :, 0
        ]
    expected = float(((q.double() - torch.as_tensor(train["td_target"][inside])) ** 2).mean())
    assert live.landscape.checkpoint_values[0] == pytest.approx(expected, rel=1e-5)
    # the final analysis equals `landscape analyze` of the finished file with the same options
    offline = tmp_path / "offline.rrd"
    done = cli("analyze", path, "-o", offline, "--resolution", 9, "--samples", 128, "--probes", 32,
               "--timeline", 3, "--no-progress")  # fmt: skip
    assert done.returncode == 0, done.stderr
    ours, theirs = np.load(path.with_suffix(".analysis.npz")), np.load(offline.with_suffix(".npz"))
    assert sorted(ours.files) == sorted(theirs.files)
    for name in ours.files:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


class Critic(torch.nn.Module):
    """The writer's critic."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))

    def forward(self, s, a):
        return self.net(torch.cat([s, a], dim=1))


def _critic(vector: np.ndarray) -> torch.nn.Module:
    """The writer's critic with a recorded weight vector (its parameters in order)."""
    critic = Critic()
    torch.nn.utils.vector_to_parameters(torch.as_tensor(vector, dtype=torch.float32), critic.parameters())
    return critic


def _rerun() -> str:
    return shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _watch_command(path: Path, writer_pid: int, *more: str) -> list[str]:
    """`landscape watch` of ``path`` as its own process, with this module's live options."""
    return [sys.executable, "-m", "landscape", "watch", str(path), "--writer-pid", str(writer_pid),
            "--every", str(EVERY), "--live-resolution", "9", "--samples", "128", "--probes", "32",
            "--poll", "0.1", *more]  # fmt: skip


@pytest.mark.slow
def test_a_killed_watcher_harms_nothing_and_a_new_one_resumes(tmp_path: Path):
    writer, path = start_writer(tmp_path, steps=2400)
    first = subprocess.Popen(
        _watch_command(path, writer.pid, "--no-final"), stdout=subprocess.PIPE, text=True
    )
    try:
        for line in first.stdout:  # its first surface, then kill it mid-run
            if line.startswith("step "):
                break
        assert writer.poll() is None, "the writer finished before the watcher drew anything"
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=30)
        final = ["--timeline", "3", "--resolution", "9", "--force", "--no-progress"]
        second = subprocess.run(
            _watch_command(path, writer.pid, *final),
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        writer.wait(timeout=120)
    assert writer.returncode == 0
    assert second.returncode == 0, second.stderr
    # the recording is whole: our reader without salvage, and the mcap package's own
    with open(path, "rb") as f:
        counts = {}
        for _schema, channel, _message in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    with open_recording(path, salvage=False) as recording:
        assert recording.num_records("train") == 2400 == counts["/train"]
        steps = recording.vector_timelines("critic")["step"]
        # the new watcher's surfaces are those any watcher draws at those checkpoints
        rows = rrd_rows(path.with_suffix(".watch.rrd"), "analysis/timeline/critic/surface")
        assert len(rows) >= 3
        for step, vertices in rows.items():
            row = int(np.flatnonzero(steps == step)[0])
            land = live_surface(
                recording, "critic", row, EVERY, GridOptions(resolution=9), samples=128
            ).landscape
            scale = SurfaceScale.of(land.values, surface_width(land))
            mesh = surface_mesh(land.alphas, land.betas, land.values, scale)
            np.testing.assert_array_equal(
                vertices, np.stack(mesh.vertex_positions.as_arrow_array().to_pylist())
            )
    assert path.with_suffix(".analysis.npz").exists()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::telemetry.recording.RecordingWarning")
def test_a_torn_last_chunk_is_read_as_the_analyzer_reads_a_live_file(tmp_path: Path, cli):
    writer, path = start_writer(tmp_path, steps=800)
    writer.wait(timeout=120)
    with open(path, "rb") as f:  # the chunks as mcap's own reader lists them
        summary = make_reader(f).get_summary()
    (critic,) = (c.id for c in summary.channels.values() if c.topic == "/vectors/critic")
    chunks = [c for c in summary.chunk_indexes if critic in c.message_index_offsets]
    assert len(chunks) >= 2, "the writer flushed its checkpoints in one chunk"
    # cut through the last chunk of checkpoints halfway: no footer, a torn last chunk
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(path.read_bytes()[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2])
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    result = watch(torn, live_options(writer_pid=dead.pid), FINAL, live_rrd=tmp_path / "t.watch.rrd",
                   say=lambda _: None)  # fmt: skip
    assert result.ended == "has no footer and its writer is gone"
    with pytest.warns(RecordingWarning, match="no footer"), open_recording(torn) as recording:
        steps = recording.vector_timelines("critic")["step"]  # salvaged: the complete chunks only
        assert recording.lost_bytes > 0
    with open_recording(path) as whole:
        assert 4 <= len(steps) < len(whole.vector_timelines("critic")["step"])
    assert result.steps["critic"][-1] == int(steps[-1])
    offline = tmp_path / "offline.rrd"
    done = cli("analyze", torn, "-o", offline, "--resolution", 9, "--samples", 128, "--probes", 32,
               "--timeline", 3, "--no-progress")  # fmt: skip
    assert done.returncode == 0, done.stderr
    ours, theirs = np.load(torn.with_suffix(".analysis.npz")), np.load(offline.with_suffix(".npz"))
    for name in theirs.files:
        np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)


@pytest.mark.slow
def test_bad_input_is_refused_in_one_line(tmp_path: Path, cli):
    writer, path = start_writer(tmp_path, steps=200, pause=0.0)
    writer.wait(timeout=120)
    existing = path.with_suffix(".watch.rrd")
    existing.write_bytes(b"keep me")
    done = cli("watch", path, "--no-progress")
    assert done.returncode == 2 and "already exists" in done.stderr and len(done.stderr.splitlines()) == 1
    assert existing.read_bytes() == b"keep me"
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("hello, this is not a recording")
    done = cli("watch", not_mcap, "--no-progress")
    assert done.returncode == 2 and "not an MCAP file" in done.stderr and len(done.stderr.splitlines()) == 1
    not_mcap.write_text("hi")  # as short as a file whose writer has just created it: refused once stale
    done = cli("watch", not_mcap, "--stale-after", "0.3", "--poll", "0.1", "--no-progress")
    assert done.returncode == 2 and "notes.mcap" in done.stderr and len(done.stderr.splitlines()) == 1
    done = cli("watch", tmp_path / "never.mcap", "--stale-after", "0.3", "--poll", "0.1", "--no-progress")
    assert done.returncode == 2 and "never.mcap" in done.stderr and len(done.stderr.splitlines()) == 1
    done = cli("watch", path, "--no-rrd")
    assert done.returncode == 2 and "--spawn or --connect" in done.stderr
    done = cli("watch", path, "--connect", "nonsense", "--force")
    assert done.returncode == 2 and "--connect nonsense: invalid endpoint" in done.stderr
    assert len(done.stderr.splitlines()) == 1
    assert not path.with_suffix(".analysis.rrd").exists()


@pytest.mark.slow
def test_train_watch_leaves_the_live_surfaces_and_the_final_analysis(tmp_path: Path, cli):
    out = tmp_path / "runs"
    done = cli("train", "--variant", "target", "--episodes", 3, "--steps", 400, "--out", out, "--watch",
               "--no-progress", "--no-rrd")  # fmt: skip
    assert done.returncode == 0, done.stderr
    run = out / "target-seed0.mcap"
    log = run.with_suffix(".watch.log").read_text()
    assert "the recording is finished" in log and "waiting for the watcher" in done.stdout
    rows = rrd_rows(run.with_suffix(".watch.rrd"), "analysis/timeline/critic/surface")
    with open_recording(run, salvage=False) as recording:
        steps = recording.vector_timelines("critic")["step"]
    assert max(rows) == int(steps[-1])
    with np.load(run.with_suffix(".analysis.npz")) as final:
        assert len(final["timeline_critic_steps"]) == min(8, len(steps))  # watch's default --timeline 8


@pytest.mark.slow
def test_a_users_recorder_starts_its_watcher(tmp_path: Path):
    """``ActorCriticRecorder(watch=[...])``: the watcher runs beside the loop and, once the recording
    is closed, writes the final analysis; a bad ``watch`` value is refused before any file."""
    from gymnasium.spaces import Box

    from agents import ActorCriticRecorder

    torch.manual_seed(0)
    actor = torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh())
    critic = Critic()
    spaces = dict(
        observation_space=Box(-10.0, 10.0, (3,), np.float32), action_space=Box(-1.0, 1.0, (1,), np.float32)
    )
    with pytest.raises(TypeError, match="watch must be"):
        ActorCriticRecorder(tmp_path / "bad.mcap", actor=actor, critic=critic, objective="cost", gamma=0.9,
                            watch="--spawn", **spaces)  # fmt: skip
    assert not (tmp_path / "bad.mcap").exists()
    path = tmp_path / "mine.mcap"
    rng = np.random.default_rng(0)
    args = ["--every", "2", "--live-resolution", "5", "--resolution", "5", "--samples", "32", "--probes", "8",
            "--timeline", "2", "--poll", "0.1"]  # fmt: skip
    with ActorCriticRecorder(path, actor=actor, critic=critic, objective="cost", gamma=0.9, weights_every=10,
                             rrd=False, watch=args, **spaces) as rec:  # fmt: skip
        for t in range(120):
            with torch.no_grad():
                critic.net[0].bias += 0.01  # the networks move, so their trajectories have planes
                actor[0].bias += 0.01
            s = rng.normal(size=3).astype(np.float32)
            rec.record(s, np.zeros(1, np.float32), float(s @ s), s, False, (t + 1) % 40 == 0, td_target=0.0)
        watcher = rec.watcher
    assert watcher.wait(timeout=300) == 0, path.with_suffix(".watch.log").read_text()
    assert path.with_suffix(".analysis.npz").exists() and path.with_suffix(".watch.rrd").exists()


@pytest.mark.slow
def test_ctrl_c_ends_the_watch_with_its_live_rrd_whole(tmp_path: Path):
    writer, path = start_writer(tmp_path, steps=4000)
    watcher = subprocess.Popen(
        [sys.executable, "-m", "landscape", "watch", str(path), "--writer-pid", str(writer.pid), "--every",
         str(EVERY), "--live-resolution", "9", "--samples", "128", "--probes", "32", "--poll", "0.1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        for line in watcher.stdout:
            if line.startswith("step "):
                break
        watcher.send_signal(signal.SIGINT)
        _, err = watcher.communicate(timeout=120)
    finally:
        writer.kill()
        writer.wait()
    assert watcher.returncode == 130 and err.strip().splitlines()[-1] == "landscape watch: interrupted"
    verify = subprocess.run(
        [_rerun(), "rrd", "verify", str(path.with_suffix(".watch.rrd"))], capture_output=True
    )
    assert verify.returncode == 0, verify.stderr
    assert not path.with_suffix(".analysis.rrd").exists()  # no final analysis of an interrupted watch
