"""Session 25 (CPU): the session-25 H100 per-target SAC policies (compare_anatomies --train-only --algo sac
--per-target, 1,441,792 env steps per target, the ENVSET below) evaluated on their own targets in the env they
were trained in, on compare_anatomies' reset keys (keys_for_target(env, t, n, 0)): deterministic unrefined
("SAC") and refined at lambda 0.1 ("Ours"), the rows compare_anatomies would report, without DDPG (not trained);
with "sampled" after N the sampled rows instead ("SAC sampled", "Ours sampled"), for the targets named after it.
Run: python eval_sac_per_target.py OUT_JSON POLICY_ROOT [N [sampled [TARGET ...]]]   (POLICY_ROOT/<target>/policy)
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
n = int(sys.argv[3]) if len(sys.argv) > 3 else 20
lam = preset.lambda_selected
sampled = len(sys.argv) > 4 and sys.argv[4] == "sampled"
rows = [("SAC sampled", True, False, 0.0), ("Ours sampled", True, True, lam)] if sampled else \
    [("SAC", False, False, 0.0), ("Ours", False, True, lam)]
targets = sys.argv[5:] or E.TARGETS
ncfg = E.experiment_nmpc_config(env, preset)
out = {"episodes": n, "reset_keys": f"keys_for_target(env, t, {n}, 0)", "env_kw": dict(preset.env_kw),
       "lambda_mpc": lam, "policy_root": sys.argv[2], "targets": {}}
ev = None
for t in targets:
    keys = E.keys_for_target(env, t, n, 0)
    lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=la) for _, s, r, la in rows])
    pol = E.load_policy_params(Path(sys.argv[2]) / t / "policy")
    ev = ev or E.make_evaluator(env, pol.spec, ncfg, block=lanes.size)
    t0 = time.time()
    res = ev.run(pol.params, lanes)
    print(f"== {t}: {lanes.size} lanes in {time.time() - t0:.0f} s (compile included on the first)", flush=True)
    out["targets"][t] = {}
    for i, (name, *_r) in enumerate(rows):
        s = E.summarize(res, slice(i * n, (i + 1) * n))
        out["targets"][t][name] = s
        print(f"{t:5s} {name:12s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
              f"{s['steps_success']['std']:.1f}  path {s['path_ratio']['mean']:.3f}  return {s['return']['mean']:.3f}  "
              f"fail {s['failure_rate']:.2f}", flush=True)
    Path(sys.argv[1]).write_text(json.dumps(E.to_jsonable(out), indent=1))
print("wrote", sys.argv[1])
