"""Phased scripted probe: variants [(tip_s, body_s, [(n, v, om), ...]), ...]; per-env stiffness; one compile."""
import sys, ast, time, pickle, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "/tmp/jam")
from common import build, patch_smooth
from mod_arch import moved_lsa
kw = ast.literal_eval(sys.argv[1]); tgt = sys.argv[2]; var = ast.literal_eval(open(sys.argv[3]).read())
T = int(sys.argv[4]); tag = sys.argv[5]
shift = kw.pop("_lsa_shift", None); sk = kw.pop("_smooth_k", 0.0)
tree = moved_lsa(shift)[0] if shift is not None else kw.pop("_tree", None)
env = build(kw, tgt, tree)
if sk > 0: patch_smooth(env, sk)
kw = {**kw, "_lsa_shift": shift, "_smooth_k": sk}
N = len(var)
acts = np.zeros((N, T, 2), np.float32)
for i, (_, _, ph) in enumerate(var):
    t = 0
    for n, v, om in ph:
        acts[i, t:t + n] = (v, om); t += n
    acts[i, t:] = ph[-1][1:]  # last phase continues
ts = jnp.asarray([v[0] for v in var], jnp.float32); bs = jnp.asarray([v[1] for v in var], jnp.float32)
A = jnp.asarray(acts)
def rollout(keys):
    def reset(k, t, b):
        s = env.reset(k)
        return s.replace(info={**s.info, "tip_s": t, "body_s": b})
    s = jax.vmap(reset)(keys, ts, bs)
    def body(s, a):
        ns = jax.vmap(env.step)(s, a)
        done = s.done > 0.5
        ns = jax.tree.map(lambda x, y: jnp.where(done.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), s, ns)
        out = dict(rem=ns.info["remaining_mm"], succ=ns.metrics["success"], fail=ns.metrics["failure"],
                   pen=ns.metrics["penetration_max_mm"], ins=ns.metrics["inserted_mm"], tip=ns.info["tip_mm"],
                   pts=ns.info["wire_points_mm"], F=ns.metrics["wall_force_max_un"])
        return ns, out
    return jax.lax.scan(body, s, jnp.swapaxes(A, 0, 1))
t0 = time.time()
s, out = jax.jit(rollout)(jax.random.split(jax.random.PRNGKey(0), N))
out = jax.tree.map(np.asarray, out)
print(kw, tgt, "wall", round(time.time() - t0), "initial", float(s.info["initial_path_mm"][0]), flush=True)
nsucc = 0
for i in range(N):
    f = out["fail"][:, i]; fs = int(f.argmax()) if f.max() > 0 else -1
    sc = out["succ"][:, i]; ss = int(sc.argmax()) if sc.max() > 0 else -1
    nsucc += ss >= 0
    print(f"{var[i]}: min rem {out['rem'][:, i].min():.1f} @ {out['rem'][:, i].argmin()}, "
          f"success@{ss}, fail@{fs}, pen {out['pen'][-1, i]:.2f}, ins {out['ins'][-1, i]:.1f}, tip {out['tip'][-1, i].round(1)}, Fmax {out['F'][-1, i]:.0f}")
print("successes", nsucc, "of", N)
pickle.dump(dict(out=out, V=np.array([[v[0], v[1], 0, 0, 1.0, 0] for v in var]), var=var, kw=kw, tgt=tgt,
                 state=jax.tree.map(np.asarray, s)), open(f"/tmp/jam/{tag}.pkl", "wb"))
