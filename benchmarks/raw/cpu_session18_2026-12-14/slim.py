"""Prototype: the substep scan carrying only the state fields of mjx.Data (the rest rebuilt from the incoming data).
Compares against the full-Data carry: bitwise equality of the env's outputs over K control steps, kernel counts and
time of bench_env's random-action rollout."""
import sys, time, json, os
sys.path.insert(0, "experiments")
import numpy as np, jax, jax.numpy as jnp
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
from endojax.sim import physics as P
from mujoco import mjx
from endojax import kernel_profile as kp
import bench_env as BE

KEEP = tuple(os.environ.get("KEEP", "qpos,qvel,act,qacc_warmstart,userdata,time").split(","))

def slim(phys):
    def substeps(m, d, ctrl, n, sdf_fn=None):
        def body(c, _):
            base = d if os.environ.get("BASE") == "d" else mjx.make_data(m)
            dd, st = phys.step(m, base.replace(**c), ctrl, sdf_fn)
            return {k: getattr(dd, k) for k in KEEP}, st
        c, st = jax.lax.scan(body, {k: getattr(d, k) for k in KEEP}, None, length=int(n))
        return d.replace(**c), P.StepStats(jnp.mean(st.wall_force_sum_un), jnp.max(st.wall_force_max_un),
                                           jnp.max(st.penetration_max_mm), jnp.all(st.finite), jnp.any(st.outside))
    return phys._replace(substeps=substeps)

nseg, batch, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
sdf = sys.argv[4] if len(sys.argv) > 4 else "tree"
env_a = make_env(default_arch(), sdf=sdf, **BE.segments_to_wire(nseg))
env_b = make_env(default_arch(), sdf=sdf, **BE.segments_to_wire(nseg))
env_b.physics = slim(env_b.physics)
ra, rb = BE.make_rollout(env_a, batch, steps), BE.make_rollout(env_b, batch, steps)
ca = ra.lower(jax.random.PRNGKey(0)).compile(); cb = rb.lower(jax.random.PRNGKey(0)).compile()
sa, ta = ca(jax.random.PRNGKey(5)); sb, tb = cb(jax.random.PRNGKey(5))
same = {k: bool(np.array_equal(np.asarray(ta[k]), np.asarray(tb[k]))) for k in ta}
for name, a, b in (("qpos", sa.pipeline_state.qpos, sb.pipeline_state.qpos), ("obs", sa.obs, sb.obs),
                   ("reward", sa.reward, sb.reward), ("userdata", sa.pipeline_state.userdata, sb.pipeline_state.userdata)):
    same[name] = bool(np.array_equal(np.asarray(a), np.asarray(b)))
print(json.dumps({"keep": KEEP, "bitwise_same": same, "totals": {k: np.asarray(v).tolist() for k, v in ta.items() if k in ("failures", "episodes_ended", "penetration_max_ok_mm")}}))
def timeit(c, reps=int(os.environ.get("REPS", "5"))):
    jax.block_until_ready(c(jax.random.PRNGKey(1)))
    ts = []
    for r in range(reps):
        t0 = time.perf_counter(); jax.block_until_ready(c(jax.random.PRNGKey(2 + r))); ts.append(time.perf_counter() - t0)
    return ts
tA, tB = [], []
for _ in range(3):
    tA += timeit(ca); tB += timeit(cb)
print(json.dumps({"nseg": nseg, "batch": batch, "steps": steps, "sdf": sdf, "full_carry_env_steps_per_s": batch * steps / np.median(tA),
                  "slim_carry_env_steps_per_s": batch * steps / np.median(tB)}))
if os.environ.get("TRACE"):
    for name, c in (("full", ca), ("slim", cb)):
        p = kp.profile_compiled(c, lambda i: (jax.random.PRNGKey(10 + i),), P.PHYSICS_SCOPES, calls=2)
        copies = sum(o["count"] for o in p.top_ops if o["opcode"] == "copy")
        print(json.dumps({"carry": name, "kernels_per_call": p.kernels_per_call, "launches_by_scope": p.launches_by_scope, "wall_us": p.wall_us}))
