import sys, numpy as np, jax, jax.numpy as jnp
sys.path.insert(0, sys.argv[1])
from endojax.sim import physics, guidewire as gw
from mujoco import mjx
cfg = gw.GuidewireConfig(n_body=6, n_tip=4)
ph = physics.make_physics(cfg, sdf_fn=lambda p: jnp.linalg.norm(p[..., 1:], axis=-1) - 5.0)
m = ph.model
rng = np.random.default_rng(0)
outs = []
for i in range(4):
    d = ph.init(m, inserted_mm=30.0 * i)
    q = d.qpos + jnp.asarray(rng.normal(0, 0.2, d.qpos.shape), d.qpos.dtype)
    d = d.replace(qpos=q)
    k = jax.jit(lambda d: physics.chain_kinematics(m, d, cfg.joint))(d)
    outs += [np.asarray(k.xpos).ravel(), np.asarray(k.xquat).ravel(), np.asarray(k.xanchor).ravel(), np.asarray(k.geom_xmat).ravel()]
np.save(sys.argv[2], np.concatenate(outs))
