"""Repository-wide pytest setup."""

import os

import endojax  # noqa: F401  (first: it sets JAX's constants handling before JAX is imported)
import jax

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
