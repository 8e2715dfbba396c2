"""Alternating micro-A/B of _gauss_newton alone (old copy vs working tree), one instance, float32."""
import sys, time, json
sys.path.insert(0, "experiments"); sys.path.insert(0, "/tmp/s20")
import numpy as np, jax, jax.numpy as jnp
import bench_nmpc as B
import nmpc_old
from endojax.control import nmpc as nmpc_new, kinematic as K
cfg = B.config_from_spec("fast")
inst = B.make_instances(0, 200, cfg)
(x0, url, path), w = B.device_args(B.tile(inst, 1), cfg)
h = cfg.horizon
x0, url, path = x0[0], url[0], path[0]
x_ref = K.reference_trajectory(x0, path, h, cfg.dt_s, cfg.v_ref_mm_s)
wt = nmpc_new.cost_weights(cfg, jnp.float32)
d = nmpc_new._Data(x0, url, x_ref, K.polyline_segments(path), nmpc_new._state_weights(cfg, wt), (1 - wt.lambda_mpc) * wt.r, wt.r,
                   jnp.full((h - 1,), cfg.d_max_mm * (1 - cfg.d_backoff), jnp.float32), jnp.asarray(1.0, jnp.float32))
rng = np.random.default_rng(0)
u = nmpc_new.reference_controls(cfg, x0, x_ref) + jnp.asarray(rng.normal(size=(h, 2)) * [3.0, 0.3], jnp.float32)
mu = jnp.where(jnp.arange(h - 1) % 2 == 0, 3.0, 0.0).astype(jnp.float32); rho = jnp.full((h - 1,), 10.0, jnp.float32)
fs = []
for mod in (nmpc_old, nmpc_new):
    f = jax.jit(lambda d, u, mu, rho, mod=mod: mod._gauss_newton(cfg, None, d, u, mu, rho)).lower(d, u, mu, rho).compile()
    fs.append(f)
ra, rb = fs[0](d, u, mu, rho), fs[1](d, u, mu, rho)
print("max |dhess| / max|hess|", float(jnp.abs(ra[1] - rb[1]).max() / jnp.abs(ra[1]).max()), "dgrad", float(jnp.abs(ra[0] - rb[0]).max() / jnp.abs(ra[0]).max()))
ts = [[], []]
for i in range(3000):
    for j, f in enumerate(fs):
        t0 = time.perf_counter(); jax.block_until_ready(f(d, u, mu, rho)); ts[j].append(time.perf_counter() - t0)
print(json.dumps({"old_median_us": 1e6 * np.median(ts[0]), "new_median_us": 1e6 * np.median(ts[1]),
                  "old_min_us": 1e6 * min(ts[0]), "new_min_us": 1e6 * min(ts[1])}))
