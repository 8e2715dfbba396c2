import sys, time, jax, jax.numpy as jnp
from endojax import evaluation as E
from endojax.control import nmpc
from endojax.control.refine import refine, RefineCarry, init_carry
jax.config.update("jax_compilation_cache_dir", None)
if sys.argv[1] == "table":
    def tbl(px, py, seg):
        apx = px[..., None] - seg.ax; apy = py[..., None] - seg.ay
        t = jnp.clip((apx * seg.ex + apy * seg.ey) * seg.inv_len2, 0.0, 1.0)
        dx = apx - t * seg.ex; dy = apy - t * seg.ey
        return jnp.min(dx * dx + dy * dy, axis=-1)
    nmpc._min_sq_distance = tbl
elif sys.argv[1] == "fori":
    def fl(px, py, seg):
        def body(j, best):
            apx = px - seg.ax[j]; apy = py - seg.ay[j]
            t = jnp.clip((apx * seg.ex[j] + apy * seg.ey[j]) * seg.inv_len2[j], 0.0, 1.0)
            dx = apx - t * seg.ex[j]; dy = apy - t * seg.ey[j]
            return jnp.minimum(best, dx * dx + dy * dy)
        return jax.lax.fori_loop(0, seg.ax.shape[0], body, jnp.full(px.shape, jnp.inf, px.dtype))
    nmpc._min_sq_distance = fl
preset = E.experiment_preset(True)
env = E.experiment_env(preset)
ncfg = E.nmpc_config_for_env(env, **dict(preset.nmpc_kw))
B = int(sys.argv[2])
base_w = nmpc.cost_weights(ncfg, jnp.float32)
def refine_one(u_rl, warm, tip_state, path_xy, lam):
    w = base_w._replace(lambda_mpc=lam.astype(jnp.float32))
    act = refine(lambda obs, c: (u_rl, c), ncfg, w)
    u_exec, carry, info = act(jnp.zeros((1,)), RefineCarry((), warm), tip_state, path_xy)
    return u_exec, carry.warm, info.d_violation_mm
st = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), B))
path = st.info["path_xy"]; tip = st.info["tip_state"]
warm = init_carry((), ncfg, (B,), jnp.float32).warm
g = jax.jit(jax.vmap(refine_one))
args = (jnp.tile(jnp.asarray([20.0, 1.0]), (B, 1)), warm, tip, path, jnp.full((B,), 0.1))
t = time.perf_counter(); lo = g.lower(*args); t1 = time.perf_counter(); c = lo.compile(); t2 = time.perf_counter()
out = c(*args); jax.block_until_ready(out)
t3 = time.perf_counter()
for _ in range(20): out = c(*args)
jax.block_until_ready(out); t4 = time.perf_counter()
print(f"{sys.argv[1]:8s} B={B}: trace+lower {t1-t:.1f} s compile {t2-t1:.1f} s run {(t4-t3)/20*1e3:.2f} ms/call u0 {out[0][0]}", flush=True)
