import cProfile, pstats, time, jax, numpy as np, sys
from endojax import evaluation as E
from endojax.agents.networks import ActorCriticNetworks
preset = E.experiment_preset(True); env = E.experiment_env(preset)
net = preset.train.network_config(env.observation_size, env.action_size)
p = ActorCriticNetworks(net).init(jax.random.PRNGKey(3)); d = env.observation_size
params = {"embedder": p["embedder"], "policy": p["policy"], "obs_norm": {"mean": np.zeros(d, np.float32), "std": np.ones(d, np.float32)}}
spec = E.PolicySpec(net, normalize=False)
ncfg = E.nmpc_config_for_env(env, **dict(preset.nmpc_kw))
ev = E.make_evaluator(env, spec, ncfg, block=preset.block, record=True)
k = E.keys_for_target(env, "lcca", 2, 0); pk = np.asarray(jax.random.split(jax.random.PRNGKey(9), 2))
lanes = E.make_lanes(k, pk, stochastic=[False, False], refine_on=[False, True], lambda_mpc=[0, 0.1])
# find the jitted program and trace only
import inspect
pr = cProfile.Profile()
t = time.time()
fn = ev._program if hasattr(ev, "_program") else None
print([a for a in dir(ev) if not a.startswith("__")])
params = jax.tree.map(jax.numpy.asarray, params)
block = E.Lanes(*(jax.numpy.asarray(np.concatenate([f, np.repeat(f[:1], ev.block - 2, axis=0)])) for f in lanes))
pr.enable(); t = time.time()
tr = ev._program.trace(params, block)
pr.disable(); print("trace s", time.time() - t)
st = pstats.Stats(pr); st.sort_stats("cumulative").print_stats(45)
