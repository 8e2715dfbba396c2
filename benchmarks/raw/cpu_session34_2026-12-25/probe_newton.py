import dataclasses, sys, time
sys.path.insert(0, "/work/main/tests")
import endojax
import jax, jax.numpy as jnp, numpy as np
from mujoco import mjx
from endojax.sim import physics, newton, guidewire as gw
from test_contact import bent_tube_sdf, BEND, CFG
sdf = lambda p: bent_tube_sdf(p, BEND)
res = {}
for name, cfg in [("mjx8", CFG), ("mjx100", dataclasses.replace(CFG, solver_iterations=100, ls_iterations=50, solver_tolerance=0.0)),
                  ("fixed4", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=4)),
                  ("fixed8", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8))]:
    P = physics.make_physics(cfg, sdf_fn=sdf)
    m = P.model
    d = P.init(m, inserted_mm=5.0)
    run = jax.jit(lambda m, d: P.substeps(m, d, jnp.array([cfg.v_insert_max_mm_s, 1.0]), 400))
    t = time.time(); d2, st = run(m, d); jax.block_until_ready(d2); t1 = time.time() - t
    t = time.time(); d2, st = run(m, d); jax.block_until_ready(d2); t2 = time.time() - t
    res[name] = d2
    print(name, "compile+run %.1f s run %.2f s" % (t1, t2), "nefc", d2._impl.efc_J.shape, "ne", d2._impl.ne, "active", int(jnp.sum(d2._impl.efc_force > 0)),
          "qpos[:3]", np.asarray(d2.qpos[:3]), "finite", bool(st.finite), "pen", float(st.penetration_max_mm))
for k in res:
    print(k, "max |qpos - mjx100|", float(jnp.max(jnp.abs(res[k].qpos - res["mjx100"].qpos))),
          "max |qacc - mjx100|", float(jnp.max(jnp.abs(res[k].qacc - res["mjx100"].qacc))))
