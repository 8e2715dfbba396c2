import time, sys, jax, jax.numpy as jnp, numpy as np, jax.flatten_util
jax.config.update("jax_enable_x64", True)
from endojax.control import nmpc, kinematic as K
SMALL = nmpc.default_config(horizon=10)
cfg = SMALL.replace(outer_iterations=3, inner_iterations=2, homotopy_rounds=1, starts=("reference",), fallback_scales=(), polish_iterations=0)
path = jnp.stack([jnp.linspace(0.0, 40.0, 11), 2.0 * jnp.sin(jnp.linspace(0.0, 2.0, 11))], -1)
x0 = jnp.array([1.0, 0.4, 8.0, 1.0, 0.15]); u_rl = jnp.array([18.0, 1.1])
flat_w, unflat = jax.flatten_util.ravel_pytree(nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.asarray(0.3)))
w0 = unflat(flat_w); c = jnp.array([1.0, 7.0])
def loss(u_rl, x0, w):
    x_ref = K.reference_trajectory(x0, path, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
    return jnp.dot(c, nmpc.solve(cfg, x0, u_rl, x_ref, path, None, w).u[0])
mode = sys.argv[1]
fn = {"fwd": loss, "grad": jax.value_and_grad(loss, argnums=(0,1,2))}[mode]
opts = nmpc.compiler_options() if len(sys.argv) > 2 else None
t=time.time(); tr = jax.jit(fn, compiler_options=opts).trace(u_rl, x0, w0); t1=time.time()
lo = tr.lower(); t2=time.time(); co = lo.compile(); t3=time.time()
hlo = co.as_text()
print(mode, opts, f"trace {t1-t:.1f} lower {t2-t1:.1f} compile {t3-t2:.1f} hlo_lines {hlo.count(chr(10))} fusions {hlo.count('fusion(')} while {hlo.count(' while(')}")
import re, collections
# Ops per computation of the unoptimized HLO
txt = lo.as_text(dialect="hlo")
comps = re.split(r"\n(?=\S.*\{\s*$)", txt)
sizes = sorted(((c.count("\n"), c.split("\n")[0][:120]) for c in comps), reverse=True)[:12]
for s in sizes: print(s)
ops = collections.Counter(re.findall(r"= \S+ (\w[\w-]*)\(", txt))
print(ops.most_common(25))
calls = collections.Counter(re.findall(r"call\([^)]*\), to_apply=([\w.-]+)", txt))
print(sum(calls.values()), collections.Counter(re.sub(r"[._]\d+$", "", k) for k in calls.elements()).most_common(30))
# sizes of while bodies in optimized hlo
opt = co.as_text()
comps2 = re.split(r"\n(?=\S)", opt)
print(sorted(((c.count("\n"), c.split("\n")[0][:90]) for c in comps2), reverse=True)[:8])
