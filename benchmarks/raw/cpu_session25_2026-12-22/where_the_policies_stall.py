"""Session 25 (CPU): where the per-target SAC policies' tips go on the default arch, in their training env: per
policy, a few deterministic and sampled episodes recorded (tip positions), and per recorded step the branch of
the nearest centreline point and the remaining geodesic path to the target. Shows where the policies stall.
Run: python where_the_policies_stall.py OUT_JSON POLICY_ROOT [N]   (POLICY_ROOT/<target>/policy)
"""
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.anatomy import vessel

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
E.enable_compilation_cache("/tmp/endojax_eval_cache")
preset = E.with_env_overrides(E.experiment_preset(False), ENVSET)
env = E.experiment_env(preset)
tree = env.tree if hasattr(env, "tree") else env.vessel_tree
n = int(sys.argv[3]) if len(sys.argv) > 3 else 2
names = tree.branch_names
out = {"episodes": n, "branches": list(names), "targets": {}}
ev = None
for t in sys.argv[4:] or E.TARGETS:
    keys = E.keys_for_target(env, t, n, 0)
    lanes = E.concat_lanes(E.make_lanes(keys), E.make_lanes(keys, stochastic=True))
    pol = E.load_policy_params(Path(sys.argv[2]) / t / "policy")
    ev = ev or E.make_evaluator(env, pol.spec, None, block=lanes.size, record=True)
    res = ev.run(pol.params, lanes)
    ti = tree.target_names.index(t)
    rows = []
    for i in range(lanes.size):
        m = int(res["traj_len"][i])
        tip = jnp.asarray(res["tip_mm"][i, :m])
        hit = vessel.closest_centreline(tree, tip)
        rem = np.asarray(vessel.remaining_path(tree, tip, ti))
        br = [names[b] for b in np.asarray(hit.branch)]
        # the branch sequence, run-length encoded: (branch, first step, last step)
        runs = []
        for k, b in enumerate(br):
            if runs and runs[-1][0] == b:
                runs[-1][2] = k
            else:
                runs.append([b, k, k])
        rows.append({"mode": "det" if i < n else "sampled", "success": bool(res["success"][i]),
                     "steps": int(res["steps"][i]), "path_ratio": float(res["path_ratio"][i]),
                     "remaining_mm_start_end_min": [float(rem[0]), float(rem[-1]), float(rem.min())],
                     "tip_end_mm": np.asarray(tip[-1]).round(1).tolist(), "branch_runs": runs,
                     "d_centreline_end_mm": float(np.asarray(hit.dist_mm)[-1])})
        r = rows[-1]
        print(f"{t:5s} {r['mode']:7s} success {r['success']} steps {r['steps']:3d} path {r['path_ratio']:.2f} "
              f"remaining start/end/min {rem[0]:.0f}/{rem[-1]:.0f}/{rem.min():.0f} mm  tip end {r['tip_end_mm']}  "
              f"branches {[(b, s, e) for b, s, e in runs]}", flush=True)
    out["targets"][t] = rows
Path(sys.argv[1]).write_text(json.dumps(out, indent=1))
print("wrote", sys.argv[1])
