"""Op counts of the lowered (StableHLO) and CPU-optimised HLO of jit(vmap(env.step)) at this revision."""
import collections, re, sys, time
import jax, jax.numpy as jnp
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
B = int(sys.argv[1]) if len(sys.argv) > 1 else 2048
tree = default_arch()
env = make_env(tree, sdf="tree", n_body=6, n_tip=4)
state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), B))
act = jnp.zeros((B, 2))
lo = jax.jit(jax.vmap(env.step)).lower(state, act)
txt = lo.as_text()
ops = collections.Counter(re.findall(r"= (?:\"?)(stablehlo\.[a-z_]+|mhlo\.[a-z_]+|func\.call|chlo\.[a-z_]+)", txt))
print("stablehlo lines", txt.count("\n"), "total ops", sum(ops.values()))
for k in ("stablehlo.while", "stablehlo.sort", "stablehlo.scatter", "stablehlo.gather", "stablehlo.dynamic_slice",
          "stablehlo.dynamic_update_slice", "stablehlo.dot_general", "stablehlo.reduce", "stablehlo.custom_call", "func.call"):
    print(f"  {k:34s} {ops.get(k, 0)}")
t = time.time(); c = lo.compile(); print("cpu compile", round(time.time() - t, 1), "s")
h = c.as_text()
print("cpu hlo: fusions", len(re.findall(r"^\s*\S+ = \S+ fusion\(", h, re.M)), "while", h.count(" while("),
      "sort", len(re.findall(r" sort\(", h)), "scatter", len(re.findall(r" scatter\(", h)), "gather", len(re.findall(r" gather\(", h)))
