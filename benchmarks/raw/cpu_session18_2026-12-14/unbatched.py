"""Single fast solve: bench_nmpc's vmapped step at batch 1 vs the same step jitted without vmap (lax.cond then
skips the polish branch when a final point wins), alternating calls in one process."""
import sys, time, json
sys.path.insert(0, "experiments")
import numpy as np, jax, jax.numpy as jnp
import bench_nmpc as B
from endojax.control import nmpc, kinematic
cfg = B.config_from_spec("fast")
inst = B.make_instances(0, 200, cfg)
def one(x0, url, path, warm, w):
    x_ref = kinematic.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
    sol = nmpc.solve(cfg, x0, url, x_ref, path, warm, w)
    return sol, nmpc.shift(sol)
fv = B.step_fn(cfg)
fu = jax.jit(one, compiler_options=nmpc.compiler_options())
res = {"vmapped_ms": [], "unbatched_ms": []}
same = 0
for i in range(int(sys.argv[1]) if len(sys.argv) > 1 else 20):
    (x0, url, path), w = B.device_args({k: v[i:i + 1] for k, v in inst.items()}, cfg)
    av = (x0, url, path, B.cold_batch(cfg, 1), w)
    au = jax.tree.map(lambda a: a[0], av)
    cv, cu = fv.lower(*av).compile() if i == 0 else cv, fu.lower(*au).compile() if i == 0 else cu
    sv, su = cv(*av)[0], cu(*au)[0]
    same += int(np.allclose(np.asarray(sv.u[0]), np.asarray(su.u), atol=1e-4))
    for _ in range(50):
        for c, a, k in ((cv, av, "vmapped_ms"), (cu, au, "unbatched_ms")):
            t0 = time.perf_counter(); jax.block_until_ready(c(*a)); res[k].append(1e3 * (time.perf_counter() - t0))
print(json.dumps({k: {"median": float(np.median(v)), "min": float(np.min(v))} for k, v in res.items()} | {"same_u_within_1e-4": same}))
