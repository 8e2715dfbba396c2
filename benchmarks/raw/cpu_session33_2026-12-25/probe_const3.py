import time, jax, numpy as np
from endojax import evaluation as E
from endojax.agents.train import make_train
preset = E.experiment_preset(True); env = E.experiment_env(preset)
trainer = make_train(env, preset.train)
t = time.time(); c = trainer.init.lower(jax.random.PRNGKey(0)).compile(); print("init lower+compile s", round(time.time() - t, 1))
st = c(jax.random.PRNGKey(0))
t = time.time(); cc = trainer.chunk.lower(st).compile(); print("chunk lower+compile s", round(time.time() - t, 1))
for i in range(3):
    t = time.time(); st, m = cc(st); jax.block_until_ready(st); print("chunk run s", round(time.time() - t, 2))
print("obs sum", float(np.asarray(st.collector.env_state.obs).sum()), "env_steps", int(st.env_steps))
