"""MJX Newton solver's line-search iteration cap (ls_iterations; its line search is a fixed-length scan of
lax.cond, so under vmap every iteration's work is done whatever the convergence): env speed, kernel counts and
outcome differences against the default 8, on bench_env's random-action rollout (10-segment wire)."""
import sys, time, json, os
sys.path.insert(0, "experiments")
import numpy as np, jax, jax.numpy as jnp
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
from endojax.sim import physics as P
from endojax import kernel_profile as kp
import bench_env as BE
batch, steps = int(sys.argv[1]), int(sys.argv[2])
lss = [int(x) for x in sys.argv[3].split(",")]
sdf = os.environ.get("SDF", "tree")
key = os.environ.get("FIELD", "ls_iterations")
runs = {}
for ls in lss:
    env = make_env(default_arch(), sdf=sdf, **{key: ls}, **BE.segments_to_wire(10))
    r = BE.make_rollout(env, batch, steps)
    t0 = time.perf_counter(); c = r.lower(jax.random.PRNGKey(0)).compile(); comp = time.perf_counter() - t0
    runs[ls] = (env, c, comp)
out = {}
for ls, (env, c, comp) in runs.items():
    s, tot = c(jax.random.PRNGKey(5))
    out[ls] = {"compile_s": round(comp, 1), "qpos": np.asarray(s.pipeline_state.qpos), "tip": np.asarray(s.info["tip_mm"]),
               "failures": float(tot["failures"]), "pen_ok_mm": float(tot["penetration_max_ok_mm"]), "ended": float(tot["episodes_ended"])}
ref = out[lss[0]]
ts = {ls: [] for ls in lss}
for rep in range(int(os.environ.get("REPS", "4"))):
    for ls, (env, c, comp) in runs.items():
        t0 = time.perf_counter(); jax.block_until_ready(c(jax.random.PRNGKey(2 + rep))); ts[ls].append(time.perf_counter() - t0)
for ls in lss:
    o = out[ls]
    rec = {key: ls, "sdf": sdf, "batch": batch, "steps": steps, "compile_s": o["compile_s"],
           "env_steps_per_s": round(batch * steps / float(np.median(ts[ls])), 2),
           "failures": o["failures"], "episodes_ended": o["ended"], "penetration_max_ok_mm": round(o["pen_ok_mm"], 4),
           "tip_diff_vs_first_mm_max": float(np.max(np.linalg.norm(o["tip"] - ref["tip"], axis=-1))),
           "tip_diff_vs_first_mm_median": float(np.median(np.linalg.norm(o["tip"] - ref["tip"], axis=-1)))}
    if os.environ.get("TRACE"):
        env, c, _ = runs[ls]
        p = kp.profile_compiled(c, lambda i: (jax.random.PRNGKey(10 + i),), P.PHYSICS_SCOPES, calls=1)
        rec["kernels_per_call"] = p.kernels_per_call
        rec["launches_by_scope"] = {k: int(v) for k, v in p.launches_by_scope.items()}
    print(json.dumps(rec), flush=True)
