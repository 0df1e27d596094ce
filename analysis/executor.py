"""Where the analyzer's independent pieces of work run: here, one after another (:data:`INLINE`, what
every function does by default), or handed out by an executor (:mod:`landscape.ray_analysis`: Ray tasks).

An executor has

* ``parts``: how many spans a grid is cut into (:func:`analysis.grids.grid_spans`; 1 here);
* ``map(fn, shared, items)``: ``[fn(*shared, *item) for item in items]``, with ``shared`` (e.g. a
  loss and its samples) sent once for all items;
* ``submit(fn, *args, **kwargs)``: ``fn(*args, **kwargs)``, begun now; ``.result()`` of what it
  returns waits for the value.

The functions handed out are module-level (importable where they run) and deterministic, and each
piece is computed by the same code as here, so where it runs changes no bit of the result.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

__all__ = ["INLINE", "Done", "Executor", "Inline", "Pending", "hold_threads"]


class Pending(Protocol):
    """A value being computed: :meth:`result` waits for it (and raises what computing it raised)."""

    def result(self) -> Any: ...


class Executor(Protocol):
    parts: int

    def map(self, fn: Callable, shared: tuple, items: Sequence[tuple]) -> list: ...

    def submit(self, fn: Callable, *args, **kwargs) -> Pending: ...


@dataclass(frozen=True)
class Done:
    """A value computed already."""

    value: Any

    def result(self) -> Any:
        return self.value


class Inline:
    """Everything here and now, in order: the grid as one span."""

    parts = 1

    def map(self, fn: Callable, shared: tuple, items: Sequence[tuple]) -> list:
        return [fn(*shared, *item) for item in items]

    def submit(self, fn: Callable, *args, **kwargs) -> Done:
        return Done(fn(*args, **kwargs))


#: The default executor.
INLINE = Inline()


#: What BLAS and OpenMP libraries read, when they load, for their thread count.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def hold_threads(n: int) -> None:
    """Hold this process's thread pools to ``n`` threads, the CPUs a task declared: torch's intra-op
    pool, the BLAS that numpy and scikit-learn call, and numba's parallel loops (the grid's kernels),
    whose pool is sized to the machine whatever ``OMP_NUM_THREADS`` says. A pool left at the machine's
    size makes a 1-CPU task use every core, and two such tasks on two cores slow each other down.
    Libraries loaded later read their thread count from :data:`THREAD_VARIABLES` when they load:
    a worker process sets those first (Ray's do; :class:`landscape.executors.LocalPool`'s too)."""
    import numba
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(n)
    threadpool_limits(n)
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
