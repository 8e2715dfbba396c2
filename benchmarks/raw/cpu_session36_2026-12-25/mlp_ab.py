import sys, time, json, jax, jax.numpy as jnp, numpy as np
import endojax
opts = {"xla_cpu_experimental_ynn_fusion_type": sys.argv[1]} if sys.argv[1] != "default" else {}
k = jax.random.PRNGKey(0)
ws = [jax.random.normal(k, (64, 256)) * 0.1, jax.random.normal(k, (256, 256)) * 0.1, jax.random.normal(k, (256, 2)) * 0.1]
x = jax.random.normal(k, (256, 64))
def loss(ws, x):
    h = x
    for w in ws[:-1]: h = jax.nn.relu(h @ w)
    return jnp.mean((h @ ws[-1]) ** 2)
f = jax.jit(jax.grad(loss), compiler_options=opts)
jax.block_until_ready(f(ws, x))
ts = []
for i in range(200):
    t = time.perf_counter(); jax.block_until_ready(f(ws, x)); ts.append(time.perf_counter() - t)
print(sys.argv[1], "mlp grad median us %.1f" % (1e6 * np.median(ts)))
