"""Session 29 (CPU): why the LSA ablation dips at lambda 0.3-0.5 and recovers at 0.6-0.8 (GPU, both seeds).
The per-step intent and executed command (Evaluator record=True) of session 26's kept best LSA SAC policy,
deterministic, on the ablation's LSA episode 0 (seed 0; on the H200 it failed at lambda 0.4 after 200 steps
with path ratio 0.06, and arrived at 0.7 in 32 steps), unrefined and refined at each given lambda, in the run's
env (ENVSET) with the full preset's NMPC (reference at the intent's speed, at most 35 mm/s).
Run: python refined_intents_lambda.py POLICY_FOLDER OUT_JSON LAMBDA [LAMBDA ...] [KEY=VALUE ...]  (NMPC overrides, as --nmpc)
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
lams = [float(x) for x in sys.argv[3:] if "=" not in x]
overrides = [x for x in sys.argv[3:] if "=" in x]
rows = [("RL only", 0.0, False)] + [(f"lambda={lam}", lam, True) for lam in lams]
lanes = E.concat_lanes(*(E.make_lanes(keys, refine_on=on, lambda_mpc=lam) for _, lam, on in rows))
ncfg = E.experiment_nmpc_config(env, preset, overrides)
ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size, record=True)
r = ev.run(pol.params, lanes)
out = {"hardware": E.hardware(), "nmpc_overrides": overrides, "nmpc_config": ncfg.__dict__, "compile_plus_first_block_s": ev.compile_s, "lanes": {}}
for i, (name, lam, _on) in enumerate(rows):
    n = int(r["length"][i])
    u, x, tip = r["u_rl"][i, :n], r["u_exec"][i, :n], r["tip_mm"][i, :n + 1]
    out["lanes"][name] = {"success": bool(r["success"][i]), "steps": n, "path_ratio": float(r["path_ratio"][i]),
                          "u_rl": u.round(2).tolist(), "u_exec": x.round(2).tolist(), "tip_mm": tip.round(1).tolist()}
    print(f"{name:11s} success {bool(r['success'][i])} steps {n} path ratio {float(r['path_ratio'][i]):.2f}: "
          f"intent v {u[:, 0].mean():.1f} mm/s, executed v {x[:, 0].mean():.1f}; |dv| {np.abs(x[:, 0] - u[:, 0]).mean():.1f}, "
          f"|domega| {np.abs(x[:, 1] - u[:, 1]).mean():.2f}; final tip {tip[-1].round(1).tolist()}", flush=True)
    for t in range(0, min(n, 48), 3):
        print(f"   t={t:3d} u_rl ({u[t, 0]:6.1f}, {u[t, 1]:5.2f})  u_exec ({x[t, 0]:6.1f}, {x[t, 1]:5.2f})  tip "
              f"{np.round(tip[t + 1], 1).tolist()}", flush=True)
open(sys.argv[2], "w").write(json.dumps(E.to_jsonable(out)))
