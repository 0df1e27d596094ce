"""The Ray cluster of the commands that hand work to Ray (``landscape sweep``, ``landscape analyze
--ray``): joined at an address, or started locally on loopback for one command. One definition, so
that both start it alike; neither package imports the other for it (``sweep`` builds on ``analysis``,
never the reverse)."""

from __future__ import annotations

import contextlib
import os
import sys

from landscape.args import UsageError

__all__ = ["OBJECT_STORE_BYTES", "import_ray", "install_hint", "start_ray"]

#: Object store of a local cluster: small, so that it always fits in /dev/shm (Ray falls back to slow
#: disk, with a warning, when /dev/shm is smaller than asked).
OBJECT_STORE_BYTES = 128 * 2**20


def install_hint(command: str) -> str:
    """The one line that says ``command`` needs the ``ray`` extra."""
    return f'{command} needs Ray: pip install "rl-landscape[ray]"'


def import_ray(hint: str):
    """The ray module; without Ray installed, a :class:`UsageError` with ``hint`` (one line, exit 2)."""
    try:
        import ray
    except ImportError:
        raise UsageError(hint) from None
    return ray


def start_ray(
    address: str | None,
    num_cpus: int | None,
    *,
    hint: str,
    object_store_memory: int = OBJECT_STORE_BYTES,
):
    """Join ``address`` (``auto`` or ``HOST:PORT``), or start a local cluster on loopback with
    ``num_cpus`` CPUs (default: the machine's) and ``object_store_memory`` bytes of object store; the
    caller shuts it down (``ray.shutdown()``). Returns the ray module; without Ray installed, a
    :class:`UsageError` with ``hint`` (see :func:`install_hint`)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage reports leave the machine
    common = dict(log_to_driver=False, configure_logging=True, logging_level="warning")
    if address is not None:
        # a cluster at a loopback address is a local-only one (as ours are): join it in that mode too,
        # or Ray advertises this driver at the machine's routable address, where no raylet listens
        joining = _loopback_only() if _is_loopback(address) else contextlib.nullcontext()
        with joining:
            ray = import_ray(hint)
            ray.init(address=address, **common)
        return ray
    with _loopback_only():
        ray = import_ray(hint)
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            _node_ip_address="127.0.0.1",
            object_store_memory=object_store_memory,
            **common,
        )
    return ray


#: Ray's switch for a local-only node (its default on macOS and Windows): the node's address is the
#: loopback one, so every server it starts (GCS, raylets, object manager, workers) listens on
#: 127.0.0.1 only. On Linux Ray otherwise replaces ``_node_ip_address="127.0.0.1"`` by the machine's
#: routable address and listens on all interfaces (measured, Ray 2.61).
LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _is_loopback(address: str) -> bool:
    host = address.rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1")


@contextlib.contextmanager
def _loopback_only():
    """Start a local cluster in Ray's local-only mode, then restore the setting, so that a later
    ``--address`` join in the same process still advertises a reachable address. Ray reads the
    variable when it is imported; if it was imported already, its constant is set for the start."""
    previous = os.environ.get(LOCAL_ONLY_ENV)
    os.environ[LOCAL_ONLY_ENV] = "0"  # inherited by the node's processes, started now
    constants = sys.modules.get("ray._private.ray_constants")
    saved = getattr(constants, "ENABLE_RAY_CLUSTER", None)
    if constants is not None and saved is not None:
        constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(LOCAL_ONLY_ENV, None)
        else:
            os.environ[LOCAL_ONLY_ENV] = previous
        constants = sys.modules.get("ray._private.ray_constants")
        if constants is not None and hasattr(constants, "ENABLE_RAY_CLUSTER"):
            constants.ENABLE_RAY_CLUSTER = True if saved is None else saved
