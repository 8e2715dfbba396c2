"""Session 21 (CPU): the two H100-trained gpu-arch policies of session 21 (fixed arch, LCCA, no randomisation,
start insertion drawn in [0, 10] mm extra), evaluated on 50 reset keys the trainer never evaluated on
(`keys_for_target(env, "lcca", 50, 1000)`; the trainer's own evaluation used its eval_seed): deterministic and
sampled, plain and refined (the experiments' NMPC at lambda 0.1 and 0.5).
Run: python eval_gpu_policies_cpu.py OUT_JSON POLICY_DIR...
"""
import importlib.util
import json
import sys
import time
from pathlib import Path

from endojax import evaluation as E

E.enable_compilation_cache("/tmp/endojax_eval_cache")
spec = importlib.util.spec_from_file_location("endojax_train_cli", "experiments/train.py")
mod = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = mod
spec.loader.exec_module(mod)
env = mod.PRESETS["gpu-arch"].make_env(stiffness_scale_range=(1.0, 1.0), friction_range=None, action_noise_std=0.0,
                                       initial_insertion_extra_mm=10.0)
n = 50
keys = E.keys_for_target(env, "lcca", n, 1000)
rows = [("det plain", False, False, 0.0), ("sto plain", True, False, 0.0),
        ("det refined l=0.1", False, True, 0.1), ("det refined l=0.5", False, True, 0.5)]
lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=s, refine_on=r, lambda_mpc=lam) for _, s, r, lam in rows])
preset = E.experiment_preset(False)
out = {"episodes": n, "reset_keys": "keys_for_target(env, 'lcca', 50, 1000)", "policies": {}}
ev = None
for pol_dir in sys.argv[2:]:
    pol = E.load_policy_params(pol_dir)
    if ev is None:
        ev = E.make_evaluator(env, pol.spec, E.experiment_nmpc_config(env, preset), block=lanes.size)
    t0 = time.time()
    res = ev.run(pol.params, lanes)
    print(f"== {pol_dir}: {lanes.size} lanes in {time.time() - t0:.0f} s", flush=True)
    out["policies"][pol_dir] = {}
    for i, (name, *_r) in enumerate(rows):
        s = E.summarize(res, slice(i * n, (i + 1) * n))
        out["policies"][pol_dir][name] = s
        print(f"{name:20s} success {s['success']['k']}/{s['success']['n']}  steps {s['steps_success']['mean']:.1f} +- "
              f"{s['steps_success']['std']:.1f}  path {s['path_ratio']['mean']:.3f}  fail {s['failure_rate']:.2f}",
              flush=True)
Path(sys.argv[1]).write_text(json.dumps(E.to_jsonable(out), indent=1))
print("wrote", sys.argv[1])
