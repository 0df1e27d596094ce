"""``landscape watch``: follow a recording while it is written, and log its landscapes as they move.

Each time the file grows, the watcher reads it as the analyzer reads a live file (complete chunks;
:mod:`telemetry.recording`), and for every network's newest due checkpoint
(:func:`analysis.live.due_rows`) computes the live surface (:mod:`analysis.live`) and logs it, with
its indices, the run's per-episode TD and totals and its own lag, to a viewer and/or an ``.rrd``, on
the ``step`` timeline under the offline ``--timeline`` analysis's entities. When it falls behind it
skips to the newest due checkpoint and says so. It only ever reads the recording. When the recording
is finished (its footer written) it writes the final analysis as ``landscape analyze`` does.
"""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr

from analysis import budgets
from analysis.errors import AnalysisError
from analysis.grids import GridOptions
from analysis.live import FIRST_PLANE, LiveSurface, arrived, due_rows, last_train_step, live_surface
from analysis.recorded import EPISODE_STREAM
from analysis.run import AnalysisOptions, RunAnalysis, run_label
from landscape.analyze import ANALYSIS_ROOT, analyse_file, analysis_outputs
from landscape.views import watch as watch_views
from telemetry import open_recording
from telemetry.errors import CorruptRecordingError, NotARecordingError, RecordingError, RecordingNotFoundError
from telemetry.files import refuse_existing
from telemetry.format import APPLICATION_ID, vector_topic
from telemetry.recording import RecordingWarning
from telemetry.scan import walk

#: Checkpoints between live surfaces (the trainer records about 250 per run).
DEFAULT_EVERY = 8
#: Live surfaces a watcher computes at most for what was recorded before it started (a restarted
#: watcher catches up on these, spread over the run so far, then follows).
CATCH_UP = 12
#: An MCAP file's opening magic bytes: a shorter file may be one whose writer has just created it.
_MAGIC_BYTES = 8
#: Without a writer to ask, a recording that has not grown for this long (s) is taken as abandoned.
DEFAULT_STALE_AFTER = 600.0


@dataclass(frozen=True)
class WatchOptions:
    """How ``landscape watch`` follows a recording.

    Attributes:
        every: a live surface at every ``every``-th recorded checkpoint of each network.
        resolution, samples, probes: the live surfaces' grid and sample counts.
        poll: seconds between looks at the file.
        writer_pid: the writing process: when it is gone the watcher reads the file one last time
            and ends (its writer can no longer finish it). None: see ``stale_after``.
        stale_after: with no ``writer_pid``, a recording that has not grown for this many seconds
            ends the watch as if its writer had gone.
        final: write the final analysis (``landscape analyze``'s outputs) when the recording ends.
        catch_up: live surfaces at most for what was recorded before the watcher started.
    """

    every: int = DEFAULT_EVERY
    resolution: int | tuple[int, int] = 31
    samples: int = 1024
    probes: int = 128
    poll: float = 1.0
    writer_pid: int | None = None
    stale_after: float = DEFAULT_STALE_AFTER
    final: bool = True
    catch_up: int = CATCH_UP


@dataclass
class WatchResult:
    """What a watch did: the steps of each network's live surfaces, the due surfaces it skipped,
    the lag of each logged surface behind the newest recorded checkpoint (in checkpoints and in
    seconds since that checkpoint was recorded), which surfaces were drawn while the file was still
    written and which of what was recorded before the watcher's first look, how it ended and its
    final analysis."""

    def following(self, values: list) -> list:
        """``values`` (one per surface) of the surfaces drawn after the first look."""
        return [v for v, old in zip(values, self.catching_up) if not old]

    steps: dict[str, list[int]] = field(default_factory=lambda: {"critic": [], "actor": []})
    skipped: int = 0
    lag_checkpoints: list[int] = field(default_factory=list)
    lag_seconds: list[float] = field(default_factory=list)
    live: list[bool] = field(default_factory=list)  # per surface: drawn while the file was unfinished
    catching_up: list[bool] = field(default_factory=list)  # per surface: of what was there at the first look
    ended: str = ""
    analysis: RunAnalysis | None = None
    final_path: Path | None = None


def watch_outputs(
    mcap: Path, live_rrd: Path | None, out: Path | None, final: bool, force: bool
) -> Path | None:
    """Refuse, before any work, an existing live ``.rrd`` or final output unless ``force``; returns
    the final analysis's ``.rrd`` (None without ``final``)."""
    if live_rrd is not None:
        refuse_existing(live_rrd, force)
    return analysis_outputs(mcap, out, force) if final else None


def _writer_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: it exists
        return True
    with contextlib.suppress(ChildProcessError, OSError):  # our own child that has exited: a zombie
        done, _ = os.waitpid(pid, os.WNOHANG)
        if done == pid:
            return False
    return True


class _Follower:
    """The watch's state between looks at the file: the last row computed per network, the
    episodes already logged, and the stream it logs to."""

    def __init__(self, mcap: Path, options: WatchOptions, analysis: AnalysisOptions, sinks, say) -> None:
        self.mcap, self.options, self.analysis, self.sinks, self.say = mcap, options, analysis, sinks, say
        self.done = {"critic": -1, "actor": -1}
        self.episodes_logged = 0
        self.rec: rr.RecordingStream | None = None
        self.run_id = ""
        self.result = WatchResult()
        self.first_look = True
        self.verified: dict = {}  # the chunks found whole, not checked again at the next look

    def _stream(self, recording) -> rr.RecordingStream:
        app = recording.metadata.get("application_id", APPLICATION_ID)
        # its own recording: the final analysis (the training run's id) has its own timeline surfaces
        rec = rr.RecordingStream(app, recording_id=f"{recording.run_id}-watch")
        rec.set_sinks(
            *self.sinks, default_blueprint=watch_views.watch_blueprint(ANALYSIS_ROOT, run_label(recording))
        )
        return rec

    def worth_a_look(self) -> bool:
        """Whether a full read may find something new: the first look, a finished file, or a new due
        checkpoint of a network by the chunks' message indexes (read without decompressing)."""
        if self.rec is None:
            return True
        try:
            with open(self.mcap, "rb") as f:
                layout = walk(f, self.mcap)
        except FileNotFoundError:  # gone since it was seen: the next look says so
            return True
        if layout.complete:
            return True
        ids = {channel.topic: cid for cid, channel in layout.channels.items()}
        for network, stream in (("critic", self.analysis.critic), ("actor", "actor")):
            cid = ids.get(vector_topic(stream))
            count = sum(chunk.counts.get(cid, 0) for chunk in layout.chunks) if cid is not None else 0
            due = due_rows(count, self.options.every)
            if len(due) and due[-1] > self.done[network]:
                return True
        return False

    def look(self, ended: bool = False) -> bool:
        """Read the file once and log what is new (``ended``: its writer is gone, so its last
        checkpoint is the run's last); True once the recording is finished."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecordingWarning)  # a live file has no footer yet
            with open_recording(self.mcap, verified=self.verified) as recording:
                if self.rec is None:
                    self.rec, self.run_id = self._stream(recording), recording.run_id
                elif recording.run_id != self.run_id:
                    raise RecordingError(self.mcap, "was replaced by another run while it was watched")
                finished = not recording.salvaged
                self._surfaces(recording, finished or ended)
                self._episodes(recording)
        self.first_look = False
        return finished

    def _pending(self, network: str, count: int, finished: bool) -> list[int]:
        due = [int(m) for m in due_rows(count, self.options.every) if m > self.done[network]]
        if finished and count >= FIRST_PLANE and count - 1 > self.done[network] and count - 1 not in due:
            due.append(count - 1)  # the run's last checkpoint
        if self.first_look and len(due) > self.options.catch_up:  # started late: spread over the run so far
            keep = np.unique(np.linspace(0, len(due) - 1, self.options.catch_up).round().astype(int))
            return [due[k] for k in keep]
        newest = 1 + finished
        if not self.first_look and len(due) > newest:  # behind: the newest only (and the last)
            self.result.skipped += len(due) - newest
            self.say(f"{network}: behind, skipped the surfaces of {len(due) - newest} checkpoint(s)")
            return due[-newest:]
        return due

    def _surfaces(self, recording, finished: bool) -> None:
        o = self.options
        # a Hessian plane needs the final checkpoint: live surfaces take the trajectory's
        directions = "random" if self.analysis.directions == "random" else "pca"
        grid = GridOptions(resolution=o.resolution, device=self.analysis.device, directions=directions)
        last = last_train_step(recording)
        heads = {
            network: arrived(recording, stream, last)
            for network, stream in (("critic", self.analysis.critic), ("actor", "actor"))
            if stream in recording.vector_streams
        }
        if "critic" in heads and "actor" in heads:  # an actor's surface waits for the critic of its moment
            newest = heads["critic"]["step"][-1] if len(heads["critic"]["step"]) else -1
            keep = heads["actor"]["step"] <= newest
            heads["actor"] = {k: v[keep] for k, v in heads["actor"].items()}
        if self.first_look and "critic" in heads and len(heads["critic"]["step"]):
            since = time.time() - float(heads["critic"]["wall_time"][0])
            count = len(heads["critic"]["step"])
            self.say(f"first look: {count} checkpoints recorded, the first {since:.1f} s ago")
        work = sorted(
            (int(heads[net]["step"][m]), net, m)
            for net in heads
            for m in self._pending(net, len(heads[net]["step"]), finished)
        )
        for _step, network, row in work:
            samples = o.samples if network == "critic" else o.probes
            try:
                live = live_surface(
                    recording, network, row, o.every, grid, samples=samples, critic=self.analysis.critic,
                    critic_output=self.analysis.critic_output,
                )  # fmt: skip
            except AnalysisError as exc:  # this surface only: the watch and its final analysis go on
                self.say(f"step {int(heads[network]['step'][row]):,}: no {network} surface ({exc})")
                self.done[network] = row
                continue
            self._log(live, heads[network], row, finished)

    def _log(self, live: LiveSurface, heads: dict, row: int, finished: bool) -> None:
        watch_views.log_live(self.rec, ANALYSIS_ROOT, [live])
        behind = len(heads["step"]) - 1 - row
        seconds = max(0.0, time.time() - float(heads["wall_time"][row]))
        watch_views.log_lag(self.rec, ANALYSIS_ROOT, live.step, behind, seconds)
        r = self.result
        r.steps[live.network].append(live.step)
        r.lag_checkpoints.append(behind)
        r.lag_seconds.append(seconds)
        r.live.append(not finished)
        r.catching_up.append(self.first_look)
        self.done[live.network] = row
        idx = live.indices
        sharp = "—" if idx["sharpness"] is None else f"{idx['sharpness']:.3g}"
        self.say(
            f"step {live.step:,}: {live.network} surface (sharpness {sharp}, loss at checkpoint "
            f"{live.landscape.checkpoint_values[0]:.4g}) on the {live.plane_description}; "
            f"{behind} checkpoint(s), {seconds:.1f} s behind the newest"
            + (" (catching up)" if self.first_look else "")
        )
        status = (
            f"**{live.network}** surface of step {live.step:,} (checkpoint {row + 1}) on the "
            f"{live.plane_description}\n\nnewest recorded checkpoint: {len(heads['step']):,} "
            f"(step {int(heads['step'][-1]):,}); {behind} behind, {seconds:.1f} s after it was recorded\n\n"
            f"surfaces skipped so far: {r.skipped}"
        )
        watch_views.log_status(self.rec, ANALYSIS_ROOT, live.step, status)

    def _episodes(self, recording) -> None:
        if EPISODE_STREAM not in recording.step_streams:
            return
        fields = recording.step_fields(EPISODE_STREAM)
        total = next((f for f in ("total_cost", "total_reward") if f in fields), None)
        wanted = [f for f in ("step", "mean_abs_td", "mean_td", total) if f in fields and f]
        episodes = recording.scalars(EPISODE_STREAM, wanted)
        new = {k: v[self.episodes_logged :] for k, v in episodes.items()}
        if len(new["step"]):
            watch_views.log_episode_curves(self.rec, ANALYSIS_ROOT, new, total or "")
            self.episodes_logged += len(new["step"])

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec.disconnect()


def watch(
    mcap: str | Path,
    options: WatchOptions | None = None,
    analysis: AnalysisOptions | None = None,
    *,
    live_rrd: str | Path | None = None,
    live_url: str | None = None,
    out: str | Path | None = None,
    force: bool = False,
    say: Callable[[str], None] = print,
) -> WatchResult:
    """Follow ``mcap`` until its recording is finished (or its writer is gone), logging live
    surfaces to ``live_rrd`` and/or the viewer at ``live_url``; then (``options.final``) write the
    final analysis with ``analysis``'s options, as :func:`landscape.analyze.analyse_file` (``out``:
    its ``.rrd``, default RUN.analysis.rrd; also streamed to ``live_url``). Refuses existing outputs
    before any work unless ``force``. Ctrl-C leaves the live ``.rrd`` whole and raises."""
    options, analysis = options or WatchOptions(), analysis or AnalysisOptions()
    mcap = Path(mcap)
    live_rrd = Path(live_rrd) if live_rrd is not None else None
    final_path = watch_outputs(mcap, live_rrd, Path(out) if out is not None else None, options.final, force)
    sinks = ([rr.FileSink(str(live_rrd))] if live_rrd is not None else []) + (
        [rr.GrpcSink(live_url)] if live_url is not None else []
    )
    follower = _Follower(mcap, options, analysis, sinks, say)
    result = follower.result
    try:
        with budgets.applied(analysis.budget):
            result.ended = _follow(mcap, follower, options, say)
    finally:
        follower.close()
    if options.final:
        say(f"the recording {result.ended}; writing the final analysis")
        result.analysis, result.final_path = analyse_file(
            mcap, final_path, analysis, force=force, live_url=live_url
        )
    return result


def _follow(mcap: Path, follower: _Follower, options: WatchOptions, say) -> str:
    """Look at the file each time it changes until it is finished; returns how it ended."""
    seen, changed_at = None, time.monotonic()
    while True:
        state, now = _state(mcap), time.monotonic()
        if state != seen:
            if follower.rec is not None and (state is None or (seen is not None and state[0] < seen[0])):
                raise RecordingError(mcap, "was removed or cut short while it was watched")
            seen, changed_at = state, now
            try:
                if state is not None and follower.worth_a_look() and follower.look():
                    return "is finished"
            except NotARecordingError:
                if follower.rec is not None or state[0] >= _MAGIC_BYTES:
                    raise  # not an MCAP file at all, rather than one whose first bytes are not written yet
            except (CorruptRecordingError, RecordingNotFoundError):
                if follower.rec is not None:
                    raise  # it was readable: what follows is damage, not a file still starting
        writer_gone = options.writer_pid is not None and not _writer_alive(options.writer_pid)
        stale = options.writer_pid is None and now - changed_at > options.stale_after
        if writer_gone or stale:
            if state != _state(mcap):
                continue  # written to since the last look: one more
            if follower.rec is None:  # never readable: say why, as the analyzer would
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RecordingWarning)
                    open_recording(mcap).close()
            why = "has no footer and its writer is gone" if writer_gone else (
                f"has not grown for {options.stale_after:.0f} s")  # fmt: skip
            say(f"{mcap}: {why}; watching ends with its complete chunks")
            if follower.rec is not None:
                follower.look(ended=True)
            return why
        time.sleep(options.poll)


def _state(mcap: Path) -> tuple[int, int] | None:
    """The file's size and modification time (None while it does not exist)."""
    try:
        stat = mcap.stat()
    except FileNotFoundError:
        return None
    return (stat.st_size, stat.st_mtime_ns)
