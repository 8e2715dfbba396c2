"""Session 24 (CPU): the session-24 H200 LCCA policy (trained without randomisation, start insertion spread 10 mm)
evaluated in the experiments' full-mode env as the preset has it (mild randomisation: stiffness x0.8-1.2, friction
0.05-0.15, 5% actuator noise; no start spread), on the ablation's reset keys (keys_for_target(env, 'lcca', n, 0)):
does the policy carry over to the env the comparison across targets uses by default?
Run: python eval_lcca_policy_in_preset_env.py OUT_JSON POLICY_DIR [N]
"""
import json
import sys
import time
from pathlib import Path

from endojax import evaluation as E

E.enable_compilation_cache("/tmp/endojax_eval_cache")
preset = E.experiment_preset(False)
env = E.experiment_env(preset)
n = int(sys.argv[3]) if len(sys.argv) > 3 else 30
keys = E.keys_for_target(env, "lcca", n, 0)
rows = [("det plain", False, False, 0.0), ("sto plain", True, False, 0.0), ("det refined l=0.2", False, True, 0.2)]
lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=lam) for _, s, r, lam in rows])
pol = E.load_policy_params(sys.argv[2])
ev = E.make_evaluator(env, pol.spec, E.experiment_nmpc_config(env, preset), block=lanes.size)
t0 = time.time()
res = ev.run(pol.params, lanes)
print(f"== {sys.argv[2]}: {lanes.size} lanes in {time.time() - t0:.0f} s (compile included)", flush=True)
out = {"episodes": n, "reset_keys": f"keys_for_target(env, 'lcca', {n}, 0)", "env_kw": dict(preset.env_kw),
       "policy": sys.argv[2], "rows": {}}
for i, (name, *_r) in enumerate(rows):
    s = E.summarize(res, slice(i * n, (i + 1) * n))
    out["rows"][name] = s
    print(f"{name:20s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
          f"{s['steps_success']['std']:.1f}  path {s['path_ratio']['mean']:.3f}  fail {s['failure_rate']:.2f}", flush=True)
Path(sys.argv[1]).write_text(json.dumps(E.to_jsonable(out), indent=1))
print("wrote", sys.argv[1])
