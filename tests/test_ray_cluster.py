"""The local Ray cluster of `landscape sweep` and `landscape analyze --ray` listens on loopback only."""

from __future__ import annotations

import os

import psutil
import pytest

from landscape.ray_cluster import LOCAL_ONLY_ENV, start_ray

ray = pytest.importorskip("ray")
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
