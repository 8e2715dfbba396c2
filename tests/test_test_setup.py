"""The suite's own setup (conftest.py): each pytest-xdist worker pinned to its share of the CPUs."""

import importlib.util
import os
from pathlib import Path

import pytest


def _root_conftest():
    spec = importlib.util.spec_from_file_location("root_conftest_under_test", Path(__file__).parents[1] / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_xdist_workers_get_disjoint_cpu_shares(monkeypatch):
    pin = _root_conftest()._pin_xdist_worker
    calls = []
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3, 4})
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: calls.append(list(cores)))
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "2")
    for w in ("gw0", "gw1"):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", w)
        pin()
    assert calls == [[0, 2, 4], [1, 3]]
    calls.clear()
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "8")  # more workers than cores: left alone
    pin()
    monkeypatch.delenv("PYTEST_XDIST_WORKER")  # not a worker (-n 0, or the controller)
    pin()
    assert calls == []


def test_this_worker_runs_on_its_share():
    """In a worker of a session with no more workers than cores, this process holds only its share."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER"), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if worker is None or count < 2 or not hasattr(os, "sched_getaffinity"):
        pytest.skip("not one of several xdist workers (nothing is pinned)")
    cpus = os.cpu_count() or 1
    if count > cpus:
        pytest.skip("more workers than cores: left unpinned")
    assert len(os.sched_getaffinity(0)) <= -(-cpus // count)
