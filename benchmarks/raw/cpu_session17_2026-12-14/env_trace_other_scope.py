import sys, jax, collections
sys.path.insert(0, "experiments")
import bench_env as B
from endojax import kernel_profile as kp
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
env = make_env(default_arch(), sdf="tree", **B.segments_to_wire(10))
run = B.make_rollout(env, 4, 1)
c = run.lower(jax.random.PRNGKey(0)).compile()
p = kp.profile_compiled(c, lambda i: (jax.random.PRNGKey(10 + i),), ("physics/tree","physics/contacts","physics/rows","physics/velocity","physics/solve","physics/integrate"), calls=2, top=100000)
ins = kp.hlo_instructions(c.as_text())
agg = collections.defaultdict(lambda: [0.0, 0.0])
for r in p.top_ops:
    if r["scope"] == "other":
        on = ins[r["op"]][1]
        key = "/".join(on.split("/")[:6])
        agg[key][0] += r["count"]; agg[key][1] += r["us"]
for k, v in sorted(agg.items(), key=lambda kv: -kv[1][0])[:30]:
    print(f"{v[0]:8.0f} launches {v[1]:9.0f} us  {k}")
print("---- empty op_name by opcode/name")
agg2 = collections.defaultdict(lambda: [0.0, 0.0])
for r in p.top_ops:
    if r["scope"] == "other" and not ins[r["op"]][1]:
        k = r["opcode"] + " " + r["op"].rstrip("0123456789.")
        agg2[k][0] += r["count"]; agg2[k][1] += r["us"]
for k, v in sorted(agg2.items(), key=lambda kv: -kv[1][0])[:15]:
    print(f"{v[0]:8.0f} launches {v[1]:9.0f} us  {k}")
