"""Median time of one fast NMPC solve (batch 1, bench_nmpc's step) and a checksum of the solutions over 64 instances."""
import sys, time, os, json
sys.path.insert(0, "experiments")
import numpy as np, jax, jax.numpy as jnp
import bench_nmpc as B
cfg = B.config_from_spec(sys.argv[1] if len(sys.argv) > 1 else "fast")
inst = B.make_instances(0, 200, cfg)
from endojax.control import nmpc
_co = nmpc.compiler_options
extra = json.loads(os.environ.get("CO", "{}"))
nmpc.compiler_options = lambda backend=None: {**_co(backend), **extra}
f = B.step_fn(cfg)
def args_for(sel, b):
    (x0, url, path), w = B.device_args(sel, cfg)
    return (x0, url, path, B.cold_batch(cfg, b), w)
a1 = args_for(B.tile(inst, 1), 1)
t0 = time.perf_counter(); jax.block_until_ready(f(*a1)); comp = time.perf_counter() - t0
ts = []
for _ in range(400):
    t0 = time.perf_counter(); jax.block_until_ready(f(*a1)); ts.append(time.perf_counter() - t0)
a64 = args_for({k: v[:64] for k, v in inst.items()}, 64)
sol, _ = f(*a64)
u = np.asarray(sol.u)
print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""), "co": extra, "compile_s": round(comp, 2),
                  "median_ms": round(1e3 * float(np.median(ts)), 4), "min_ms": round(1e3 * min(ts), 4),
                  "u_sum": float(np.sum(np.abs(u))), "u_hash": float(np.sum(u * np.arange(u.size).reshape(u.shape) % 7))}))
