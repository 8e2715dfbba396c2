import os, sys, time, json
import numpy as np
sys.path.insert(0, "/work/main/experiments")
import endojax  # applies defaults
import jax, jax.numpy as jnp
if os.environ.get("NOASYNC"):
    jax.config.update("jax_cpu_enable_async_dispatch", False)
import bench_nmpc as B
from endojax.control import nmpc
cfg = B.config_from_spec("fast")
inst = B.make_instances(0, 8, cfg)
f = B.step_fn(cfg)
sel = B.tile(inst, 1)
(x0, url, path), w = B.device_args(sel, cfg)
warm = B.cold_batch(cfg, 1)
args = (x0, url, path, warm, w)
t0 = time.perf_counter(); jax.block_until_ready(f(*args)); comp = time.perf_counter() - t0
ts = []
for r in range(3):
    for _ in range(300):
        t0 = time.perf_counter(); jax.block_until_ready(f(*args)); ts.append(time.perf_counter() - t0)
# dispatch overhead of a trivial jit with the same args
g = jax.jit(lambda *a: a[0] + 1.0)
jax.block_until_ready(g(*args))
td = []
for _ in range(500):
    t0 = time.perf_counter(); jax.block_until_ready(g(*args)); td.append(time.perf_counter() - t0)
print(json.dumps({"flags": os.environ.get("XLA_FLAGS"), "noasync": bool(os.environ.get("NOASYNC")), "compile_s": round(comp, 2),
                  "median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(np.min(ts)),
                  "trivial_jit_ms": 1e3 * float(np.median(td)), "load": os.getloadavg()[0]}))
