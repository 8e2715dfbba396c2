import time, jax, collections
tr = collections.Counter()
def lis(ev, d, **kw):
    if ev.endswith("jaxpr_trace_duration"): tr[kw.get("fun_name")] += d
jax.monitoring.register_event_duration_secs_listener(lis)
from endojax import evaluation as E
from endojax.agents.train import make_train
preset = E.experiment_preset(True); env = E.experiment_env(preset)
t = time.time(); trainer = make_train(env, preset.train); print("make_train s", round(time.time() - t, 1))
t = time.time(); ti = trainer.init.trace(jax.random.PRNGKey(0)); print("init trace s", round(time.time() - t, 1))
s = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
t = time.time(); tc = trainer.chunk.trace(s); print("chunk trace s", round(time.time() - t, 1))
print({k: round(v, 1) for k, v in tr.items()})
