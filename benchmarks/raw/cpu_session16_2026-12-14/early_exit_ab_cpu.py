"""Session 16 (CPU): the evaluation's early exit (endojax.early_exit) against the full scan it replaced, on the
`cpu` preset's LSA policy (benchmarks/raw/cpu_session15_2026-12-14/cpu_lsa_policy), 50 deterministic episodes plain
and 50 refined (experiments' NMPC, lambda 0.2), one block of 100 lanes, grid SDF, MAX_STEPS (default 200).
MODE=full replaces scan_until_done by one chunk of max_steps steps (= the old lax.scan).
Prints run time (second call, compile excluded) and a digest of the results to compare the two modes; a second
argument saves the results (.npz) for a lane-by-lane comparison.
"""
import hashlib, os, sys, time
import numpy as np
from endojax import evaluation as E
from endojax import early_exit
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import MILD_RANDOMISATION, make_env

if os.environ.get("MODE") == "full":
    full = lambda step, init, length, running, chunk=10: early_exit.scan_until_done(step, init, length, running, length)
    E.scan_until_done = full
steps = int(os.environ.get("MAX_STEPS", 200))
env = make_env(default_arch(), targets=("lsa",), max_steps=steps, n_body=6, n_tip=4, sdf="grid", **dict(MILD_RANDOMISATION))
pol = E.load_policy_params(sys.argv[1])
keys = E.keys_for_target(env, "lsa", 50, 0)
ncfg = E.experiment_nmpc_config(env, E.experiment_preset(False))
lanes = E.concat_lanes(E.make_lanes(keys), E.make_lanes(keys, refine_on=True, lambda_mpc=0.2))
ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size, record=True)
t0 = time.time(); res = ev.run(pol.params, lanes); t1 = time.time(); res = ev.run(pol.params, lanes); t2 = time.time()
h = hashlib.sha256()
for k in sorted(res):
    h.update(k.encode()); h.update(np.ascontiguousarray(res[k]).tobytes())
print(f"mode={os.environ.get('MODE', 'early')} max_steps={steps}: first call {t1 - t0:.1f} s, second {t2 - t1:.1f} s; "
      f"success plain {res['success'][:50].mean():.2f} refined {res['success'][50:].mean():.2f}, longest episode "
      f"{res['length'].max()} steps, unfinished {int(res['unfinished'].sum())}; digest {h.hexdigest()[:16]}", flush=True)
if len(sys.argv) > 2:
    np.savez(sys.argv[2], **res)
