"""The scripted LCCA push (tests/test_scripted_reach.py: 5 variants x 2 reset keys of the experiments' full env,
mild randomisation, 80 steps) refined by the experiments' fast NMPC (H 20, v_min 0, Q x 0.03), with the method's
heading model (g = 1) or the J-tip's heading gain g = env.heading_gain(info) (per lane and step), and theta the
J's pointing or (motion) the direction of the tip's last displacement where it moved faster than 5 mm/s.
As benchmarks/raw/cpu_session10_2026-12-14/refine_scripted_lcca.txt, whose plain and g = 1 rows it reproduces.
Run: python refine_heading_gain.py [d_max_mm] [rows] [v_min_mm_s], rows like "plain,0:1,0:env,0.1:env:motion"
(lambda:g[:motion]); v_min the NMPC's least insertion speed (the experiments' 0: no retraction).
"""
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.control import nmpc
from endojax.control.refine import RefineCarry, init_carry, refine

d_max = float(sys.argv[1]) if len(sys.argv) > 1 else 12.0
rows = (sys.argv[2] if len(sys.argv) > 2 else "plain,0:1,0:env,0.1:1,0.1:env,0.3:1,0.3:env,1:1,1:env").split(",")
E.enable_compilation_cache(".jax_cache")
preset = E.experiment_preset(False)
env = E.experiment_env(preset)
v_min = float(sys.argv[3]) if len(sys.argv) > 3 else E.NMPC_V_MIN_MM_S
ncfg = E.nmpc_config_for_env(env, **{**dict(preset.nmpc_kw), "d_max_mm": d_max, "v_min_mm_s": v_min})
VARIANTS = [(0.45, 1.0), (0.55, 1.0), (0.65, 1.0), (0.55, 0.7), (0.65, 0.7)]
keys = E.keys_for_target(env, "lcca", 2, 0)
turn = jnp.asarray([v[0] for v in VARIANTS] * 2, jnp.float32)
speed = jnp.asarray([v[1] for v in VARIANTS] * 2, jnp.float32)
reset_keys = jnp.asarray(np.concatenate([np.stack([k] * len(VARIANTS)) for k in keys]))
B, T = reset_keys.shape[0], 80
frame_rad = float(env.wire.omega_max_rad_s / env.config.control_hz)
limits = env.action_limits
base_w = nmpc.cost_weights(ncfg, jnp.float32)


def refine_lane(u_rl, warm, tip_state, path_xy, lam, g):
    act = refine(lambda o, c: (u_rl, c), ncfg, base_w._replace(lambda_mpc=lam))
    u, c, _ = act(jnp.zeros((1,)), RefineCarry((), warm), tip_state, path_xy, g)
    return u, c.warm


@jax.jit
def run(lam, refine_on, use_gain, use_motion):
    st = jax.vmap(env.reset)(reset_keys)
    warm = init_carry((), ncfg, (B,), jnp.float32).warm
    zero = jnp.zeros_like(speed)

    def body(c, t):
        st, warm, done, succ, fail, length, vsum = c
        push, rotate = jnp.stack([speed, zero], 1), jnp.stack([zero, turn / (8 * frame_rad)], 1)
        a = jnp.where(t < 2, push, jnp.where(t < 10, rotate, push))
        g = jnp.where(use_gain, jax.vmap(env.heading_gain)(st.info), 1.0)
        ts = st.info["tip_state"]
        moving = use_motion & (jnp.linalg.norm(ts[:, 2:4], axis=1) > 5.0)
        ts = ts.at[:, 4].set(jnp.where(moving, jnp.arctan2(ts[:, 3], ts[:, 2]), ts[:, 4]))
        u, warm = jax.vmap(refine_lane, in_axes=(0, 0, 0, 0, None, 0))(a * limits, warm, ts, st.info["path_xy"], lam, g)
        a_exec = jnp.where(refine_on, jnp.clip(u / limits, -1, 1), a)
        ns = jax.vmap(env.step)(st, a_exec)
        live = ~done
        succ = succ | (live & (ns.metrics["success"] > 0))
        fail = fail | (live & (ns.metrics["failure"] > 0))
        length = jnp.where(live, t + 1, length)
        vsum = vsum + jnp.where(live, a_exec[:, 0], 0.0)
        return (ns, warm, done | (ns.done > 0), succ, fail, length, vsum), (ns.metrics["path_ratio"], g)

    f = jnp.zeros((B,), bool)
    c0 = (st, warm, f, f, f, jnp.zeros((B,), jnp.int32), jnp.zeros((B,)))
    (_, _, _, succ, fail, length, vsum), (pr, gs) = jax.lax.scan(body, c0, jnp.arange(T))
    return succ, fail, length, vsum / jnp.maximum(length, 1), pr[jnp.clip(length - 1, 0, T - 1), jnp.arange(B)], gs


out = {}
print(f"d_max {d_max} mm, v_min {v_min} mm/s")
for row in rows:
    parts = row.split(":")
    lam, on = (0.0, False) if parts[0] == "plain" else (float(parts[0]), True)
    ug, um = on and parts[1] == "env", on and len(parts) > 2 and parts[2] == "motion"
    t0 = time.time()
    s, f, n, v, p, gs = jax.device_get(run(jnp.float32(lam), on, ug, um))
    r = dict(success=int(s.sum()), failure=int(f.sum()), n=B, path_ratio=round(float(p.mean()), 3),
             mean_v_exec_frac=round(float(v.mean()), 3), steps_success=float(n[s].mean()) if s.any() else None,
             g_min_median_max=[round(float(q), 2) for q in np.quantile(gs, [0, 0.5, 1])] if ug else None)
    out[row] = r
    print(row, f"{time.time() - t0:.0f} s", r, flush=True)
tag = ("_motion" if any("motion" in r for r in rows) else "") + (f"_vmin{v_min:g}" if v_min else "")
json.dump({"d_max_mm": d_max, "v_min_mm_s": v_min, "rows": out}, open(f"refine_heading_gain_dmax{d_max:g}{tag}.json", "w"), indent=1)
