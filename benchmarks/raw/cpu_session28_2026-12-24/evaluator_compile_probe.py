import sys, time, jax, numpy as np
from endojax import evaluation as E
from endojax.control import nmpc
from endojax.agents.networks import ActorCriticNetworks
jax.config.update("jax_compilation_cache_dir", None)
preset = E.experiment_preset(True)
t=time.perf_counter(); env = E.experiment_env(preset); print("env", time.perf_counter()-t, flush=True)
net = preset.train.network_config(env.observation_size, env.action_size)
p = ActorCriticNetworks(net).init(jax.random.PRNGKey(3)); d=env.observation_size
params = {"embedder": p["embedder"], "policy": p["policy"], "obs_norm": {"mean": np.zeros(d, np.float32), "std": np.ones(d, np.float32)}}
spec = E.PolicySpec(net, normalize=False)
mode = sys.argv[1]
kw = dict(preset.nmpc_kw)
if mode == "fast": kw.update(nmpc.FAST_SETTINGS)
if mode == "none": ncfg = None
else: ncfg = E.nmpc_config_for_env(env, **kw)
ev = E.make_evaluator(env, spec, ncfg, block=preset.block, record=True)
lanes = E.make_lanes(E.keys_for_target(env, "lcca", 2, 0), refine_on=ncfg is not None, lambda_mpc=0.1)
t=time.perf_counter(); r = ev.run(params, lanes); print(mode, "compile+run", time.perf_counter()-t, ev.compile_s, ev.run_s, flush=True)
