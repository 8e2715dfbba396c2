"""Prepared in session 13, NOT YET RUN (no per-target policies on this machine): a CPU check of per-target SAC
policies trained on a GPU (`PERT=1 ... gpu_src/train2.sh`, then `cat pol.tgz.* | tar -xzf - -C runs/gpu_policies`):
each policy on its own target, plain (det, sampled) and refined at lambda 0.1 with the experiments NMPC, v_min 0 and
-35 mm/s (the retraction failures of session 9 not re-measured since the guard fix). As the session-10 script quoted in
benchmarks/raw/cpu_session10_2026-12-14/cpu_eval_sac_h100_1M.txt. Run: python eval_per_target_policies.py runs/gpu_policies/sac [n]
"""
import sys, time, json, numpy as np
import jax
from endojax import evaluation as E
E.enable_compilation_cache("/tmp/endojax_eval_cache")
root, n = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 3
preset = E.experiment_preset(False)
env = E.experiment_env(preset)
out = {}
for vmin in (0.0, -35.0):
    ncfg = E.nmpc_config_for_env(env, **{**dict(preset.nmpc_kw), "v_min_mm_s": vmin})
    rows = [("det plain", False, False), ("sto plain", True, False), ("det ours", False, True), ("sto ours", True, True)]
    if vmin:
        rows = rows[2:]
    ev = None
    for t in E.TARGETS:
        pol = E.load_policy_params(f"{root}/{t}/policy")
        k = E.keys_for_target(env, t, n, 0)
        lanes = E.concat_lanes(*[E.make_lanes(k, stochastic=s, refine_on=r, lambda_mpc=0.1) for _, s, r in rows])
        ev = ev or E.make_evaluator(env, pol.spec, ncfg, block=lanes.size)
        t0 = time.time(); r = ev.run(pol.params, lanes)
        print(f"v_min {vmin} target {t}: {time.time() - t0:.0f} s, {lanes.size} lanes", flush=True)
        for i, (name, _, _) in enumerate(rows):
            sl = slice(i * n, (i + 1) * n)
            d = {kk: np.asarray(v)[sl].tolist() for kk, v in r.items() if kk in ("success", "failure", "path_ratio", "length", "intervention_norm_mean", "intervention_v_mm_s_mean")}
            out[f"{name} vmin{vmin:g}/{t}"] = d
            print(name, f"vmin {vmin:g}", t, "succ", np.mean(d["success"]), "fail", np.mean(d["failure"]), "pr", np.round(d["path_ratio"], 2),
                  "len", d["length"], "dv", np.round(d["intervention_v_mm_s_mean"], 1), flush=True)
json.dump(out, open("eval_per_target_policies.json", "w"))
