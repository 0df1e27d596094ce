"""``landscape analyze --ray``: one run's analysis with its grids, timeline and Hessians as Ray tasks,
equal to the local analysis to the bit.

What runs where:

* This process (the driver) reads the recording and does all that a local analysis does (planes,
  losses and their samples, the checkpoints' own losses, indices, trajectories, the report, the
  files), except:
* each landscape's grid (the paper's surfaces, ``--trained-loss``'s, every ``--timeline`` surface):
  cut at multiples of its chunk (:func:`analysis.grids.grid_spans`) into :data:`SPANS_PER_CPU` spans
  per cluster CPU, its loss (samples, targets, network spec, frozen critic) and its grid points put
  in the object store once (``ray.put``), and each span a task that evaluates it with
  :func:`analysis.grids.evaluate_span`, the loop a local analysis evaluates its whole grid with, chunk
  for chunk;
* each Hessian (``--hessian`` at the final checkpoints and at every timeline checkpoint,
  ``--directions hessian``): a task of its own; the timeline's run beside its surfaces' grids.

Why the numbers are the same to the bit: every value is computed by the same function from the same
inputs in the same chunks, and a batched loss reduces along its own row only, so a row's value does
not depend on where its chunk sits. What can change last bits is the thread count: each task holds
torch and BLAS to one thread (the CPU it declares), while the driver keeps its own threads for its
own work, as locally. So ``--ray`` equals a local analysis at one thread (``OMP_NUM_THREADS=1
landscape analyze``, as tests/test_distributed.py compares them, driver included) in every array; at
the default threads, the trainer's MLP runs tried came out equal too, but the float64 Hessians of
recorded programs (users' and SB3 networks) differed in the last bit (their GEMMs sum in another
order with 2 threads). Recorded programs' ATen operations, which torch cannot pickle, travel by name.

The progress bar is the local one (the timeline's surfaces). A task's :class:`AnalysisError` comes
back as itself (one line, exit 2); ``--device cuda`` is refused (the tasks evaluate on CPUs).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from analysis import budgets
from analysis.errors import AnalysisError
from analysis.executor import hold_threads
from landscape.ray_cluster import import_ray, install_hint, start_ray, stop_ray
from telemetry import open_recording
from telemetry.programs import ProgramError

if TYPE_CHECKING:  # analysis.run loads Rerun, which the workers do not need
    from analysis.run import RunAnalysis

__all__ = ["SPANS_PER_CPU", "RayExecutor", "analyse_file_on_ray", "ray_executor"]

#: Grid spans per cluster CPU: more than one, so that a slow task does not hold up a whole grid.
SPANS_PER_CPU = 2
INSTALL_HINT = install_hint("landscape analyze --ray")


def _aten_op(name: str) -> torch._ops.OpOverload:
    """The ATen operation ``name`` (e.g. ``aten.addmm.default``): how a recorded program's
    operations (:mod:`analysis.programs`, users' and SB3 networks) travel to the workers, since torch
    cannot pickle them."""
    namespace, packet, overload = name.split(".")
    return getattr(getattr(getattr(torch.ops, namespace), packet), overload)


def _one_thread(budget: budgets.Budget, fn: Callable, *args, **kwargs) -> Any:
    """``fn(*args, **kwargs)`` on one thread (what a task declares), under the driver's budget."""
    hold_threads(1)
    with budgets.applied(budget):
        return fn(*args, **kwargs)


class RayExecutor:
    """An :class:`analysis.executor.Executor` on the Ray cluster this process is connected to:
    ``map`` puts ``shared`` in the object store once and runs a task per item, ``submit`` one task;
    each task declares one CPU. Evaluates on CPUs only (the losses' tensors travel to the workers)."""

    def __init__(self, ray, parts: int | None = None) -> None:
        self._ray = ray
        ray.util.register_serializer(torch._ops.OpOverload, serializer=str, deserializer=_aten_op)
        self._remote = ray.remote(num_cpus=1)(_one_thread)
        self.parts = parts or SPANS_PER_CPU * max(1, int(ray.cluster_resources().get("CPU", 1)))

    def map(self, fn: Callable, shared: tuple, items: Sequence[tuple]) -> list:
        refs = [self._ray.put(x) for x in shared]
        budget = budgets.current()
        return self.get([self._remote.remote(budget, fn, *refs, *item) for item in items])

    def submit(self, fn: Callable, *args, **kwargs) -> _Task:
        return _Task(self, self._remote.remote(budgets.current(), fn, *args, **kwargs))

    def get(self, refs):
        """``ray.get(refs)``; a task's :class:`AnalysisError` raised as itself (one line, exit 2)."""
        try:
            return self._ray.get(refs)
        except self._ray.exceptions.RayTaskError as exc:
            if isinstance(exc.cause, (AnalysisError, ProgramError)):
                raise exc.cause from None
            raise


@dataclass(frozen=True)
class _Task:
    executor: RayExecutor
    ref: Any

    def result(self) -> Any:
        return self.executor.get(self.ref)


@contextmanager
def ray_executor(address: str | None = None, num_cpus: int | None = None) -> Iterator[RayExecutor]:
    """A :class:`RayExecutor` on the cluster at ``address`` (``auto`` or ``HOST:PORT``), or on a local
    cluster started for it on loopback (``num_cpus`` CPUs, default the machine's), disconnected or
    shut down after. A process connected to Ray already (a notebook, a test) keeps its connection:
    that cluster is used and left as it is. Without Ray installed: a one-line :class:`UsageError`."""
    ray = import_ray(INSTALL_HINT)
    if ray.is_initialized():
        yield RayExecutor(ray)
        return
    start_ray(address, num_cpus, hint=INSTALL_HINT)
    try:
        yield RayExecutor(ray)
    finally:
        stop_ray(ray)


def analyse_file_on_ray(
    mcap: str | Path, out=None, options=None, *, force=False, address=None, num_cpus=None
) -> tuple[RunAnalysis, Path]:
    """:func:`analysis.run.analyse_file` (same arguments, same files, same numbers) with its grids,
    timeline and Hessians as Ray tasks on :func:`ray_executor`'s cluster (``address``, ``num_cpus``)."""
    from analysis.run import AnalysisOptions
    from landscape.analyze import analyse_file, analysis_outputs

    options = options or AnalysisOptions()
    if options.device != "cpu":
        raise AnalysisError("--ray evaluates on the cluster's CPUs: leave out --device cuda")
    analysis_outputs(Path(mcap), out, force)  # refuse an existing output or a bad file before Ray starts
    with open_recording(mcap):
        pass
    with ray_executor(address, num_cpus) as executor:
        return analyse_file(mcap, out, options, force=force, executor=executor)
