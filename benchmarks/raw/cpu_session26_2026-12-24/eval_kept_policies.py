"""Session 26 (CPU): the session-26 H100 per-target SAC run's kept best policies (compare_anatomies --train-only
--algo sac --per-target, 524,288 env steps per target, kept by the deterministic evaluation every 3 chunks and at
the end of the call; the ENVSET below) on their own targets in the env they were trained in, on compare_anatomies'
reset keys (keys_for_target(env, t, n, 0)): the four SAC rows compare_anatomies reports (deterministic and sampled,
each unrefined and refined at lambda 0.1), without DDPG (not trained this session).
Run: python eval_kept_policies.py OUT_JSON RUN_ROOT N TARGET [TARGET ...]   (RUN_ROOT/<target>/best_policy or policy)
"""
import json
import sys
import time
from pathlib import Path

from endojax import evaluation as E

ENVSET = ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
          "initial_insertion_extra_mm=10.0"]
E.enable_compilation_cache("/tmp/endojax_eval_cache")
preset = E.with_env_overrides(E.experiment_preset(False), ENVSET)
env = E.experiment_env(preset)
n = int(sys.argv[3])
lam = preset.lambda_selected
rows = [("SAC", False, False, 0.0), ("Ours", False, True, lam), ("SAC sampled", True, False, 0.0),
        ("Ours sampled", True, True, lam)]
ncfg = E.experiment_nmpc_config(env, preset)
out = {"episodes": n, "reset_keys": f"keys_for_target(env, t, {n}, 0)", "env_kw": dict(preset.env_kw),
       "lambda_mpc": lam, "run_root": sys.argv[2], "hardware": E.hardware(), "targets": {}}
ev = None
for t in sys.argv[4:]:
    path, sel = E.policy_source(Path(sys.argv[2]) / t)
    pol = E.load_policy_params(path)
    keys = E.keys_for_target(env, t, n, 0)
    lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=la) for _, s, r, la in rows])
    ev = ev or E.make_evaluator(env, pol.spec, ncfg, block=lanes.size)
    t0 = time.time()
    res = ev.run(pol.params, lanes)
    print(f"== {t} ({sel}): {lanes.size} lanes in {time.time() - t0:.0f} s (compile included on the first)", flush=True)
    out["targets"][t] = {"selected": sel, "rollout_s": time.time() - t0}
    for i, (name, *_r) in enumerate(rows):
        s = E.summarize(res, slice(i * n, (i + 1) * n))
        out["targets"][t][name] = s
        print(f"{t:5s} {name:12s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
              f"{s['steps_success']['std']:.1f}  path {s['path_ratio']['mean']:.3f}  return {s['return']['mean']:.3f}  "
              f"fail {s['failure_rate']:.2f}", flush=True)
    Path(sys.argv[1]).write_text(json.dumps(E.to_jsonable(out), indent=1))
print("wrote", sys.argv[1])
