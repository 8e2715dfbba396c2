import sys, time, numpy as np, jax, jax.numpy as jnp
import importlib.util
spec = importlib.util.spec_from_file_location("bench_nmpc", "experiments/bench_nmpc.py"); B = importlib.util.module_from_spec(spec); spec.loader.exec_module(B)
from endojax.control import nmpc, kinematic
cfg = nmpc.named_config("fast")
inst = B.make_instances(0, 20, cfg)
def one(x0, url, path, w):
    x_ref = kinematic.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
    return nmpc.solve(cfg, x0, url, x_ref, path, None, w).u
fs = {v: jax.jit(one, compiler_options={"xla_cpu_experimental_ynn_fusion_type": v}) for v in ("", "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT")}
res = {v: [] for v in fs}
for i in range(20):
    sel = {k: v[i:i+1] for k, v in inst.items()}
    (x0, url, path), w = B.device_args(sel, cfg)
    w = jax.tree.map(lambda a: a[0], w)
    a = (x0[0], url[0], path[0], w)
    for v, f in fs.items():
        jax.block_until_ready(f(*a))
    for rep in range(15):
        for v, f in fs.items():
            t = time.perf_counter(); jax.block_until_ready(f(*a)); res[v].append(time.perf_counter() - t)
for v in res: print(repr(v), "median ms %.3f min %.3f" % (1e3*np.median(res[v]), 1e3*np.min(res[v])))
