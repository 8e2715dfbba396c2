"""Session 27 (CPU): the per-step intent and executed command (Evaluator record=True: "u_rl", "u_exec") of session
26's kept best LSA policy on compare_anatomies' first LSA episode, deterministic and sampled, each unrefined and
refined at lambda 0.1, in the run's env (ENVSET): why the NMPC changes the deterministic intents so much more.
Run: python refined_intents_lsa.py POLICY_FOLDER OUT_JSON [NMPC_OVERRIDE ...]   (e.g. v_ref_mm_s=5.0, as --nmpc)
"""
import json
import sys

import numpy as np

from endojax import evaluation as E

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
preset = E.with_env_overrides(E.experiment_preset(False), ENVSET)
env = E.experiment_env(preset)
pol = E.load_policy_params(sys.argv[1])
keys = E.keys_for_target(env, "lsa", 1, 0)
lam = preset.lambda_selected
rows = [("SAC", False, False), ("Ours", False, True), ("SAC sampled", True, False), ("Ours sampled", True, True)]
lanes = E.concat_lanes(*(E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=lam if r else 0.0) for _, s, r in rows))
ncfg = E.experiment_nmpc_config(env, preset, sys.argv[3:])
ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size, record=True)
r = ev.run(pol.params, lanes)
out = {"hardware": E.hardware(), "lambda_mpc": lam, "nmpc_overrides": sys.argv[3:], "lanes": {}}
for i, (name, *_f) in enumerate(rows):
    n = int(r["length"][i])
    out["lanes"][name] = {"success": bool(r["success"][i]), "steps": n, "u_rl": r["u_rl"][i, :n].round(2).tolist(),
                          "u_exec": r["u_exec"][i, :n].round(2).tolist(), "tip_mm": r["tip_mm"][i, :n + 1].round(1).tolist()}
    u, x = r["u_rl"][i, :n], r["u_exec"][i, :n]
    print(f"{name:13s} success {bool(r['success'][i])} steps {n}: intent v {u[:, 0].mean():.1f} mm/s (|omega| "
          f"{np.abs(u[:, 1]).mean():.2f} rad/s), executed v {x[:, 0].mean():.1f} (|omega| {np.abs(x[:, 1]).mean():.2f}); "
          f"|dv| {np.abs(x[:, 0] - u[:, 0]).mean():.1f}, |domega| {np.abs(x[:, 1] - u[:, 1]).mean():.2f}", flush=True)
    for t in range(0, min(n, 60), 4):
        print(f"   t={t:3d} u_rl ({u[t, 0]:6.1f}, {u[t, 1]:5.2f})  u_exec ({x[t, 0]:6.1f}, {x[t, 1]:5.2f})  tip "
              f"{np.round(r['tip_mm'][i, t + 1], 1).tolist()}", flush=True)
open(sys.argv[2], "w").write(json.dumps(out))
