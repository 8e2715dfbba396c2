"""A scripted insert / rotate / insert controller reaches the left common carotid target on the default arch.

Before the fixes in docs/training.md ("Why the wire jammed in the left carotid") every such push entered the
LCCA and jammed 21-26 mm short of the target. The script: push 2 frames, turn the J-tip by `turn` rad in 8
frames, push at `speed` (fractions of the limits) until the episode ends. A short (10-segment) wire whose body
segments grow 1.6x towards the drive (`navigation.default_wire`), so its distal body segments are 9 and 14 mm.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env

# (turn [rad], push speed [fraction of v_max]). Measured on CPU: turns 0.45-0.65 rad reached at both speeds,
# 0.35 rad did not (the J lies on the aortic roof), 0.75 rad only at full speed (else the wire enters the LSA)
# (benchmarks/raw/scripted_reach_jam_diagnosis_cpu_2026-12-13.txt); these variants sit inside that window.
VARIANTS = [(0.45, 1.0), (0.55, 1.0), (0.65, 1.0), (0.55, 0.7), (0.65, 0.7)]
STEPS = 60


@pytest.fixture(scope="module")
def lcca_env():
    env = make_env(default_arch(), targets=("lcca",), max_steps=STEPS, n_body=6, n_tip=4)
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def script(turn, speed, t, frame_rad):
    if t < 2:
        return speed, 0.0
    if t < 10:
        return 0.0, turn / (8 * frame_rad)
    return speed, 0.0


def test_scripted_push_reaches_the_lcca_target(lcca_env):
    env, reset, step = lcca_env
    n = len(VARIANTS)
    frame_rad = env.wire.omega_max_rad_s / env.config.control_hz  # rotation per frame at |omega| = 1
    state = reset(jax.random.split(jax.random.PRNGKey(0), n))
    reached = np.zeros(n, bool)
    failed = np.zeros(n, bool)
    closest = np.full(n, np.inf)
    for t in range(STEPS):
        a = jnp.asarray([script(turn, speed, t, frame_rad) for turn, speed in VARIANTS], jnp.float32)
        live = ~(reached | failed)
        state = step(state, a)
        reached |= live & (np.asarray(state.metrics["success"]) > 0)
        failed |= live & (np.asarray(state.metrics["failure"]) > 0)
        closest = np.minimum(closest, np.asarray(state.info["remaining_mm"]))
        if not np.any(~(reached | failed)):
            break
    assert not failed.any(), f"simulation failures in variants {np.nonzero(failed)[0].tolist()}"
    # a clear majority reaches the 5 mm sphere 45 mm up the carotid
    assert reached.sum() >= math.ceil(0.6 * n), (reached.tolist(), closest.round(1).tolist())
