"""Stability probe like tests/test_navigation_env.py's: B envs x T forward-biased random steps, reset on done.
Per-env variants: (tip_s, force_un). usage: stab.py '{env kw}' '[(tip_s, force), ...]' per_variant T tag"""
import sys, ast, time, pickle, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "/tmp/jam")
from common import build
kw = ast.literal_eval(sys.argv[1]); var = ast.literal_eval(sys.argv[2]); per = int(sys.argv[3]); T = int(sys.argv[4])
tag = sys.argv[5]
env = build({"tip_stiffness_scale": 1.0, **kw}, "lcca")  # tip_s multiplies this
wire = env.wire; vmax = wire.v_insert_max_mm_s; tau = wire.drive_time_constant_s
inner = env._model
def _model(info):
    m, tree = inner(info)
    F = info.get("force", None)
    if F is None or wire.drive != "hold":
        return m, tree
    kv = F / vmax; kp = kv / tau
    gp = m.actuator_gainprm.at[0, 0].set(kv).at[2, 0].set(kp)
    bp = m.actuator_biasprm.at[0, 2].set(-kv).at[2, 1].set(-kp)
    fr = m.jnt_actfrcrange.at[0].set(jnp.stack([-F, F]))
    return m.replace(actuator_gainprm=gp, actuator_biasprm=bp, jnt_actfrcrange=fr), tree
env._model = _model
B = len(var) * per
ts = jnp.repeat(jnp.asarray([v[0] for v in var], jnp.float32), per)
fs = jnp.repeat(jnp.asarray([v[1] for v in var], jnp.float32), per)
def reset(k):
    s = jax.vmap(env.reset)(k)
    return s.replace(info={**s.info, "tip_s": ts, "body_s": jnp.ones(B), "force": fs})
def rollout(key):
    s = reset(jax.random.split(key, B))
    def body(carry, t):
        s, key = carry
        key, ka, kr = jax.random.split(key, 3)
        a = jax.random.uniform(ka, (B, 2), minval=-1.0, maxval=1.0)
        a = a.at[:, 0].set(jnp.abs(a[:, 0]))
        ns = jax.vmap(env.step)(s, a)
        fail = ns.metrics["failure"]; nonf = ns.metrics["failure_nonfinite"]
        pen = ns.metrics["penetration_max_mm"]
        fresh = reset(jax.random.split(kr, B))
        d = ns.done > 0.5
        ns = jax.tree.map(lambda x, y: jnp.where(d.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), fresh, ns)
        return (ns, key), (fail, nonf, pen, ns.info["tip_mm"])
    return jax.lax.scan(body, (s, key), jnp.arange(T))
t0 = time.time()
_, (fail, nonf, pen, tip) = jax.jit(rollout)(jax.random.PRNGKey(3))
fail, nonf = np.asarray(fail), np.asarray(nonf)
print(kw, "wall", round(time.time() - t0), flush=True)
for j, v in enumerate(var):
    sl = slice(j * per, (j + 1) * per)
    f = fail[:, sl]
    where = np.argwhere(f > 0)
    print(v, f"failures {int(f.sum())} / {f.size} ({100 * f.sum() / f.size:.2f}%), nonfinite {int(nonf[:, sl].sum())}, max pen {np.asarray(pen)[:, sl].max():.2f}",
          "steps", where[:8, 0].tolist())
pickle.dump(dict(fail=fail, tip=np.asarray(tip), var=var, per=per), open(f"/tmp/jam/{tag}.pkl", "wb"))
