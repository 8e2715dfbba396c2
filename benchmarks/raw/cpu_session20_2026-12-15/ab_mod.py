"""In-process A/B of the fast NMPC step: endojax.control.nmpc at HEAD (old, a copy) vs the working tree (new).
Solutions on the 200 cold instances and alternating single-solve timings."""
import sys, time, json
sys.path.insert(0, "experiments"); sys.path.insert(0, "/tmp/s20")
import numpy as np, jax
import bench_nmpc as B
import nmpc_old
from endojax.control import nmpc as nmpc_new
spec = sys.argv[2] if len(sys.argv) > 2 else "fast"
def build(mod):
    jax.clear_caches()
    B.nmpc = mod
    cfg = B.config_from_spec(spec)
    inst = B.make_instances(0, 200, cfg)
    f = B.step_fn(cfg)
    out = []
    for b, sel in ((1, B.tile(inst, 1)), (200, inst)):
        (x0, url, path), w = B.device_args(sel, cfg)
        a = (x0, url, path, B.cold_batch(cfg, b), w)
        out += [f.lower(*a).compile(), a]
    return out
A = build(nmpc_old); N = build(nmpc_new)
sa, sb = A[2](*A[3])[0], N[2](*N[3])[0]
ua, ub = np.asarray(sa.u), np.asarray(sb.u); ca, cb = np.asarray(sa.cost), np.asarray(sb.cost)
du = np.max(np.abs(ua - ub), axis=(1, 2))
print(json.dumps({"spec": spec, "max_du": float(du.max()), "n_du_gt_1e-3": int((du > 1e-3).sum()),
      "cost_rel_median": float(np.median((cb - ca) / np.maximum(np.abs(ca), 1e-3))),
      "new_lower": int((cb < ca - 1e-6).sum()), "new_higher": int((cb > ca + 1e-6).sum()),
      "dviol_old": float(np.max(np.asarray(sa.d_violation_mm))), "dviol_new": float(np.max(np.asarray(sb.d_violation_mm)))}))
ta, tb = [], []
for i in range(int(sys.argv[1]) if len(sys.argv) > 1 else 600):
    for c, a, ts in ((A[0], A[1], ta), (N[0], N[1], tb)):
        t0 = time.perf_counter(); jax.block_until_ready(c(*a)); ts.append(time.perf_counter() - t0)
print(json.dumps({"old_median_ms": 1e3 * np.median(ta), "new_median_ms": 1e3 * np.median(tb),
                  "old_min_ms": 1e3 * min(ta), "new_min_ms": 1e3 * min(tb)}))
