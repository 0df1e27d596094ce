"""What a parallel study's worker processes run (:func:`landscape.study._in_processes`): the trainer
and the analyzer, without the driver's views and reports (Rerun), which the workers never use."""

from __future__ import annotations

import io
import sys
from pathlib import Path

from agents.train import prepare_kernels, train_agents
from analysis.run import RunAnalysis, analyse
from telemetry import open_recording

_messages = None  # a worker process's queue to the driver (see worker)


class ToDriver(io.TextIOBase):
    """A study worker's stderr: each line printed (e.g. a run that diverged, a warning) goes to the
    driver, which writes it above its progress bar, whole."""

    def __init__(self, queue) -> None:
        self._queue, self._text = queue, ""

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        *lines, self._text = (self._text + text).split("\n")
        for line in lines:
            self._queue.put(line)
        return len(text)


def worker(messages) -> None:
    """A study worker process: one thread (it is one of ``workers`` processes), progress and the lines
    it prints to the driver."""
    from analysis.executor import hold_threads

    global _messages
    _messages = messages
    # A worker's exit does not wait on the queue's feeder thread, which SIGTERM can leave asleep
    # beside its end marker (the driver would then wait on the worker for good). What may be lost
    # is a line put in the instant before the worker exits; results come back through the pool.
    messages.cancel_join_thread()
    sys.stderr = ToDriver(messages)
    hold_threads(1)


def _episode_ended() -> None:
    _messages.put(1)


def compile_learners(configs) -> None:
    """Each learner's kernels compiled (or loaded from numba's cache), with the notice."""
    prepare_kernels(configs)


def train_group(agents, train: dict) -> list:
    """One lockstep group's training, each episode end told to the driver."""
    return train_agents(agents, progress=False, on_episode=_episode_ended, **train)


def analyse_run(path: Path, options) -> RunAnalysis:
    """The analysis of the recording at ``path``."""
    with open_recording(path) as rec:
        return analyse(rec, options)
