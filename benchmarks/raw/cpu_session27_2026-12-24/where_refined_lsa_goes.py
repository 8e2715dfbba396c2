"""Session 27 (CPU): where the deterministic SAC policy for the LSA (session 26's kept best, 524,288 env steps,
H100) goes when refined at lambda 0.1, which on the H200 reached the LSA in 2 of 50 episodes against 50/50
unrefined (benchmarks/experiments_full_nvidia-h200_2026-12-24/compare_anatomies/). Two episodes of
compare_anatomies' reset keys, deterministic, unrefined and refined, in the env of the run (ENVSET); per lane the
tip's end point, its nearest centreline branch, and every 10th step's tip position.
Run: python where_refined_lsa_goes.py POLICY_FOLDER OUT_JSON
"""
import json
import sys
import time

import numpy as np

from endojax import evaluation as E

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
preset = E.with_env_overrides(E.experiment_preset(False), ENVSET)
env = E.experiment_env(preset)
pol = E.load_policy_params(sys.argv[1])
keys = E.keys_for_target(env, "lsa", 2, 0)
lam = preset.lambda_selected
lanes = E.concat_lanes(E.make_lanes(keys), E.make_lanes(keys, refine_on=True, lambda_mpc=lam))
ev = E.make_evaluator(env, pol.spec, E.experiment_nmpc_config(env, preset), block=lanes.size, record=True)
t0 = time.time()
r = ev.run(pol.params, lanes)
tree = env.tree
pos, branch = np.asarray(tree.node_pos_mm), np.asarray(tree.node_branch)
names = [b for b in getattr(tree, "branch_names", [])] or None
out = {"hardware": E.hardware(), "lambda_mpc": lam, "rollout_s": time.time() - t0, "lanes": []}
for i, name in enumerate(["SAC ep0", "SAC ep1", "Ours ep0", "Ours ep1"]):
    n = int(r["traj_len"][i])
    tip = np.asarray(r["tip_mm"][i][:n])
    end = tip[-1]
    nb = int(branch[np.argmin(np.linalg.norm(pos - end, axis=1))])
    rec = {"lane": name, "success": bool(r["success"][i]), "failure": bool(r["failure"][i]), "steps": n - 1,
           "path_ratio": float(r["path_ratio"][i]), "inserted_mm": float(r["inserted_mm"][i]),
           "end_tip_mm": end.round(1).tolist(), "end_nearest_branch": names[nb] if names else nb,
           "intervention_v_mm_s_mean": float(r["intervention_v_mm_s_mean"][i]),
           "nmpc_d_violation_max_mm": float(r["nmpc_d_violation_max_mm"][i]),
           "tip_every_10_steps_mm": tip[::10].round(1).tolist()}
    out["lanes"].append(rec)
    print({k: v for k, v in rec.items() if k != "tip_every_10_steps_mm"}, flush=True)
open(sys.argv[2], "w").write(json.dumps(out, indent=1))
