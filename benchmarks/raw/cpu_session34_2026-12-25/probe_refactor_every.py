import dataclasses, sys, time
sys.path.insert(0, "/work/main/tests")
import endojax
import jax, jax.numpy as jnp, numpy as np
from endojax.sim import physics
from test_contact import bent_tube_sdf, BEND, CFG
sdf = lambda p: bent_tube_sdf(p, BEND)
res = {}
for name, cfg in [("mjx100", dataclasses.replace(CFG, solver_iterations=100, ls_iterations=50, solver_tolerance=0.0)),
                  ("fixed8", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8)),
                  ("fixed8_refactor2", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8, solver_refactor_every=2)),
                  ("fixed8_refactor4", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8, solver_refactor_every=4)),
                  ("fixed8_chord", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8, solver_refactor_every=8)),
                  ("fixed12_refactor4", dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=12, solver_refactor_every=4))]:
    P = physics.make_physics(cfg, sdf_fn=sdf)
    m = P.model
    d = P.init(m, inserted_mm=5.0)
    run = jax.jit(lambda m, d: P.substeps(m, d, jnp.array([cfg.v_insert_max_mm_s, 1.0]), 400))
    t = time.time(); d2, st = run(m, d); jax.block_until_ready(d2); t1 = time.time() - t
    t = time.time(); d2, st = run(m, d); jax.block_until_ready(d2); t2 = time.time() - t
    res[name] = d2
    print(name, "compile+run %.1f s run %.2f s" % (t1, t2), "finite", bool(st.finite), "pen %.4f" % float(st.penetration_max_mm),
          "max|dqpos| vs mjx100 %.2e" % float(jnp.max(jnp.abs(d2.qpos - res["mjx100"].qpos))), flush=True)
