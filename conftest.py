"""Repository-wide pytest setup."""

import os


def _pin_xdist_worker() -> None:
    """Give each pytest-xdist worker its own share of the CPUs, before JAX sizes its thread pools.

    Unpinned, each worker's XLA:CPU pools take every core, and on the 2-core CI machine the two workers
    fight over them: a 16-lane physics step of the quick env took 919-974 ms and its compile 44-47 s with
    two such processes at once, against 513-516 ms and 33-34 s with each pinned to one core (2-core AMD
    EPYC, session 30). XLA sizes its pools by the affinity mask, so pinning sets them too."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "")
    if not (worker.startswith("gw") and worker[2:].isdigit() and count.isdigit()) or not hasattr(os, "sched_setaffinity"):
        return
    cores, i, n = sorted(os.sched_getaffinity(0)), int(worker[2:]), int(count)
    if n > 1 and len(cores) >= n:
        os.sched_setaffinity(0, cores[i % n::n])


_pin_xdist_worker()

import jax  # noqa: E402 (after the pinning: see _pin_xdist_worker)

# Reuse compiled XLA programs across test runs on this machine (MJX steps take seconds to
# compile on CPU). Override the location with ENDOJAX_JAX_CACHE; empty string disables it.
_cache = os.environ.get("ENDOJAX_JAX_CACHE", os.path.join(os.path.dirname(__file__), ".jax_cache"))
if _cache:
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_sessionfinish(session, exitstatus):
    # "No tests collected" (exit 5) must fail loudly, in CI and locally alike.
    if exitstatus == 5:
        session.exitstatus = 1
