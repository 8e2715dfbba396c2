import sys, time, json, jax, jax.numpy as jnp, numpy as np
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
WIRE = dict(n_body=6, n_tip=4, length_mm=250.0)
opts = json.loads(sys.argv[1])
env = make_env(default_arch(), targets=("lcca",), max_steps=1000, **WIRE)
reset = jax.jit(jax.vmap(env.reset))
step = jax.jit(jax.vmap(env.step), compiler_options=opts)
B = 16
s = reset(jax.random.split(jax.random.PRNGKey(0), B)); jax.block_until_ready(s)
a = jnp.tile(jnp.array([[0.8, 0.3]]), (B, 1))
t = time.time(); s = step(s, a); jax.block_until_ready(s); c = time.time()-t
ts = []
for i in range(10):
    t = time.time(); s = step(s, a); jax.block_until_ready(s); ts.append(time.time()-t)
print(opts, "compile+run %.1f" % c, "step median s %.3f" % np.median(ts))
