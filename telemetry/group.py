"""Lockstep recording of several runs: one row of K values per field and step, for K recorders."""

from __future__ import annotations

import time

import numpy as np

from telemetry.recorder import Recorder

#: The group hands its rows on at least this often, as a fraction of the recorders' flush
#: interval, so the recorders still hand off within about their own interval.
GROUP_FLUSH_FRACTION = 1 / 4


class RecorderGroup:
    """Step records of several recorders taken in lockstep, buffered together.

    A lockstep producer (K agents, one row each per step) writes one row of K values per field
    with :meth:`record`; every ``rows`` steps (or ``flush_interval`` / 4 seconds) the group hands
    each recorder its column slice in one :meth:`Recorder.record_steps` call. The per-step cost is
    then one array assignment per field, whatever K is.
    """

    def __init__(self, recorders: list[Recorder], stream: str, rows: int = 512) -> None:
        self.recorders = list(recorders)
        self.stream = stream
        self.rows = rows
        codec = self.recorders[0].step_codecs[stream]
        self.fields = codec.fields
        k = len(self.recorders)
        self._columns = {
            f.name: np.empty((rows, k, *f.shape), np.bool_ if f.dtype == "bool" else f.dtype)
            for f in self.fields
        }
        self._steps = np.empty(rows, np.uint64)
        self._episodes = np.empty((rows, k), np.uint32)
        self._sim_times = np.empty((rows, k), np.float64)
        self._log_times = np.empty(rows, np.int64)
        self._count = 0
        self._interval = self.recorders[0].flush_interval * GROUP_FLUSH_FRACTION
        self._last = time.monotonic()

    def record(self, step: int, episodes: np.ndarray, sim_times: np.ndarray, **values: np.ndarray) -> None:
        """One lockstep row: ``values[name]`` has shape (K, *field shape)."""
        i = self._count
        self._steps[i] = step
        self._episodes[i] = episodes
        self._sim_times[i] = sim_times
        self._log_times[i] = self.recorders[0].now_ns()
        columns = self._columns
        for name, value in values.items():
            columns[name][i] = value
        self._count = i + 1
        if self._count == self.rows or time.monotonic() - self._last >= self._interval:
            self.flush()

    def reserve(self) -> tuple[int, dict[str, np.ndarray], np.ndarray]:
        """Where the next rows go, for a producer that writes a block of rows itself: the first free
        row, the column buffers (name → (rows, K, *shape)) and the sim-time buffer (rows, K); then
        :meth:`commit` the rows written."""
        return self._count, self._columns, self._sim_times

    def commit(self, n: int, first_step: int, episodes: np.ndarray) -> None:
        """Take the ``n`` rows written into :meth:`reserve`'s buffers: steps ``first_step`` onwards,
        the agents' ``episodes`` (K,)."""
        i = self._count
        self._steps[i : i + n] = np.arange(first_step, first_step + n, dtype=np.uint64)
        self._episodes[i : i + n] = episodes
        self._log_times[i : i + n] = self.recorders[0].now_ns()
        self._count = i + n
        if self._count == self.rows or time.monotonic() - self._last >= self._interval:
            self.flush()

    def flush(self) -> None:
        """Hand every recorder its rows so far."""
        n = self._count
        if n:
            steps, logs = self._steps[:n], self._log_times[:n]
            for k, rec in enumerate(self.recorders):
                rec.record_steps(
                    self.stream,
                    steps,
                    self._episodes[:n, k],
                    self._sim_times[:n, k],
                    logs,
                    {name: col[:n, k] for name, col in self._columns.items()},
                )
        self._count = 0
        self._last = time.monotonic()

    def remove(self, indices: list[int]) -> None:
        """Flush, then drop the recorders at ``indices`` (e.g. agents that finished)."""
        self.flush()
        keep = [i for i in range(len(self.recorders)) if i not in set(indices)]
        self.recorders = [self.recorders[i] for i in keep]
        self._columns = {name: np.ascontiguousarray(col[:, keep]) for name, col in self._columns.items()}
        self._episodes = np.ascontiguousarray(self._episodes[:, keep])
        self._sim_times = np.ascontiguousarray(self._sim_times[:, keep])


__all__ = ["GROUP_FLUSH_FRACTION", "RecorderGroup"]
