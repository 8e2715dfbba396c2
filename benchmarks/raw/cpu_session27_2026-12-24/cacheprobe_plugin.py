"""Temporary pytest plugin (session 27, not committed): per test, the persistent-cache entries it wrote
(programs compiled, with their compile seconds), to find programs compiled in both xdist workers."""
import json
import os
import time
from pathlib import Path

import pytest


def _dir():
    import jax
    d = jax.config.jax_compilation_cache_dir
    return Path(d) if d else None


def _entries(d):
    return {p for p in os.listdir(d) if not p.endswith("-atime")} if d and d.exists() else set()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before = _entries(_dir())
    t0 = time.time()
    yield
    d = _dir()
    new = []
    from jax._src import compilation_cache as cc
    for k in sorted(_entries(d) - before):
        try:
            _, secs = cc.extract_executable_and_time(cc.decompress_executable((d / k).read_bytes()))
        except Exception:
            secs = -1
        new.append((k, secs))
    w = os.environ.get("PYTEST_XDIST_WORKER", "main")
    with open(f"/tmp/cacheprobe/{w}.jsonl", "a") as f:
        f.write(json.dumps({"test": item.nodeid, "dur": round(time.time() - t0, 2), "new": new}) + "\n")
