import sys, numpy as np, jax, jax.numpy as jnp
sys.path.insert(0, sys.argv[1])
from endojax.anatomy import vessel
from endojax.anatomy.arch import default_arch, make_bank, random_configs
t = vessel.with_sdf_grid(default_arch(), 1.0)
lo, hi = t.bounds_mm
p = jnp.asarray(np.random.default_rng(0).uniform(lo - 6, hi + 6, size=(5, 777, 3)), jnp.float32)
v = jax.jit(vessel.sdf)(t, p); g = jax.jit(jax.vmap(jax.vmap(jax.grad(lambda q: vessel.sdf(t, q)))))(p)
bank = vessel.with_sdf_grid(make_bank(random_configs(3, seed=1)), 1.0)
vb = jax.jit(jax.vmap(lambda i, q: vessel.sdf(vessel.index_tree_shared_grid(bank, i), q)))(jnp.array([0, 2, 1, 2, 0]), p)
np.save(sys.argv[2], np.concatenate([np.asarray(v).ravel(), np.asarray(g).ravel(), np.asarray(vb).ravel()]))
