import sys, time, json
sys.path.insert(0, "experiments"); sys.path.insert(0, "/tmp/s18")
import numpy as np, jax, jax.numpy as jnp
import bench_nmpc as B
from endojax.control import nmpc as N
import gn_v2
cfg = B.config_from_spec("fast")
inst = B.make_instances(0, 200, cfg)
orig = N._gauss_newton
def build(fn):
    jax.clear_caches()
    N._gauss_newton = fn
    f = B.step_fn(cfg)
    (x0, url, path), w = B.device_args(B.tile(inst, 1), cfg)
    a1 = (x0, url, path, B.cold_batch(cfg, 1), w)
    c1 = f.lower(*a1).compile()
    (x0, url, path), w = B.device_args({k: v[:200] for k, v in inst.items()}, cfg)
    a200 = (x0, url, path, B.cold_batch(cfg, 200), w)
    c200 = f.lower(*a200).compile()
    N._gauss_newton = orig
    return c1, a1, c200, a200
A = build(orig); Bv = build(gn_v2.gauss_newton_v2)
ua = np.asarray(A[2](*A[3])[0].u); ub = np.asarray(Bv[2](*Bv[3])[0].u)
ca = np.asarray(A[2](*A[3])[0].cost); cb = np.asarray(Bv[2](*Bv[3])[0].cost)
print("max |du|", float(np.max(np.abs(ua - ub))), "n differ>1e-3", int(np.sum(np.max(np.abs(ua-ub), axis=(1,2)) > 1e-3)),
      "cost rel median", float(np.median((cb - ca) / np.maximum(np.abs(ca), 1e-3))), "cost b<a", int(np.sum(cb < ca - 1e-6)), "b>a", int(np.sum(cb > ca + 1e-6)))
ta, tb = [], []
for i in range(int(sys.argv[1]) if len(sys.argv) > 1 else 600):
    for c, a, ts in ((A[0], A[1], ta), (Bv[0], Bv[1], tb)):
        t0 = time.perf_counter(); jax.block_until_ready(c(*a)); ts.append(time.perf_counter() - t0)
print(json.dumps({"orig_median_ms": 1e3*np.median(ta), "v2_median_ms": 1e3*np.median(tb), "orig_min": 1e3*min(ta), "v2_min": 1e3*min(tb)}))
