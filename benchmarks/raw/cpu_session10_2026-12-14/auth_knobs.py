# NMPC authority vs lambda on env states (CPU study): mean R-norm intervention |u_exec - u_RL|_R
import time, json, sys, numpy as np, jax, jax.numpy as jnp
from endojax import evaluation as E
from endojax.control import nmpc, kinematic
E.enable_compilation_cache("/tmp/nm/.jax_cache")
preset = E.experiment_preset(False)
env = E.experiment_env(preset)
keys = np.concatenate([E.keys_for_target(env, t, 4, 0) for t in ("lsa", "lcca", "bct")])
B = len(keys)
v_reset, v_step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
st = v_reset(jnp.asarray(keys))
rng = np.random.default_rng(0)
states, paths = [], []
t0 = time.time()
for t in range(60):
    a = np.stack([np.ones(B) * 0.8, rng.uniform(-1, 1, B)], -1).astype(np.float32)
    st = v_step(st, jnp.asarray(a))
    if t % 6 == 5:
        states.append(np.asarray(st.info["tip_state"])); paths.append(np.asarray(st.info["path_xy"]))
print("rollout", round(time.time() - t0), "s", flush=True)
X = np.concatenate(states); P = np.concatenate(paths)
ok = np.all(np.isfinite(X), -1); X, P = X[ok], P[ok]
n = len(X); R = 3
X = np.repeat(X, R, 0); P = np.repeat(P, R, 0)
lim = np.asarray(env.action_limits, np.float32)
U = (rng.uniform(-1, 1, (n * R, 2)) * lim).astype(np.float32)
U[:, 0] = np.abs(U[:, 0])  # insertion intents (v_min 0 in the experiments)
print("instances", len(X), flush=True)
out = {}
import os
HOR = int(os.environ.get("HOR", 20)); LAMS = [float(x) for x in os.environ.get("LAMS", "0,0.05,0.1,0.2,0.3,0.5,1").split(",")]
if os.environ.get("FULLV"): U[:, 0] = lim[0]
for s in [float(x) for x in sys.argv[1].split(",")]:
    kw = dict(preset.nmpc_kw)
    base = nmpc.default_config()
    cfg = E.nmpc_config_for_env(env, **{**{k: v for k, v in kw.items() if k in ("v_min_mm_s",)}}, d_max_mm=float(os.environ.get("DMAX", 12)),
                                q_position_per_mm2=base.q_position_per_mm2 * s,
                                q_velocity_s2_per_mm2=base.q_velocity_s2_per_mm2 * s,
                                q_heading_per_rad2=base.q_heading_per_rad2 * s, horizon=HOR)
    if len(sys.argv) > 2 and sys.argv[2] == "fast":
        cfg = cfg.replace(**nmpc.FAST_SETTINGS)
    w0 = nmpc.cost_weights(cfg, jnp.float32)
    def one(x0, u, p, lam):
        xr = kinematic.reference_trajectory(x0, p, cfg.horizon, cfg.dt_s, cfg.v_ref_mm_s)
        return nmpc.solve(cfg, x0, u, xr, p, None, w0._replace(lambda_mpc=lam)).u[0]
    f = jax.jit(jax.vmap(one), compiler_options=nmpc.compiler_options())
    for lam in LAMS:
        t0 = time.time()
        ue = np.asarray(f(jnp.asarray(X), jnp.asarray(U), jnp.asarray(P), jnp.full((len(X),), lam, jnp.float32)))
        d = ue - U
        nr = np.sqrt(np.sum(np.asarray(w0.r) * d * d, -1))
        out[f"{s}/{lam}"] = dict(norm=float(nr.mean()), dv=float(np.abs(d[:, 0]).mean()), dw=float(np.abs(d[:, 1]).mean()),
                                 v_exec=float(ue[:, 0].mean()), v_rl=float(U[:, 0].mean()))
        print("dmax", os.environ.get("DMAX", 12), "H", HOR, "fullv" if os.environ.get("FULLV") else "randv", "q scale", s, "lambda", lam, {k: round(v, 3) for k, v in out[f"{s}/{lam}"].items()}, round(time.time() - t0), "s", flush=True)

