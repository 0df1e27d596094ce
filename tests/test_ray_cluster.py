"""The local Ray cluster of `landscape sweep` and `landscape analyze --ray` listens on loopback only."""

from __future__ import annotations

import os

import psutil
import pytest

from landscape.ray_cluster import LOCAL_ONLY_ENV, start_ray

ray = pytest.importorskip("ray")
#: Slow tier: every test starts a local Ray cluster.
pytestmark = pytest.mark.slow
LOOPBACK = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}


def _listeners_of(pids: set[int]) -> list[tuple[str, str, int]]:
    return [
        (psutil.Process(c.pid).name(), c.laddr.ip, c.laddr.port)
        for c in psutil.net_connections("tcp")
        if c.status == psutil.CONN_LISTEN and c.pid in pids
    ]


def test_the_local_cluster_listens_on_loopback_only():
    if ray.is_initialized():
        ray.shutdown()
    before = os.environ.get(LOCAL_ONLY_ENV)
    start_ray(None, 1, hint="needs ray")
    try:
        # a worker is up, with its servers (a lambda: pickled by value, tests/ is not importable)
        worker_pid = ray.get(ray.remote(lambda: os.getpid()).remote())
        me = psutil.Process()
        pids = {p.pid for p in me.children(recursive=True)} | {me.pid}
        assert worker_pid in pids
        listeners = _listeners_of(pids)
        names = {name for name, *_ in listeners}
        assert {"gcs_server", "raylet"} <= names, listeners  # the check sees Ray's servers
        assert [entry for entry in listeners if entry[1] not in LOOPBACK] == []
        assert ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")
    finally:
        ray.shutdown()
    assert os.environ.get(LOCAL_ONLY_ENV) == before  # restored: a later --address join advertises its IP
    assert ray._private.ray_constants.ENABLE_RAY_CLUSTER


def _shadow(folder) -> None:
    """Another checkout's ``landscape/`` in ``folder``, which nothing may import."""
    (folder / "landscape").mkdir()
    (folder / "landscape" / "__init__.py").write_text("raise ImportError('the working directory checkout')\n")


def test_workers_import_the_drivers_landscape_not_one_in_its_working_directory(tmp_path, monkeypatch):
    import landscape.sweep
    from landscape.ray_cluster import stop_ray

    if ray.is_initialized():
        ray.shutdown()
    _shadow(tmp_path)
    monkeypatch.chdir(tmp_path)

    def where():  # pickled by value, as the lambda above
        import landscape.sweep

        return os.getcwd(), landscape.sweep.__file__

    start_ray(None, 1, hint="needs ray")
    try:
        cwd, module = ray.get(ray.remote(where).remote())
    finally:
        stop_ray(ray)
    assert module == landscape.sweep.__file__
    assert cwd != str(tmp_path)  # Ray starts the workers in an empty folder of their own
    assert not os.path.exists(cwd)  # removed with the cluster
    assert os.getcwd() == str(tmp_path)  # the driver's own is restored


def test_a_driver_that_joined_a_cluster_starts_nothing_and_its_death_leaves_the_cluster_alone(tmp_path):
    import subprocess
    import sys

    import landscape.sweep
    from landscape.ray_cluster import stop_ray

    if ray.is_initialized():
        ray.shutdown()
    start_ray(None, 2, hint="needs ray")  # the existing cluster (this process's, as `ray start` would be)
    try:
        core = [p for p in psutil.Process().children(recursive=True) if p.name() in ("gcs_server", "raylet")]
        joiner = (  # from a folder holding another checkout (-I: not on the joiner's own path either)
            "import os, sys, time\n"
            "from landscape.ray_cluster import start_ray\n"
            f"ray = start_ray({ray.get_runtime_context().gcs_address!r}, None, hint='needs ray')\n"
            "def where():\n    import landscape.sweep\n    return landscape.sweep.__file__\n"
            "print(ray.get(ray.remote(where).remote()), flush=True)\n"
            "time.sleep(600)\n"
        )
        _shadow(tmp_path)
        proc = subprocess.Popen(
            [sys.executable, "-I", "-c", joiner], cwd=tmp_path, stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout.readline().strip() == landscape.sweep.__file__
            assert psutil.Process(proc.pid).children(recursive=True) == []  # no watchdog, no cluster
        finally:
            proc.kill()
            proc.wait()
        assert ray.get(ray.remote(lambda: 1).remote(), timeout=120) == 1
        assert all(p.is_running() for p in core)
    finally:
        stop_ray(ray)
