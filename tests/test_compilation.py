"""endojax's XLA:CPU flag defaults (endojax.compilation): added only where measured and not chosen by the user."""

import os
import subprocess
import sys

from endojax import compilation as C

YNN = "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"
FLAG = "--xla_cpu_use_fusion_emitters=false " + YNN


def test_defaults_are_added_for_a_measured_jaxlib_only():
    assert C.xla_flags_with_defaults("", "0.10.2") == FLAG
    assert C.xla_flags_with_defaults("--xla_force_host_platform_device_count=2", "0.10.0") == (
        "--xla_force_host_platform_device_count=2 " + FLAG)
    # unmeasured versions (XLA aborts on an unknown flag), a missing jaxlib, the opt-out: unchanged
    for version in ("0.11.0", "0.9.2", "1.10.0", None):
        assert C.xla_flags_with_defaults("--a=1", version) == "--a=1"
    assert C.xla_flags_with_defaults("", "0.10.2", opt_out="0") == ""


def test_the_users_choice_wins():
    for mine in ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters", "xla_cpu_use_fusion_emitters=1"):
        assert C.xla_flags_with_defaults(mine, "0.10.2") == mine + " " + YNN
    mine = "--xla_cpu_experimental_ynn_fusion_type=LIBRARY_FUSION_TYPE_DOT"
    assert C.xla_flags_with_defaults(mine, "0.10.2") == mine + " --xla_cpu_use_fusion_emitters=false"


def test_import_sets_the_flags_before_jax_starts_and_jax_runs():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", C.OPT_OUT)}
    code = ("import os, endojax, jax, jax.numpy as jnp; "
            "print(os.environ.get('XLA_FLAGS', '')); print(float(jax.jit(lambda x: x * 2)(jnp.float32(3))))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    flags, value = out.stdout.split("\n")[:2]
    assert flags == C.xla_flags_with_defaults("", C._jaxlib_version())
    assert value == "6.0"


def test_import_turns_on_jaxs_simplified_constants_unless_the_user_chose():
    # (its effect, measured in endojax.compilation's docstring: the quick env's SDF grid leaves the lowered
    # trainer programs, 200 MB -> 0.55 MB of MLIR)
    code = ("import endojax, jax; "
            "print(jax.config.jax_use_simplified_jaxpr_constants, jax.config.jax_embedded_constants_max_bytes)")
    base = {k: v for k, v in os.environ.items() if k not in (*C.JAX_ENV_DEFAULTS, C.OPT_OUT)}
    for extra, want in (({}, "True 1048576"), ({"JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS": "False"}, "False 1048576"),
                        ({"JAX_EMBEDDED_CONSTANTS_MAX_BYTES": "64"}, "True 64"), ({C.OPT_OUT: "0"}, "False 32")):
        out = subprocess.run([sys.executable, "-c", code], env={**base, **extra}, capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr[-2000:]
        assert out.stdout.strip() == want, extra
    # the test session runs with it too (the repository's conftest.py imports endojax before JAX)
    import jax

    assert jax.config.jax_use_simplified_jaxpr_constants == (os.environ.get(C.OPT_OUT) != "0")


def test_env_functions_are_kept_per_env_object_and_not_shared_by_a_copy():
    import copy

    from endojax.env.toy import PointNavigation

    env = PointNavigation()
    reset, step = C.env_functions(env)
    assert C.env_functions(env) == (reset, step)  # the same jitted functions: one trace each
    other = copy.copy(env)  # (copies the attribute too: with_target_ids' way of making a variant)
    other_reset, other_step = C.env_functions(other)
    assert other_reset is not reset and other_step is not step
    assert C.env_functions(env) == (reset, step)
