"""CPU timing of the per-target population (make_variant_train) against one run (make_train) on the
quick experiment env: compile (first chunk) and steady chunk time. No persistent cache.
python benchmarks/raw/cpu_session11_2026-12-14/variant_train_timing.py"""
import time

import jax

from endojax import evaluation as E
from endojax.agents.seeds import make_variant_train
from endojax.agents.train import make_train

preset = E.experiment_preset(True)
env = E.experiment_env(preset)
cfg = preset.train_config("sac").replace(total_env_steps=10**9)


def timed(init, chunk, label, members):
    t = time.perf_counter(); s = init(); jax.block_until_ready(s); t_init = time.perf_counter() - t
    t = time.perf_counter(); s, m = chunk(s); jax.block_until_ready(s); t_first = time.perf_counter() - t
    ts = []
    for _ in range(3):
        t = time.perf_counter(); s, m = chunk(s); jax.block_until_ready(s); ts.append(time.perf_counter() - t)
    steady = min(ts)
    print(f"{label}: init {t_init:.1f} s, first chunk (compile) {t_first:.1f} s, steady chunk {steady:.2f} s "
          f"= {members * cfg.env_steps_per_chunk / steady:.0f} env steps/s over {members} member(s)", flush=True)


tr = make_train(env, cfg)
timed(lambda: tr.init(jax.random.PRNGKey(0)), tr.chunk, "one run (3 targets drawn)", 1)
for M in (3,):
    ids = env.target_ids_of(E.TARGETS[:M])[:, None]
    st = make_variant_train(env, cfg, lambda e, a: e.with_target_ids(a), ids)
    timed(st.init, st.chunk, f"make_variant_train, {M} targets", M)
print(jax.devices()[0].device_kind, jax.__version__)
