"""Where the study's and the sweep's lockstep groups train: processes of this machine
(:class:`LocalPool`) or tasks of a Ray cluster (:class:`RayPool`), behind one small interface.

An executor has

* ``slots``: how many tasks run at once;
* ``submit(fn, *args)``: ``fn(*args)`` begun in a worker (``fn`` module-level, importable there);
  returns a handle;
* ``wait(handles, timeout)``: the handles whose task has ended, within ``timeout`` seconds (maybe
  none);
* ``result(handle)``: what the task returned, or raised; :class:`WorkerLost` where its worker died on
  every attempt (a task is retried ``retries`` times where its worker dies, never where it raises);
* ``close()`` (also as a context manager): the workers stopped, each told to end as Ctrl-C ends a
  training (SIGTERM: its files finished) where tasks are still running.

Where a group trains does not change what it records: a group is one ``train_agents`` call either way.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any

from telemetry.errors import first_line

__all__ = ["LocalPool", "RayPool", "WorkerLost"]


class WorkerLost(RuntimeError):
    """A task's worker died (killed, out of memory) on every attempt it was given."""


@dataclass(eq=False)
class _Local:
    """A task of a :class:`LocalPool`: what to run, how many more attempts it may have, its future."""

    fn: Callable
    args: tuple
    retries: int
    future: Any = field(default=None, repr=False)


def _start_worker(threads: int, initializer: Callable | None, initargs: tuple) -> None:
    """A pool worker's start: the thread counts that libraries loaded from now on read
    (:data:`analysis.executor.THREAD_VARIABLES`, as Ray sets them in its workers), then the pool's
    own ``initializer``."""
    from analysis.executor import THREAD_VARIABLES

    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)
    if initializer is not None:
        initializer(*initargs)


class LocalPool:
    """``workers`` processes of this machine (started by ``spawn``: no fork of a process holding
    torch's threads), each set up for ``threads`` threads (what a task declares; it still holds its
    own pools with :func:`analysis.executor.hold_threads`) and by ``initializer(*initargs)``. A
    worker that dies breaks the whole pool (:mod:`concurrent.futures`): the pool is started again
    and every task it was running gets another attempt, up to ``retries`` in all for each task."""

    def __init__(
        self,
        workers: int,
        *,
        threads: int = 1,
        retries: int = 0,
        initializer: Callable | None = None,
        initargs: tuple = (),
    ) -> None:
        self.slots, self.retries = max(1, workers), retries
        self._start = dict(
            max_workers=self.slots,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
            initargs=(threads, initializer, initargs),
        )
        self._pool = ProcessPoolExecutor(**self._start)

    def submit(self, fn: Callable, *args) -> _Local:
        task = _Local(fn, args, self.retries)
        task.future = self._pool.submit(fn, *args)
        return task

    def wait(self, tasks: Sequence[_Local], timeout: float) -> list[_Local]:
        wait([t.future for t in tasks], timeout=timeout, return_when=FIRST_COMPLETED)
        lost = [t for t in tasks if t.future.done() and isinstance(t.future.exception(), BrokenProcessPool)]
        if any(t.retries > 0 for t in lost):  # a worker died and took the pool with it: a new pool
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = ProcessPoolExecutor(**self._start)
            for task in lost:  # another attempt each
                if task.retries > 0:
                    task.retries -= 1
                    task.future = self._pool.submit(task.fn, *task.args)
        return [t for t in tasks if t.future.done()]

    def result(self, task: _Local) -> Any:
        try:
            return task.future.result()
        except BrokenProcessPool as exc:
            attempts = self.retries + 1
            raise WorkerLost(f"its worker died on each of {attempts} attempts ({first_line(exc)})") from None

    def close(self, *, terminate: bool = False, wait: bool = True) -> None:
        """Stop the workers: at once, each sent SIGTERM, with ``terminate`` (an interrupted driver);
        else once their tasks are done. ``wait=False``: return while idle workers are still exiting
        (an interpreter holding torch is slow to exit); they are joined at exit."""
        if terminate:
            for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                process.terminate()  # a worker's training finishes its files, as Ctrl-C does
        self._pool.shutdown(wait=wait or terminate, cancel_futures=True)

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        self.close(terminate=kind is not None)


class RayPool:
    """Tasks of ``cpus`` CPUs each on the Ray cluster at ``address`` (``auto``, ``HOST:PORT``) or on a
    local cluster of ``num_cpus`` CPUs started for this pool (:func:`landscape.ray_cluster.start_ray`,
    shut down by :meth:`close`); Ray retries a task whose worker dies, ``retries`` times. Without Ray
    installed, a one-line :class:`landscape.args.UsageError` with ``hint``."""

    def __init__(
        self,
        address: str | None,
        num_cpus: int | None,
        *,
        cpus: int = 1,
        retries: int = 0,
        max_parallel: int | None = None,
        hint: str,
    ) -> None:
        from landscape.ray_cluster import start_ray

        self._ray, self._joined = start_ray(address, num_cpus, hint=hint), address is not None
        self._cpus, self.retries = cpus, retries
        self.slots = max_parallel or max(1, int(self._ray.cluster_resources().get("CPU", 1)) // cpus)
        self._remotes: dict[Callable, Any] = {}

    def submit(self, fn: Callable, *args) -> Any:
        if fn not in self._remotes:
            self._remotes[fn] = self._ray.remote(num_cpus=self._cpus, max_retries=self.retries)(fn)
        return self._remotes[fn].remote(*args)

    def wait(self, refs: Sequence[Any], timeout: float) -> list[Any]:
        done, _ = self._ray.wait(list(refs), num_returns=1, timeout=timeout)
        return done

    def result(self, ref: Any) -> Any:
        try:
            return self._ray.get(ref)
        except self._ray.exceptions.RayTaskError as exc:  # the task raised: as itself
            raise exc.cause from None
        except self._ray.exceptions.RayError as exc:
            raise WorkerLost(f"{type(exc).__name__}: {first_line(exc)}") from None

    def close(self, *, terminate: bool = False) -> None:
        """Disconnect from a joined cluster (its tasks go on), or shut the local one down."""
        from landscape.ray_cluster import stop_ray

        stop_ray(self._ray)

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        self.close(terminate=kind is not None)
