"""Can an open-loop insert / turn / insert script reach the BCT target of the default arch at all?

No policy has reached the BCT (sessions 25-30): the SAC policies stop in the LSA ostium, the first branch on the
way. This probe asks whether the wire can get there under simple scripts, in the experiments' env (full preset,
the LCCA settings of session 24: no randomisation, start insertion drawn over 10 mm):

  push 2 frames; turn the J by theta1 in 8 frames; push at full speed; once the tip's remaining path to the BCT
  target is within SWITCH_MM of its value at the BCT ostium, turn by theta2 in 8 frames; push to the end.

Per lane: reached, steps, least remaining path, and the run-length encoded branch of the tip's nearest centreline
point. Usage: python scripted_bct_probe.py OUT.json [steps [theta1_deg,... theta2_deg,... switch_mm]]
(switch_mm: the remaining path at which theta2 is turned; default the BCT ostium's + SWITCH_MM).
"""

import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.anatomy import vessel

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
THETA1 = np.deg2rad(np.arange(-150, 181, 30.0))  # 12 first turns
THETA2 = np.deg2rad(np.array([0.0, 90.0, 180.0, -90.0]))
SWITCH_MM = 10.0

steps = int(sys.argv[2]) if len(sys.argv) > 2 else 120
if len(sys.argv) > 5:
    THETA1 = np.deg2rad(np.array([float(v) for v in sys.argv[3].split(",")]))
    THETA2 = np.deg2rad(np.array([float(v) for v in sys.argv[4].split(",")]))
preset = E.with_env_overrides(E.experiment_preset(False), ENVSET)
preset = E.with_env_overrides(preset, [f"max_steps={steps}"])
env = E.experiment_env(preset)
tree = env.tree if hasattr(env, "tree") else env.vessel_tree
names = tree.branch_names
ti = tree.target_names.index("bct")
bi = names.index("bct")
nodes = np.nonzero(np.asarray(tree.node_branch) == bi)[0]
root = nodes[np.argmin(np.asarray(tree.node_arc_mm)[nodes])]
ostium_rem = float(np.asarray(tree.geo_mm)[ti, root])
switch_at_mm = float(sys.argv[5]) if len(sys.argv) > 5 else ostium_rem + SWITCH_MM
print(f"BCT ostium: remaining path {ostium_rem:.1f} mm (node {root}); switch at <= {switch_at_mm:.1f} mm",
      flush=True)

lanes = [(t1, t2) for t1 in THETA1 for t2 in THETA2]
n = len(lanes)
keys = E.keys_for_target(env, "bct", n, 0)
reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
frame_rad = env.wire.omega_max_rad_s / env.config.control_hz
state = reset(keys)
switched_at = np.full(n, -1)
reached = np.zeros(n, bool)
failed = np.zeros(n, bool)
done_at = np.full(n, steps)
least = np.full(n, np.inf)
tips = []
t0 = time.perf_counter()
for t in range(steps):
    rem = np.asarray(state.info["remaining_mm"])
    new = (switched_at < 0) & (t >= 10) & (rem <= switch_at_mm)
    switched_at[new] = t
    a = np.zeros((n, 2), np.float32)
    for i, (t1, t2) in enumerate(lanes):
        if t < 2:
            a[i] = (1.0, 0.0)
        elif t < 10:
            a[i] = (0.0, t1 / (8 * frame_rad))
        elif switched_at[i] >= 0 and t < switched_at[i] + 8:
            a[i] = (0.0, t2 / (8 * frame_rad))
        else:
            a[i] = (1.0, 0.0)
    live = ~(reached | failed)
    state = step(state, jnp.asarray(np.clip(a, -1, 1)))
    ok = live & (np.asarray(state.metrics["success"]) > 0)
    bad = live & (np.asarray(state.metrics["failure"]) > 0)
    done_at[ok | bad] = t + 1
    reached |= ok
    failed |= bad
    least = np.minimum(least, np.where(live, np.asarray(state.info["remaining_mm"]), np.inf))
    tips.append(np.asarray(state.info["tip_mm"]))
    if t % 20 == 0:
        print(f"step {t}: {time.perf_counter() - t0:.0f} s, reached {reached.sum()}, failed {failed.sum()}, "
              f"least remaining {least.min():.1f} mm", flush=True)
    if not live.any():
        break
tips = np.stack(tips, 1)  # (n, T, 3)
rows = []
for i, (t1, t2) in enumerate(lanes):
    m = int(done_at[i])
    hit = vessel.closest_centreline(tree, jnp.asarray(tips[i, :m]))
    runs = []
    for k, b in enumerate(names[b] for b in np.asarray(hit.branch)):
        if runs and runs[-1][0] == b:
            runs[-1][2] = k
        else:
            runs.append([b, k, k])
    rows.append({"theta1_deg": round(float(np.rad2deg(t1))), "theta2_deg": round(float(np.rad2deg(t2))),
                 "reached": bool(reached[i]), "failed": bool(failed[i]), "steps": m,
                 "switched_at": int(switched_at[i]), "least_remaining_mm": round(float(least[i]), 1),
                 "branch_runs": runs})
    print(f"theta1 {rows[-1]['theta1_deg']:5d} theta2 {rows[-1]['theta2_deg']:5d}: "
          f"{'REACHED' if reached[i] else 'failed' if failed[i] else 'no'} steps {m:3d} switch {switched_at[i]:3d} "
          f"least {least[i]:6.1f} mm  {[(b, s, e) for b, s, e in runs]}", flush=True)
print(f"reached {reached.sum()}/{n}, failed {failed.sum()}/{n}; wall {time.perf_counter() - t0:.0f} s; "
      f"device {jax.devices()[0].device_kind}", flush=True)
json.dump({"ostium_remaining_mm": ostium_rem, "switch_at_remaining_mm": switch_at_mm, "steps": steps, "lanes": rows,
           "envset": ENVSET, "device": jax.devices()[0].device_kind}, open(sys.argv[1], "w"), indent=1)
