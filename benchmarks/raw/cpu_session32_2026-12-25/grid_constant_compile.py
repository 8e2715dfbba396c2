import sys, time, jax
from endojax import evaluation as E
from endojax.agents.train import make_train
spacing = float(sys.argv[1])
preset = E.with_env_overrides(E.experiment_preset(True), [f"sdf_grid_spacing_mm={spacing}"])
t=time.time(); env = E.experiment_env(preset); print("env", round(time.time()-t,1))
tr = make_train(env, preset.train_config("sac"))
st = jax.eval_shape(tr.init, jax.random.PRNGKey(0))
t=time.time(); low = tr.chunk.trace(st).lower(); t1=time.time()-t
t=time.time(); c = low.compile(); t2=time.time()-t
t=time.time(); ci = tr.init.trace(jax.random.PRNGKey(0)).lower().compile(); t3=time.time()-t
print(f"spacing {spacing}: chunk trace+lower {t1:.1f} s, compile {t2:.1f} s; init trace+lower+compile {t3:.1f} s")
