"""Session 15 (CPU): does the refinement change a learned policy's steps where the policy already arrives?

The `cpu` training preset's policy (LSA on the default arch, 6+4-segment wire, grid SDF, mild randomisation,
60-step episodes; `python experiments/train.py --preset cpu --export DIR`), evaluated on N episodes (identical
reset keys in every row): plain (deterministic and sampled) and refined at several lambda with
(a) the experiments' NMPC (tip heading, H 20, fast solver) and (b) the lumen heading, H 5, v_ref 35 mm/s
(session 14's scripted-lane setting). The paper's claim to test: 29.3% fewer steps with the refinement.
Run: python lsa_refine_cpu.py POLICY_DIR [N] [OUT_JSON]
"""
import json
import sys
import time

import numpy as np

from endojax import evaluation as E
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import MILD_RANDOMISATION, make_env

E.enable_compilation_cache("/tmp/endojax_eval_cache")
pol_dir = sys.argv[1]
n = int(sys.argv[2]) if len(sys.argv) > 2 else 50
out_path = sys.argv[3] if len(sys.argv) > 3 else "lsa_refine_cpu.json"
env = make_env(default_arch(), targets=("lsa",), max_steps=60, n_body=6, n_tip=4, sdf="grid",
               **dict(MILD_RANDOMISATION))
preset = E.experiment_preset(False)
pol = E.load_policy_params(pol_dir)
keys = E.keys_for_target(env, "lsa", n, 0)
out = {"policy": pol_dir, "episodes": n, "rows": {}}


def report(name, res, sl):
    s = E.summarize(res, sl)
    out["rows"][name] = s
    print(f"{name:28s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
          f"{s['steps_success']['std']:.1f}  path {s['path_ratio']['mean']:.3f}  fail {s['failure_rate']:.2f}  "
          f"interv {s['intervention_norm']['mean']:.3f} dv {s['intervention_v_mm_s']['mean']:.1f}", flush=True)


lams = (0.0, 0.1, 0.3, 0.5)
settings = {"experiments NMPC (tip heading, H 20)": (),
            "lumen heading, H 5, v_ref 35": ("tip_heading=lumen", "horizon=5", "v_ref_mm_s=35.0")}
first = True
for label, ov in settings.items():
    rows = ([("det plain", False, False, 0.0), ("sto plain", True, False, 0.0)] if first else []) + \
        [(f"det refined l={lam}", False, True, lam) for lam in lams] + [("sto refined l=0.1", True, True, 0.1)]
    lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=lam) for _, s, r, lam in rows])
    ncfg = E.experiment_nmpc_config(env, preset, ov)
    ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size)
    t0 = time.time()
    res = ev.run(pol.params, lanes)
    print(f"== {label}: {lanes.size} lanes in {time.time() - t0:.0f} s (compile + run)", flush=True)
    for i, (name, *_rest) in enumerate(rows):
        report(f"{name} [{label}]" if _rest[1] else name, res, slice(i * n, (i + 1) * n))
    first = False
with open(out_path, "w") as f:
    json.dump(E.to_jsonable(out), f, indent=1)
print("wrote", out_path)
