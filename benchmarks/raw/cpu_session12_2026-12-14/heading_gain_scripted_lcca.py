"""How the wire's rotation turns the projected tip heading, and where the tip moves relative to that heading,
along the scripted LCCA push of tests/test_scripted_reach.py (5 variants, default arch, 10-segment wire).

g_env: NavigationEnv.heading_gain (closed form from the wire polyline: the tip segment rotated about the last body
segment); g_emp: the heading change over a rotation frame / the commanded rotation (frames 2-9 of the script only
rotate); motion-theta: angle of the tip's displacement over the frame against its heading theta before it (push
frames). The method's kinematic model assumes g = 1 and motion along theta (0 deg).
Run: python benchmarks/raw/cpu_session12_2026-12-14/heading_gain_scripted_lcca.py
"""
import math

import jax
import jax.numpy as jnp
import numpy as np

from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env

VARIANTS = [(0.45, 1.0), (0.55, 1.0), (0.65, 1.0), (0.55, 0.7), (0.65, 0.7)]
env = make_env(default_arch(), targets=("lcca",), max_steps=60, n_body=6, n_tip=4)
reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
gain = jax.jit(jax.vmap(env.heading_gain))
frame_rad = env.wire.omega_max_rad_s / env.config.control_hz
wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731


def script(turn, speed, t):
    if t < 2:
        return speed, 0.0
    if t < 10:
        return 0.0, turn / (8 * frame_rad)
    return speed, 0.0


state = reset(jax.random.split(jax.random.PRNGKey(0), len(VARIANTS)))
for t in range(60):
    a = jnp.asarray([script(tu, sp, t) for tu, sp in VARIANTS], jnp.float32)
    ts0 = np.asarray(state.info["tip_state"])
    g = np.asarray(gain(state.info))
    state = step(state, a)
    ts1 = np.asarray(state.info["tip_state"])
    dth = wrap(ts1[:, 4] - ts0[:, 4])
    phi = np.asarray(a[:, 1]) * frame_rad
    d = ts1[:, :2] - ts0[:, :2]
    off = np.degrees(wrap(np.arctan2(d[:, 1], d[:, 0]) - ts0[:, 4]))
    rem = np.round(np.asarray(state.info["remaining_mm"])).astype(int)
    if 2 <= t < 10:
        print(f"t {t:2d} rotate  g_env {np.round(g, 2)}  g_emp {np.round(dth / phi, 2)}  remaining_mm {rem}")
    elif t % 3 == 0:
        print(f"t {t:2d} push    g_env {np.round(g, 2)}  motion-theta deg {np.round(off).astype(int)}  "
              f"step_mm {np.round(np.linalg.norm(d, axis=1), 1)}  remaining_mm {rem}")
