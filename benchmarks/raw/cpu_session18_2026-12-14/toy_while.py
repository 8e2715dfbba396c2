import time, os, jax, jax.numpy as jnp, numpy as np
def f(x):
    def body(c, _):
        a = jnp.tanh(c @ c.T * 0.01) + jnp.sin(c)
        b = jnp.cumsum(a, axis=0) * 0.001
        return a + b.T * 0.5, None
    return jax.lax.scan(body, x, None, length=200)[0]
x = jnp.ones((8, 8))
g = jax.jit(f); g(x).block_until_ready()
ts = []
for _ in range(200):
    t0 = time.perf_counter(); g(x).block_until_ready(); ts.append(time.perf_counter() - t0)
print(os.environ.get("XLA_FLAGS"), "median us", 1e6 * np.median(ts), float(g(x).sum()))
