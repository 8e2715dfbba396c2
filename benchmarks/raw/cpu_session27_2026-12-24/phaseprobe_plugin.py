"""Temporary pytest plugin (session 27, not committed): per test, seconds JAX spent tracing, lowering and compiling."""
import collections
import json
import os
import time

import jax
import pytest

_acc = collections.Counter()


def _listener(event, duration, **kw):
    _acc[event] += duration


jax.monitoring.register_event_duration_secs_listener(_listener)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _acc.clear()
    t0 = time.time()
    yield
    w = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(f"/tmp/phaseprobe/{w}.jsonl", "a") as f:
        f.write(json.dumps({"test": item.nodeid, "dur": round(time.time() - t0, 2),
                            "events": {k: round(v, 2) for k, v in _acc.items()}}) + "\n")
