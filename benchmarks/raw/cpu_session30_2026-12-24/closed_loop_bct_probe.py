"""A closed-loop script for the BCT target: push; whenever the tip's nearest centreline point lies in a wrong
branch (LSA or LCCA) at least DEPTH_MM past the branch's start (argv[2], default 0: any), retract for 3 frames while turning the J by `turn`, then push again. First turn theta1 as in
scripted_bct_probe.py. The experiments' env with the session-24 LCCA settings. Usage: python closed_loop_bct_probe.py [steps [depth_mm]]"""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.anatomy import vessel

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
LANES = [(t1, turn) for t1 in (0.0, 30.0, 45.0, 60.0, 90.0, 180.0) for turn in (60.0, -60.0)]
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 150
DEPTH_MM = float(sys.argv[2]) if len(sys.argv) > 2 else 0.0
preset = E.with_env_overrides(E.with_env_overrides(E.experiment_preset(False), ENVSET), [f"max_steps={steps}"])
env = E.experiment_env(preset)
tree = env.tree if hasattr(env, "tree") else env.vessel_tree
names = tree.branch_names
wrong = np.array([names.index("lsa"), names.index("lcca")])
n = len(LANES)
reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
frame_rad = env.wire.omega_max_rad_s / env.config.control_hz
state = reset(E.keys_for_target(env, "bct", n, 0))
back = np.zeros(n, int)  # frames of retraction left
retries = np.zeros(n, int)
reached, failed = np.zeros(n, bool), np.zeros(n, bool)
least = np.full(n, np.inf)
done_at = np.full(n, steps)
t0 = time.perf_counter()
for t in range(steps):
    tip = jnp.asarray(state.info["tip_mm"])
    hit = vessel.closest_centreline(tree, tip)
    br = np.where(np.asarray(hit.arc_mm) >= DEPTH_MM, np.asarray(hit.branch), -1)
    a = np.zeros((n, 2), np.float32)
    for i, (t1, turn) in enumerate(LANES):
        if t < 2:
            a[i] = (1.0, 0.0)
        elif t < 10:
            a[i] = (0.0, np.deg2rad(t1) / (8 * frame_rad))
        elif back[i] > 0:
            a[i] = (-1.0, np.deg2rad(turn) / (3 * frame_rad))
            back[i] -= 1
        elif br[i] in wrong:
            back[i], retries[i] = 2, retries[i] + 1
            a[i] = (-1.0, np.deg2rad(turn) / (3 * frame_rad))
        else:
            a[i] = (1.0, 0.0)
    live = ~(reached | failed)
    state = step(state, jnp.asarray(np.clip(a, -1, 1)))
    ok, bad = live & (np.asarray(state.metrics["success"]) > 0), live & (np.asarray(state.metrics["failure"]) > 0)
    done_at[ok | bad] = t + 1
    reached |= ok
    failed |= bad
    least = np.minimum(least, np.where(live, np.asarray(state.info["remaining_mm"]), np.inf))
    if t % 25 == 24:
        print(f"step {t + 1}: {time.perf_counter() - t0:.0f} s, reached {reached.sum()}, failed {failed.sum()}, "
              f"least remaining {np.round(least, 1).tolist()}", flush=True)
    if not live.any():
        break
for i, (t1, turn) in enumerate(LANES):
    print(f"theta1 {t1:5.0f} turn {turn:5.0f}: {'REACHED' if reached[i] else 'failed' if failed[i] else 'no'} "
          f"steps {done_at[i]:3d} retries {retries[i]:3d} least remaining {least[i]:6.1f} mm", flush=True)
print(f"reached {reached.sum()}/{n}, failed {failed.sum()}/{n}; wall {time.perf_counter() - t0:.0f} s; "
      f"device {jax.devices()[0].device_kind}", flush=True)
