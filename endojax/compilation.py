"""Compile-time defaults endojax sets (XLA:CPU flags, JAX's constants handling); one trace per env function.

``--xla_cpu_use_fusion_emitters=false``: XLA:CPU's MLIR fusion emitters (jaxlib 0.10's default)
compile endojax's programs more slowly than the classic emitters, and run the NMPC's many small
kernels more slowly, for the same results up to float rounding. Measured on the 2-core AMD EPYC
(jaxlib 0.10.2, `benchmarks/raw/cpu_session13_2026-12-14/`): a 16-environment, 10-segment env scan
compiled in 24.0 s instead of 29.3 s at the same speed; one fast NMPC solve took 1.56 ms instead of
1.93 ms (median, `experiments/bench_nmpc.py`).

``--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT``: jaxlib 0.10's XLA:CPU also hands
elementwise and reduction fusions to YNNPACK, whose per-call cost is large for MJX's small arrays; this keeps
YNNPACK for single matrix products only (what newer XLA sources default to). A 16-environment step (one 7.5 Hz
frame of 5 ms physics steps) of the test suite's 10-segment arch env took 0.61 s with jaxlib's default and
0.13-0.14 s with this (median of 10 after the compile; YNN's elementwise or reduction fusions alone 0.57-0.60 s, no
YNN fusions at all 0.13-0.22 s), and three compile-bound test files (the trainer's and two more, 26 tests) ran in
the same 137 s as with the default, where no YNN fusions at all took 144 s (2-core AMD EPYC, jaxlib 0.10.2, session
36, `benchmarks/raw/cpu_session36_2026-12-25/`). A (256, 64) -> 256 -> 256 -> 2 MLP gradient and the CPU training
job (95 against 99 s of training) ran at the same speed either way. :func:`endojax.control.nmpc.compiler_options`
turns YNN off entirely for the NMPC solve (15-20% of a fast solve).

``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=True`` (JAX's announced future handling of closed-over constants,
opt-in in jax 0.10-0.11): arrays a traced function closes over (the anatomy's SDF grid, MJX's model
arrays) become arguments of the compiled program instead of literals in it. The quick experiment env's
0.5 mm grid (312 x 505 x 158 float32) made every trainer program 200 MB of MLIR; with the flag 0.55 MB,
and the trainer's init compiled in 6.4 s instead of 9.3 s, its chunk in 21.4 s instead of 25.1 s, the same
results and run time (2-core AMD EPYC, jax 0.10.2, session 33); on an H200 (32-byte threshold) the 32768-env
step compiled in 45 s instead of 55 s at the same 42.0k env steps/s, and a whole one-chunk GPU training command
took the same 269-270 s (`benchmarks/compile_session33_nvidia-h200.md`). Its hoisting threshold, ``JAX_EMBEDDED_CONSTANTS_MAX_BYTES``
(JAX's default 32 bytes), is raised to 1 MiB: hoisting the NMPC's small constant matrices too made a fast
CPU solve ~15% slower (min 1.18-1.20 ms against 0.99-1.05 ms); at 1 MiB it is 1.03-1.09 ms, within the
noise of the unhoisted one, while the grid is still an argument (0.60 MB of MLIR). JAX reads both when it is
imported, so each is set only where the environment does not name it and only takes effect where endojax
is imported first (`experiments/train.py` and the test suite do; the `bench_*` scripts import JAX first and
keep JAX's own, as their recorded figures did); ``ENDOJAX_XLA_CPU_DEFAULTS=0`` leaves them unset too.

XLA aborts the process on a flag it does not know, so the flag is added only for the jaxlib
versions it was measured on (:data:`MEASURED_JAXLIB`), only where ``XLA_FLAGS`` does not name it
already (the user's choice wins), and not at all with ``ENDOJAX_XLA_CPU_DEFAULTS=0``. XLA reads
``XLA_FLAGS`` once, when the first backend starts: ``import endojax`` applies the defaults (it imports
no JAX), so a process that ran a JAX computation before importing endojax keeps XLA's own.
"""

from __future__ import annotations

import os
import weakref
from importlib import metadata

# flag name -> value; each was measured on MEASURED_JAXLIB (see the module docstring).
CPU_FLAGS = {
    "xla_cpu_use_fusion_emitters": "false",
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT",
}
MEASURED_JAXLIB = ("0.10.",)  # version prefixes
OPT_OUT = "ENDOJAX_XLA_CPU_DEFAULTS"


def _jaxlib_version() -> str | None:
    try:
        return metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return None


def xla_flags_with_defaults(xla_flags: str, jaxlib_version: str | None, opt_out: str | None = None) -> str:
    """``xla_flags`` (the ``XLA_FLAGS`` value) with :data:`CPU_FLAGS` appended where it does not set them,
    for a measured jaxlib version and unless ``opt_out`` is "0"; else ``xla_flags`` unchanged."""
    if opt_out == "0" or not jaxlib_version or not jaxlib_version.startswith(MEASURED_JAXLIB):
        return xla_flags
    named = {tok.lstrip("-").split("=")[0] for tok in xla_flags.split()}
    extra = [f"--{k}={v}" for k, v in CPU_FLAGS.items() if k not in named]
    return " ".join([xla_flags.strip()] + extra).strip()


# read by JAX at import (see the module docstring)
JAX_ENV_DEFAULTS = {"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": "True", "JAX_EMBEDDED_CONSTANTS_MAX_BYTES": str(1 << 20)}


def apply_jax_defaults() -> None:
    """Set each of :data:`JAX_ENV_DEFAULTS` in ``os.environ`` where it is unset (and not opted out)."""
    if os.environ.get(OPT_OUT) == "0":
        return
    for name, value in JAX_ENV_DEFAULTS.items():
        os.environ.setdefault(name, value)


def apply_cpu_defaults() -> None:
    """Set ``os.environ["XLA_FLAGS"]`` per :func:`xla_flags_with_defaults` (idempotent)."""
    old = os.environ.get("XLA_FLAGS", "")
    new = xla_flags_with_defaults(old, _jaxlib_version(), os.environ.get(OPT_OUT))
    if new != old:
        os.environ["XLA_FLAGS"] = new


def env_functions(env) -> tuple:
    """``(jax.jit(env.reset), jax.jit(env.step))``, made once per env object and kept on it.

    A jitted function is traced once per argument shapes, also where it is called inside other jitted
    programs (XLA inlines the call: the same program). So the trainer's checks, its init, collection and
    evaluation, a second trainer (DDPG beside SAC) and the evaluators of one env share one trace of its
    reset and one of its step, instead of tracing MJX's step again in each (seconds each on CPU).
    A copy of the env (``copy.copy``, e.g. ``NavigationEnv.with_target_ids``) gets its own: the kept pair
    names the object it was made for.
    """
    import jax

    cached = getattr(env, "_endojax_env_functions", None)
    if cached is None or cached[0]() is not env:
        cached = (weakref.ref(env), jax.jit(env.reset), jax.jit(env.step))
        try:
            object.__setattr__(env, "_endojax_env_functions", cached)
        except (AttributeError, TypeError):  # (an env that takes no attributes: no sharing, same result)
            pass
    return cached[1], cached[2]
