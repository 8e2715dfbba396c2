"""Start randomisation probe (CPU): penetration at reset and after settling, per start rotation/insertion."""
import time, jax, jax.numpy as jnp, numpy as np
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
rots = np.linspace(-np.pi, np.pi, 9)
for extra in (0.0, 10.0):
    env = make_env(default_arch(), targets=("lcca",), max_steps=200, n_body=6, n_tip=4,
                   initial_rotation_range_rad=(-np.pi, np.pi), initial_insertion_extra_mm=extra)
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    t = time.time()
    st = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    pen0 = np.asarray(st.metrics["penetration_max_mm"]); ins0 = np.asarray(st.metrics["inserted_mm"])
    pens = []
    for i in range(5):
        st = step(st, jnp.zeros((16, 2)))
        pens.append(np.asarray(st.metrics["penetration_max_mm"]))
    print(f"extra {extra}: {time.time()-t:.0f} s; inserted {ins0.min():.1f}-{ins0.max():.1f} mm")
    print(" reset pen max", pen0.max().round(3), " after 5 zero steps pen max", np.max(pens).round(3),
          " failures", np.asarray(st.metrics["failure"]).sum(), " done", np.asarray(st.done).sum())
    print(" remaining mm", np.asarray(st.info["remaining_mm"]).round(1))
