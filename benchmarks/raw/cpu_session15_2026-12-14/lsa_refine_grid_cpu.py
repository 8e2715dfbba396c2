"""Session 15 (CPU), after lsa_refine_cpu.py: the lumen-heading refinement (H 5, v_ref 35 mm/s) on the `cpu`
preset's LSA policy over a finer lambda grid and 50 episodes (identical reset keys in every row), deterministic
and sampled; then the consistency of 20 sampled rollouts from ONE start (same reset key, policy keys differ),
plain against refined, spread about the mean trajectory (arc-length aligned, endojax.metrics).
Run: python lsa_refine_grid_cpu.py POLICY_DIR [N] [OUT_JSON]
Other tasks by environment variables: TARGET (lsa), MAX_STEPS (60), SDF (grid), LAMS (0,0.1,0.2,0.3,0.4,0.5),
SLAMS (sampled rows: 0.1,0.2,0.3), NMPC (comma-separated --nmpc overrides of the experiments' NMPC; the lumen
heading, H 5 and v_ref 35 unless told), CONS (0: no consistency rollouts); e.g. the gpu-arch LCCA policy:
TARGET=lcca MAX_STEPS=200; the method's tip model: NMPC=tip_heading=tip,horizon=20,v_ref_mm_s=15.0.
"""
import os
import json
import sys
import time

import jax
import numpy as np

from endojax import evaluation as E
from endojax import metrics as M
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import MILD_RANDOMISATION, make_env

E.enable_compilation_cache("/tmp/endojax_eval_cache")
pol_dir = sys.argv[1]
n = int(sys.argv[2]) if len(sys.argv) > 2 else 50
out_path = sys.argv[3] if len(sys.argv) > 3 else "lsa_refine_grid_cpu.json"
target = os.environ.get("TARGET", "lsa")
env = make_env(default_arch(), targets=(target,), max_steps=int(os.environ.get("MAX_STEPS", 60)), n_body=6, n_tip=4,
               sdf=os.environ.get("SDF", "grid"),
               **dict(MILD_RANDOMISATION))
preset = E.experiment_preset(False)
pol = E.load_policy_params(pol_dir)
keys = E.keys_for_target(env, target, n, 0)
overrides = tuple(x for x in os.environ.get("NMPC", "tip_heading=lumen,horizon=5,v_ref_mm_s=35.0").split(",") if x)
ncfg = E.experiment_nmpc_config(env, preset, overrides)
out = {"policy": pol_dir, "episodes": n, "target": target, "env": repr(env.config),
       "nmpc": "experiments' fast NMPC with " + ", ".join(overrides), "nmpc_config": repr(ncfg),
       "rows": {}, "consistency": {}}

lams = tuple(float(x) for x in os.environ.get("LAMS", "0,0.1,0.2,0.3,0.4,0.5").split(","))
slams = tuple(float(x) for x in os.environ.get("SLAMS", "0.1,0.2,0.3").split(","))
rows = [("det plain", False, False, 0.0), ("sto plain", True, False, 0.0)] + \
    [(f"det refined l={lam}", False, True, lam) for lam in lams] + \
    [(f"sto refined l={lam}", True, True, lam) for lam in slams]
lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=lam) for _, s, r, lam in rows])
ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size, record=True)
t0 = time.time()
res = ev.run(pol.params, lanes)
print(f"{lanes.size} lanes in {time.time() - t0:.0f} s (compile + run)", flush=True)
plain_steps = {}
for i, (name, sto, on, lam) in enumerate(rows):
    sl = slice(i * n, (i + 1) * n)
    s = E.summarize(res, sl)
    st = M.steps_of_successes(res["steps"][sl], res["success"][sl])
    if not on:
        plain_steps[sto] = st
    t = M.welch_t_test(st, plain_steps[sto]) if on and len(st) > 1 else None
    out["rows"][name] = {**s, "welch_vs_plain": t}
    red = (1 - s["steps_success"]["mean"] / np.mean(plain_steps[sto])) * 100 if len(st) else float("nan")
    print(f"{name:22s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
          f"{s['steps_success']['std']:.1f} ({red:+.1f}% fewer than plain)  path {s['path_ratio']['mean']:.3f}  "
          f"fail {s['failure_rate']:.2f}  interv {s['intervention_norm']['mean']:.3f} dv "
          f"{s['intervention_v_mm_s']['mean']:.1f}  wall force {s['wall_force_mean_un']['mean']:.0f} uN"
          + (f"  Welch p {t['p']:.2g}" if t else ""), flush=True)

# Consistency: 20 sampled rollouts from one start (reset key 0), plain and refined at 0.1 / 0.3.
R = 20 if os.environ.get("CONS", "1") != "0" else 0  # (CONS=0: skipped)
if R:
    one = np.repeat(keys[:1], R, axis=0)
    pkeys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(np.arange(R)))
    crow = [("plain", False, 0.0), ("refined l=0.1", True, 0.1), ("refined l=0.3", True, 0.3)]
    clanes = E.concat_lanes(*[E.make_lanes(one, pkeys, stochastic=True, refine_on=on, lambda_mpc=lam) for _, on, lam in crow])
    res = E.make_evaluator(env, pol.spec, ncfg, block=clanes.size, record=True).run(pol.params, clanes)
    for i, (name, on, lam) in enumerate(crow):
        sl = slice(i * R, (i + 1) * R)
        sp = M.trajectory_consistency(res["tip_mm"][sl], res["traj_len"][sl], align="arclength")
        out["consistency"][name] = {"success": M.success_rate(res["success"][sl]),
                                    "steps": M.mean_std(res["steps"][sl]), **sp}
        print(f"consistency {name:14s} success {int(np.sum(res['success'][sl]))}/{R} steps {np.mean(res['steps'][sl]):.1f} +- "
              f"{np.std(res['steps'][sl]):.1f}  " + "  ".join(f"{k} {sp[k]:.2f}" for k in ("sigma_x", "sigma_y", "sigma_z", "sigma_w_xy", "sigma_w_xz", "sigma_w_3d")),
              flush=True)
with open(out_path, "w") as f:
    json.dump(E.to_jsonable(out), f, indent=1)
print("wrote", out_path)
