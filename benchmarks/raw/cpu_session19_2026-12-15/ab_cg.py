"""In-process alternating A/B of NMPC fast single solves (bench_nmpc's batch-1 step): specs from argv."""
import sys, time, json
sys.path.insert(0, "experiments")
import numpy as np, jax
import bench_nmpc as B
specs = sys.argv[1:] or ["fast", "fast:linear_solve=cg"]
fs, args = [], []
for s in specs:
    cfg = B.config_from_spec(s)
    inst = B.make_instances(0, 200, cfg)
    f = B.step_fn(cfg)
    (x0, url, path), w = B.device_args(B.tile(inst, 1), cfg)
    a = (x0, url, path, B.cold_batch(cfg, 1), w)
    jax.block_until_ready(f(*a))
    fs.append(f); args.append(a)
ts = [[] for _ in specs]
for r in range(600):
    for i, (f, a) in enumerate(zip(fs, args)):
        t0 = time.perf_counter(); jax.block_until_ready(f(*a)); ts[i].append(time.perf_counter() - t0)
for s, t in zip(specs, ts):
    print(json.dumps({"spec": s, "median_ms": round(1e3 * float(np.median(t)), 4), "min_ms": round(1e3 * min(t), 4),
                      "p90_ms": round(1e3 * float(np.percentile(t, 90)), 4)}))
