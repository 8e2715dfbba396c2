"""Session 16 (CPU): a preview of issue 6's generalisation row. The `cpu` preset's LSA policy (trained on the default
arch only; benchmarks/raw/cpu_session15_2026-12-14/cpu_lsa_policy) on the experiments' held-out bank (16 generated
arches, types I/II/IV, HELD_OUT_SEED; never used in training), 50 episodes to the LSA, deterministic, plain and refined
(the experiments' NMPC, lambda LAM, default 0.2), against the same on the default arch. SDF: SDF env var ("tree", the
analytic one: the bank has no grid; the policy trained with the grid of the same filleted lumen).
Run: python held_out_lsa_cpu.py POLICY_DIR [OUT_JSON]
"""
import json, os, sys, time
import numpy as np
from endojax import evaluation as E
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import MILD_RANDOMISATION, make_env

pol = E.load_policy_params(sys.argv[1])
out_path = sys.argv[2] if len(sys.argv) > 2 else "held_out_lsa_cpu.json"
lam = float(os.environ.get("LAM", 0.2))
preset = E.experiment_preset(False)
bank, configs = E.held_out_bank(preset)
kw = dict(targets=("lsa",), max_steps=60, n_body=6, n_tip=4, sdf=os.environ.get("SDF", "tree"), **dict(MILD_RANDOMISATION))
out = {"policy": sys.argv[1], "lambda": lam, "episodes": 50, "held_out_arches": [repr(c) for c in configs], "rows": {}}
for name, tree in (("default arch", default_arch()), ("held-out bank", bank)):
    env = make_env(tree, **kw)
    keys = E.keys_for_target(env, "lsa", 50, 0)
    ncfg = E.experiment_nmpc_config(env, preset)
    lanes = E.concat_lanes(E.make_lanes(keys), E.make_lanes(keys, refine_on=True, lambda_mpc=lam))
    ev = E.make_evaluator(env, pol.spec, ncfg, block=lanes.size)
    t0 = time.time()
    res = ev.run(pol.params, lanes)
    dt = time.time() - t0
    for i, row in enumerate(("plain", f"refined l={lam}")):
        sl = slice(i * 50, (i + 1) * 50)
        s = E.summarize(res, sl)
        arches = np.unique(res["anatomy"][sl])
        per_arch = {int(a): [int(res["success"][sl][res["anatomy"][sl] == a].sum()), int((res["anatomy"][sl] == a).sum())] for a in arches}
        out["rows"][f"{name}: {row}"] = {**E.to_jsonable(s), "per_anatomy_success": per_arch, "seconds": dt}
        print(f"{name:14s} {row:14s} success {int(res['success'][sl].sum())}/50, failures {int(res['failure'][sl].sum())}, "
              f"unfinished {int(res['unfinished'][sl].sum())}, path ratio {s['path_ratio']['mean']:.2f}; per arch (successes, episodes): {per_arch}  [{dt:.0f} s for 100 lanes, compile included]", flush=True)
json.dump(out, open(out_path, "w"), indent=1)
