"""What evaluating recorded networks may cost, stated before anything is evaluated.

A recording may come from anyone, and a network program's size is the recording's to choose: a
program within the format's limits can still ask for more memory than the machine has or for days
of arithmetic. So every evaluation is bounded by a :class:`Budget`:

* ``memory``: the bytes that the intermediate values of one batched evaluation may take. A network
  evaluated on many samples is evaluated in chunks of samples sized to it (the values are the same:
  every sample is independent of the others); a network whose intermediate values for a single
  sample exceed it is refused.
* ``flops``: the floating-point operations that one analysis may take, estimated from the networks'
  per-sample work (:attr:`flops_per_sample`, from the meta pass's shapes) times the evaluations the
  options ask for; above it the analysis is refused, before any work, with the estimate and the
  option that raises the limit.

The budget in force is set for a block of code with :func:`applied` (``landscape analyze`` sets the
one its ``--max-memory`` and ``--max-flops`` give) and read with :func:`current`.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
from collections.abc import Iterator
from dataclasses import dataclass

from analysis.errors import AnalysisError

#: The share of the machine's available memory that one evaluation may take by default.
MEMORY_SHARE = 0.25
#: Bounds of the default memory budget, whatever the machine reports.
MIN_MEMORY, MAX_MEMORY = 256 * 2**20, 16 * 2**30
#: The default bound on one analysis's floating-point operations: three to five minutes at the 50 to
#: 95 GFLOP/s (of this estimate) that two cores give a CleanRL-sized critic's grids; a default analysis
#: of that critic takes 6 % of it, one with ``--timeline 10`` about 70 %.
DEFAULT_FLOPS = 1.5e13


def available_memory() -> int:
    """The bytes of memory the system can give without swapping (``MemAvailable``), or the physical
    memory where that is not known."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        return 4 * 2**30


def default_memory() -> int:
    """:data:`MEMORY_SHARE` of :func:`available_memory`, within [MIN_MEMORY, MAX_MEMORY]."""
    return int(min(MAX_MEMORY, max(MIN_MEMORY, MEMORY_SHARE * available_memory())))


@dataclass(frozen=True)
class Budget:
    """Bounds on what evaluating recorded networks may cost.

    Attributes:
        memory: bytes of intermediate values one batched evaluation may take.
        flops: floating-point operations one analysis may take.
    """

    memory: int
    flops: float = DEFAULT_FLOPS

    def __post_init__(self) -> None:
        if not self.memory >= 1:
            raise AnalysisError(f"the memory budget must be a positive number of bytes, got {self.memory}")
        if not self.flops > 0:
            raise AnalysisError(
                f"the compute budget must be a positive number of operations, got {self.flops}"
            )

    @classmethod
    def of(cls, max_memory: int | None, max_flops: float) -> Budget:
        """The budget of the options ``--max-memory`` (None: :func:`default_memory`) and ``--max-flops``."""
        return cls(memory=default_memory() if max_memory is None else max_memory, flops=max_flops)


_CURRENT: contextvars.ContextVar[Budget | None] = contextvars.ContextVar("budget", default=None)


def current() -> Budget:
    """The budget in force: the one :func:`applied` set, else the defaults."""
    return _CURRENT.get() or Budget(memory=default_memory())


@contextlib.contextmanager
def applied(budget: Budget | None) -> Iterator[Budget]:
    """``budget`` in force for the block (None: the one already in force)."""
    token = _CURRENT.set(budget or current())
    try:
        yield _CURRENT.get()
    finally:
        _CURRENT.reset(token)


def sample_chunk(rows: int, bytes_per_pair: int, samples: int, what: str) -> int:
    """Samples per evaluation of ``rows`` weight rows so that their intermediate values
    (``bytes_per_pair`` per (row, sample)) fit the memory budget; an :class:`AnalysisError` naming
    ``what`` if a single (row, sample) does not."""
    check_memory(bytes_per_pair, what, "one sample's intermediate values")
    return max(1, min(samples, current().memory // max(1, rows * bytes_per_pair)))


def check_memory(nbytes: int, what: str, holding: str) -> None:
    """Refuse (:class:`AnalysisError` naming ``what``) ``holding`` (e.g. "one sample's intermediate
    values") of ``nbytes`` above the memory budget."""
    memory = current().memory
    if nbytes > memory:
        raise AnalysisError(
            f"{what}: {holding} take {_bytes(nbytes)}, more than the memory budget "
            f"of {_bytes(memory)} (--max-memory raises it)"
        )


def check_work(flops: float, what: str) -> None:
    """Refuse (:class:`AnalysisError` naming ``what``) work of ``flops`` operations above the budget."""
    budget = current().flops
    if flops > budget:
        raise AnalysisError(
            f"{what}: the analysis would take about {flops:.1e} floating-point operations, more than "
            f"the budget of {budget:.1e} (--max-flops raises it)"
        )


def parse_size(text: str) -> int:
    """A memory size as a person writes it: ``512M``, ``2G``, ``1.5GiB``, ``1000000`` (bytes)."""
    units = {"": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40}
    value = text.strip().lower().removesuffix("ib").removesuffix("b")
    unit = value[-1:] if value[-1:] in units else ""
    try:
        number = float(value[: len(value) - len(unit)])
    except ValueError:
        raise AnalysisError(
            f"a memory size is a number with an optional K, M, G or T, got {text!r}"
        ) from None
    if not number > 0 or number * units[unit] > 2**60:
        raise AnalysisError(f"a memory size must be positive and finite, got {text!r}")
    return int(number * units[unit])


def _bytes(n: float) -> str:
    for unit, size in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} bytes"


__all__ = [
    "DEFAULT_FLOPS",
    "MEMORY_SHARE",
    "Budget",
    "applied",
    "available_memory",
    "check_memory",
    "check_work",
    "current",
    "default_memory",
    "parse_size",
    "sample_chunk",
]
