import time, jax
from mujoco import mjx
from endojax.sim import guidewire as gw, physics
cfg = gw.GuidewireConfig(length_mm=250.0, n_body=6, n_tip=4)
mj, m = physics.load_model(cfg, (0,0,0), (1,0,0))
for name, fn in [("eager mjx.kinematics", lambda: mjx.kinematics(m, mjx.make_data(m))),
                 ("eager chain_kinematics", lambda: physics.chain_kinematics(m, mjx.make_data(m), cfg.joint)),
                 ("jit mjx.kinematics", lambda: jax.jit(mjx.kinematics)(m, mjx.make_data(m))),
                 ("eager collision after chain", None)]:
    t = time.time()
    if fn is None:
        d = physics.chain_kinematics(m, mjx.make_data(m), cfg.joint); t = time.time(); d0 = mjx.collision(m, d)
    else:
        d = fn()
    jax.block_until_ready(jax.tree_util.tree_leaves(d)); print(name, round(time.time() - t, 2))
a = mjx.kinematics(m, mjx.make_data(m)); b = physics.chain_kinematics(m, mjx.make_data(m), cfg.joint)
import numpy as np
print(np.abs(np.asarray(a.geom_xpos) - np.asarray(b.geom_xpos)).max(), np.abs(np.asarray(a.geom_xmat) - np.asarray(b.geom_xmat)).max())
print((np.asarray(mjx.collision(m, a)._impl.contact.geom) == np.asarray(mjx.collision(m, b)._impl.contact.geom)).all())
