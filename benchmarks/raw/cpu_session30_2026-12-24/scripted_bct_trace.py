"""One open-loop script per first turn (push 2, turn theta1 in 8 frames, push at full speed), BCT target, the
experiments' env with the session-24 LCCA settings: per 5 steps the inserted length, the tip's remaining path to
the BCT target, its nearest branch and its height, to see whether the wire advances or jams (scripted_bct_probe.py
found no script past the LCCA ostium). Usage: python scripted_bct_trace.py [steps]"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.anatomy import vessel

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
THETA1 = np.deg2rad(np.array([0.0, 30.0, 90.0, 180.0]))
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 60
preset = E.with_env_overrides(E.with_env_overrides(E.experiment_preset(False), ENVSET), [f"max_steps={steps}"])
env = E.experiment_env(preset)
tree = env.tree if hasattr(env, "tree") else env.vessel_tree
names = tree.branch_names
n = len(THETA1)
reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
frame_rad = env.wire.omega_max_rad_s / env.config.control_hz
state = reset(E.keys_for_target(env, "bct", n, 0))
print(f"control {env.config.control_hz} Hz, v_max {env.wire.v_insert_max_mm_s} mm/s, wire {env.wire.length_mm} mm; "
      f"targets {tree.target_names} at {np.asarray(tree.target_pos_mm).round(1).tolist()}", flush=True)
for t in range(steps):
    a = np.array([(1.0, 0.0) if (t < 2 or t >= 10) else (0.0, th / (8 * frame_rad)) for th in THETA1], np.float32)
    state = step(state, jnp.asarray(a))
    if t % 5 == 4:
        tip = np.asarray(state.info["tip_mm"])
        br = [names[b] for b in np.asarray(vessel.closest_centreline(tree, jnp.asarray(tip)).branch)]
        for i in range(n):
            print(f"t {t + 1:3d} theta1 {np.rad2deg(THETA1[i]):4.0f}: inserted {float(state.metrics['inserted_mm'][i]):6.1f} mm "
                  f"remaining {float(state.info['remaining_mm'][i]):6.1f} mm  tip {tip[i].round(1).tolist()} ({br[i]})  "
                  f"done {int(state.done[i])}", flush=True)
