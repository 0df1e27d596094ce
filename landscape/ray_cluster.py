"""The Ray cluster of the commands that hand work to Ray (``landscape sweep``, ``landscape analyze
--ray``): joined at an address, or started locally on loopback for one command. One definition, so
that both start it alike; neither package imports the other for it (``sweep`` builds on ``analysis``,
never the reverse).

A local cluster ends with its driver, also when the driver is SIGKILLed: Ray ties its GCS and raylet to
the driver (``PR_SET_PDEATHSIG``), but not what the raylet starts (its dashboard and runtime-env
agents, which outlive it, orphaned, and the workers, which go on with their tasks until they notice),
so a watchdog process (:class:`_Watchdog`) waits for the driver to go and kills every process of the
cluster. An existing cluster (``address``) is never touched: joining one starts no process.

Workers import the driver's installation: Ray puts the driver's working directory first on each
worker's ``sys.path`` (and starts the local cluster's workers in it), where another checkout's
``landscape/`` would shadow the installed package, so the driver stands in an empty folder of its own
while Ray starts or connects."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import uuid

from landscape.args import UsageError
from telemetry.errors import first_line

__all__ = ["CLUSTER_ENV", "OBJECT_STORE_BYTES", "import_ray", "install_hint", "start_ray", "stop_ray"]

#: Object store of a local cluster: small, so that it always fits in /dev/shm (Ray falls back to slow
#: disk, with a warning, when /dev/shm is smaller than asked).
OBJECT_STORE_BYTES = 128 * 2**20
#: How long a ``--address HOST:PORT`` may take to accept a connection before it counts as no cluster.
REACH_TIMEOUT_S = 3.0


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
    ``num_cpus`` CPUs (default: the machine's) and ``object_store_memory`` bytes of object store, whose
    processes end with this one however it ends (the module's docstring); the caller shuts it down or
    disconnects with :func:`stop_ray`. Returns the ray module; without Ray installed, a
    :class:`UsageError` with ``hint`` (see :func:`install_hint`)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage reports leave the machine
    common = dict(log_to_driver=False, configure_logging=True, logging_level="warning")
    if address is not None:
        # a cluster at a loopback address is a local-only one (as ours are): join it in that mode too,
        # or Ray advertises this driver at the machine's routable address, where no raylet listens
        joining = _loopback_only() if _is_loopback(address) else contextlib.nullcontext()
        _check_reachable(address)
        folder = tempfile.mkdtemp(prefix="landscape-ray-")
        try:
            with joining, _working_directory(folder):
                ray = import_ray(hint)
                ray.init(address=address, **common)
        except ConnectionError as exc:  # e.g. "auto" and no cluster running
            raise UsageError(f"--address {address}: {first_line(exc)}") from None
        finally:
            shutil.rmtree(folder, ignore_errors=True)  # the workers of that cluster never stood in it
        return ray
    global _watchdog
    imported = sys.modules.get("ray")
    if _watchdog is not None and not (imported and imported.is_initialized()):
        _watchdog.stop()  # its cluster was shut down without stop_ray
        _watchdog = None
    watchdog = _Watchdog.start()
    try:
        with _loopback_only(), _marked(watchdog.token), _working_directory(watchdog.folder):
            ray = import_ray(hint)
            ray.init(
                num_cpus=num_cpus or os.cpu_count() or 1,
                include_dashboard=False,
                _node_ip_address="127.0.0.1",
                object_store_memory=object_store_memory,
                **common,
            )
    except BaseException as exc:
        watchdog.stop()  # kills whatever the failed start left
        if isinstance(exc, Exception) and not isinstance(exc, UsageError):
            raise UsageError(f"could not start a local Ray cluster: {first_line(exc)}") from None
        raise
    _watchdog = watchdog
    return ray


def _check_reachable(address: str) -> None:
    """A ``HOST:PORT`` where nothing listens is refused at once, in one line (Ray itself retries for
    minutes before it gives up); ``auto`` and other forms are left to Ray."""
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=REACH_TIMEOUT_S).close()
    except OSError as exc:
        raise UsageError(
            f"--address {address}: no Ray cluster answers there ({exc.strerror or exc})"
        ) from None


def stop_ray(ray) -> None:
    """Shut down the local cluster :func:`start_ray` started (and end its watchdog, which kills any
    process of it still alive, and removes the folder its workers stood in), or disconnect from the
    one it joined."""
    global _watchdog
    try:
        ray.shutdown()
    finally:
        if _watchdog is not None:
            _watchdog.stop()
            _watchdog = None


#: Set while a local cluster starts, to a token of its own, which its processes inherit (GCS, raylet
#: and, through it, agents and workers, and whatever they start): with the folder they start in, how its
#: watchdog finds them. Never set in a cluster this process did not start.
CLUSTER_ENV = "LANDSCAPE_RAY_CLUSTER"

#: The watchdog of this process's local cluster (Ray runs one cluster a process).
_watchdog: _Watchdog | None = None

#: The watchdog's program (run by ``python -I``: the standard library only, nothing from a working
#: directory). Its stdin is a pipe whose other end only the driver holds: reading it returns when the
#: driver closes it (:func:`stop_ray`) or dies, however. Then it kills, with SIGKILL, every process of
#: the cluster: those working in the cluster's folder (every process Ray starts inherits it; Ray's
#: agents overwrite their environment with their process title), those whose environment carries the
#: cluster's token, and their descendants; repeatedly, until none is left (one being started as the
#: raylet went is found in the next round; zombies match nothing), then it removes the folder. Linux
#: (``/proc``) only. Signals that reach the driver's terminal or job (Ctrl-C, hang-up, SIGTERM) leave it
#: waiting: it ends when the driver has.
_WATCHDOG = r"""
import os, shutil, signal, sys, time
name, token, folder, driver = sys.argv[1:5]
for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
    signal.signal(sig, signal.SIG_IGN)
sys.stdin.buffer.read()
mark = b"\0" + f"{name}={token}".encode() + b"\0"
home = os.path.realpath(folder)
spare = {os.getpid(), int(driver)}
def cluster():
    parents, found = {}, set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) in spare:
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                parents[int(entry)] = int(f.read().rsplit(b")", 1)[1].split()[1])
            with open(f"/proc/{entry}/environ", "rb") as f:
                environ = f.read()
            cwd = os.readlink(f"/proc/{entry}/cwd")
        except (OSError, ValueError, IndexError):  # ended, or a zombie
            continue
        if cwd == home or mark in b"\0" + environ:
            found.add(int(entry))
    grown = True
    while grown:
        more = {pid for pid, parent in parents.items() if parent in found} - found
        found |= more
        grown = bool(more)
    return found
for _ in range(200):
    pids = cluster()
    if not pids:
        break
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    time.sleep(0.05)
shutil.rmtree(folder, ignore_errors=True)
"""


class _Watchdog:
    """The process that ends a local cluster with its driver (:data:`_WATCHDOG`), with the cluster's
    token (:data:`CLUSTER_ENV`) and the empty folder the cluster's processes start (and work) in."""

    def __init__(self, token: str, folder: str, process: subprocess.Popen | None, pipe: int | None):
        self.token, self.folder, self._process, self._pipe = token, folder, process, pipe

    @classmethod
    def start(cls) -> _Watchdog:
        token = uuid.uuid4().hex
        folder = tempfile.mkdtemp(prefix="landscape-ray-")
        if not os.path.isdir("/proc"):  # not Linux: Ray's own fate sharing only
            return cls(token, folder, None, None)
        read, write = os.pipe()  # neither end inherited by anything else this process starts
        try:
            process = subprocess.Popen(
                [sys.executable, "-I", "-c", _WATCHDOG, CLUSTER_ENV, token, folder, str(os.getpid())],
                stdin=read,
                stdout=subprocess.DEVNULL,
                env={k: v for k, v in os.environ.items() if k != CLUSTER_ENV},
                cwd="/",
                start_new_session=True,  # out of the terminal's process group: Ctrl-C is the driver's
            )
        except BaseException:
            os.close(write)
            shutil.rmtree(folder, ignore_errors=True)
            raise
        finally:
            os.close(read)
        return cls(token, folder, process, write)

    def stop(self, timeout: float = 60.0) -> None:
        """Let the watchdog do its work now (the cluster is shut down, or failed to start) and wait for
        it to end."""
        if self._pipe is not None:
            os.close(self._pipe)
            self._pipe = None
        if self._process is None:
            shutil.rmtree(self.folder, ignore_errors=True)
            return
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._process.wait(timeout)


@contextlib.contextmanager
def _marked(token: str):
    """:data:`CLUSTER_ENV` set to ``token`` while the cluster starts (its processes inherit it)."""
    previous = os.environ.get(CLUSTER_ENV)
    os.environ[CLUSTER_ENV] = token
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(CLUSTER_ENV, None)
        else:
            os.environ[CLUSTER_ENV] = previous


@contextlib.contextmanager
def _working_directory(folder: str):
    """This process in ``folder`` while Ray starts or connects: Ray puts the driver's working directory
    first on every worker's ``sys.path`` (and a local cluster's processes start in it). Restored after,
    also when the previous one was removed meanwhile (held open)."""
    previous = os.open(".", os.O_RDONLY)
    try:
        os.chdir(folder)
        try:
            yield
        finally:
            os.fchdir(previous)
    finally:
        os.close(previous)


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
