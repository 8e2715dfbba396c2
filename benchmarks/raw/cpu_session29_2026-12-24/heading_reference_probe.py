import dataclasses, jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from endojax.control import nmpc
from endojax.control.refine import refine, init_carry
path = jnp.stack([jnp.linspace(0.0, 120.0, 41), jnp.zeros(41)], -1)
x0 = jnp.asarray([20.0, 0.0, 0.0, 0.0, 0.0])
for eps in (1.0, 10.0):
  base = nmpc.NMPCConfig.fast(horizon=5, d_max_mm=12.0, v_min_mm_s=0.0, v_ref_mm_s=35.0, tip_heading="lumen", v_ref_mode="intent", eps_mm_s=eps)
  for mode in ("path","intent"):
    cfg = dataclasses.replace(base, heading_ref_mode=mode)
    for lam in (0.1, 0.5, 0.7):
      w = nmpc.cost_weights(cfg, jnp.float64)._replace(lambda_mpc=jnp.float64(lam))
      for u in ([0.0,0.8],[20.0,0.0],[5.0,1.5]):
        act = refine(lambda obs, c, u=jnp.asarray(u): (u, c), cfg, w)
        print(eps, mode, lam, u, act(jnp.zeros(1), init_carry((), cfg, (), jnp.float64), x0, path)[0].round(3))
