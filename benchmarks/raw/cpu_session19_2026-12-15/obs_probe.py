import jax, jax.numpy as jnp, numpy as np
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
env = make_env(default_arch(), targets=("lcca",), max_steps=200, n_body=6, n_tip=4)
rots = jnp.linspace(-0.6, 0.6, 7)
def r(rot):
    m, tree = env._model({"stiffness_scale": jnp.ones(()), "friction": jnp.asarray(env.wire.friction), "anatomy": 0})
    d = env.physics.init(m, 20.0, rot)
    w = env.physics.readout(m, d, env.sdf_fn(tree))
    return w.tracking_mm, w.tip_dir
tr, td = jax.jit(jax.vmap(r))(rots)
for a, t, dd in zip(np.asarray(rots), np.asarray(tr), np.asarray(td)):
    print(f"rot {a:+.2f}: tip {t[0].round(2)}  dir {dd.round(2)}")
