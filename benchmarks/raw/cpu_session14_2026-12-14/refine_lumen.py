"""Session 14 variant of ../cpu_session13_2026-12-14/refine_knee.py: "lumen" rows give the NMPC the distal tip's
position but the heading of the projected centreline at the tip's nearest point (and the tip's velocity projected
onto that tangent), i.e. the model predicts that insertion moves the tip along the lumen, not along the J's pointing.
Hypothesis: the tube stops braking (the plan's motion no longer leaves the tube). A third row field ":g0" sets the
model's heading gain to 0 (omega then does not move the predicted tip: the NMPC only sets the speed, and keeps the
intent's omega up to the curvature limit). Optional 4th argument: v_ref in mm/s (default the experiments'); 5th: the horizon H.
Original docstring:
The scripted LCCA push of benchmarks/raw/cpu_session12_2026-12-14/refine_heading_gain.py (5 variants x 2
reset keys of the experiments' full env, 80 steps), refined by the experiments' fast NMPC (H 20, Q x 0.03),
with the NMPC's tip state taken at the J's *knee* (the wire point where the tip section starts: position,
heading of the last body segment, velocity from the knee's displacement) instead of at the distal tip.
Hypothesis (session 12): the J advances knee first, so the knee moves along the model's heading where the
distal tip does not, and it lies nearer the centreline (the tube brakes less).
Run: python refine_lumen.py [d_max_mm] [rows] [v_min_mm_s], rows like "plain,0:tip,0:knee,0.1:knee".
"""
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from endojax import evaluation as E
from endojax.anatomy import projection
from endojax.control import kinematic, nmpc
from endojax.control.refine import init_carry, refine, RefineCarry

d_max = float(sys.argv[1]) if len(sys.argv) > 1 else 12.0
rows = (sys.argv[2] if len(sys.argv) > 2 else "plain,0:tip,0:lumen,0.1:tip,0.1:lumen,1:tip,1:lumen").split(",")
v_min = float(sys.argv[3]) if len(sys.argv) > 3 else E.NMPC_V_MIN_MM_S
v_ref_kw = {"v_ref_mm_s": float(sys.argv[4])} if len(sys.argv) > 4 else {}
if len(sys.argv) > 5:  # 5th argument: the horizon H (default the experiments' 20)
    v_ref_kw["horizon"] = int(sys.argv[5])
E.enable_compilation_cache("/tmp/jax_cache_lumen")
preset = E.experiment_preset(False)
env = E.experiment_env(preset)
ncfg = E.nmpc_config_for_env(env, **{**dict(preset.nmpc_kw), "d_max_mm": d_max, "v_min_mm_s": v_min, **v_ref_kw})
VARIANTS = [(0.45, 1.0), (0.55, 1.0), (0.65, 1.0), (0.55, 0.7), (0.65, 0.7)]
keys = E.keys_for_target(env, "lcca", 2, 0)
turn = jnp.asarray([v[0] for v in VARIANTS] * 2, jnp.float32)
speed = jnp.asarray([v[1] for v in VARIANTS] * 2, jnp.float32)
reset_keys = jnp.asarray(np.concatenate([np.stack([k] * len(VARIANTS)) for k in keys]))
B, T = reset_keys.shape[0], 80
frame_rad = float(env.wire.omega_max_rad_s / env.config.control_hz)
limits = env.action_limits
base_w = nmpc.cost_weights(ncfg, jnp.float32)
K = env.wire.n_tip
DT = env.config.control_dt_s


def knee_xy_theta(pts):
    """pts (n+1, 3) -> (2,) projected knee, () heading of the last body segment."""
    return projection.project(pts[-K - 1], env.rot), projection.heading(pts[-K - 1] - pts[-K - 2], env.rot)


def lumen_state(ts, path_xy):
    """(5,) tip state -> the same position, heading = path tangent at the nearest point, velocity along it."""
    _, tan = kinematic.point_at_arclength(path_xy, kinematic.closest_arclength(ts[:2], path_xy)[None])
    t = tan[0] / jnp.linalg.norm(tan[0])
    v = jnp.dot(ts[2:4], t) * t
    return jnp.concatenate([ts[:2], v, jnp.arctan2(t[1], t[0])[None]])


def refine_lane(u_rl, warm, tip_state, path_xy, lam, gain):
    act = refine(lambda o, c: (u_rl, c), ncfg, base_w._replace(lambda_mpc=lam))
    u, c, info = act(jnp.zeros((1,)), RefineCarry((), warm), tip_state, path_xy, gain)
    return u, c.warm, info.d_violation_mm


@jax.jit
def run(lam, refine_on, use_knee, use_lumen, gain):
    st = jax.vmap(env.reset)(reset_keys)
    warm = init_carry((), ncfg, (B,), jnp.float32).warm
    zero = jnp.zeros_like(speed)
    knee0, _ = jax.vmap(knee_xy_theta)(st.info["wire_points_mm"])

    def body(c, t):
        st, warm, prev_knee, done, succ, fail, length, vsum, dsum = c
        push, rotate = jnp.stack([speed, zero], 1), jnp.stack([zero, turn / (8 * frame_rad)], 1)
        a = jnp.where(t < 2, push, jnp.where(t < 10, rotate, push))
        knee, th = jax.vmap(knee_xy_theta)(st.info["wire_points_mm"])
        vel = jnp.where(t > 0, (knee - prev_knee) / DT, 0.0)
        ts_knee = jnp.concatenate([knee, vel, th[:, None]], 1)
        ts_lumen = jax.vmap(lumen_state)(st.info["tip_state"], st.info["path_xy"])
        ts = jnp.where(use_knee, ts_knee, jnp.where(use_lumen, ts_lumen, st.info["tip_state"]))
        u, warm, dv = jax.vmap(refine_lane, in_axes=(0, 0, 0, 0, None, None))(
            a * limits, warm, ts, st.info["path_xy"], lam, gain)
        a_exec = jnp.where(refine_on, jnp.clip(u / limits, -1, 1), a)
        ns = jax.vmap(env.step)(st, a_exec)
        live = ~done
        succ = succ | (live & (ns.metrics["success"] > 0))
        fail = fail | (live & (ns.metrics["failure"] > 0))
        length = jnp.where(live, t + 1, length)
        vsum = vsum + jnp.where(live, a_exec[:, 0], 0.0)
        dsum = dsum + jnp.where(live & refine_on, dv, 0.0)
        return (ns, warm, knee, done | (ns.done > 0), succ, fail, length, vsum, dsum), ns.metrics["path_ratio"]

    f = jnp.zeros((B,), bool)
    z = jnp.zeros((B,))
    c0 = (st, warm, knee0, f, f, f, jnp.zeros((B,), jnp.int32), z, z)
    (_, _, _, _, succ, fail, length, vsum, dsum), pr = jax.lax.scan(body, c0, jnp.arange(T))
    n = jnp.maximum(length, 1)
    return succ, fail, length, vsum / n, pr[jnp.clip(length - 1, 0, T - 1), jnp.arange(B)], dsum / n


out = {}
print(f"d_max {d_max} mm, v_min {v_min} mm/s, v_ref {ncfg.v_ref_mm_s} mm/s, H {ncfg.horizon}")
for row in rows:
    parts = row.split(":")
    lam, on = (0.0, False) if parts[0] == "plain" else (float(parts[0]), True)
    knee = on and parts[1] == "knee"
    lumen = on and parts[1] == "lumen"
    gain = 0.0 if parts[2:] == ["g0"] else 1.0
    t0 = time.time()
    s, f, n, v, p, d = jax.device_get(run(jnp.float32(lam), on, knee, lumen, jnp.float32(gain)))
    r = dict(success=int(s.sum()), failure=int(f.sum()), n=B, path_ratio=round(float(p.mean()), 3),
             mean_v_exec_frac=round(float(v.mean()), 3), steps_success=float(n[s].mean()) if s.any() else None,
             mean_d_violation_mm=round(float(d.mean()), 2) if on else None)
    out[row] = r
    print(row, f"{time.time() - t0:.0f} s", r, flush=True)
tag = (f"_vmin{v_min:g}" if v_min else "") + (f"_vref{ncfg.v_ref_mm_s:g}" if "v_ref_mm_s" in v_ref_kw else "") + (f"_H{ncfg.horizon}" if "horizon" in v_ref_kw else "") + ("_g0" if any(r.endswith(":g0") for r in rows) else "")
json.dump({"d_max_mm": d_max, "v_min_mm_s": v_min, "rows": out}, open(f"refine_lumen_dmax{d_max:g}{tag}.json", "w"), indent=1)
