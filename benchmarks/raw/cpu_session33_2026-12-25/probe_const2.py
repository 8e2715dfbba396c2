import sys, jax, re
if sys.argv[1] == "simplified":
    jax.config.update("jax_use_simplified_jaxpr_constants", True)
from endojax import evaluation as E
from endojax.agents.train import make_train
preset = E.experiment_preset(True); env = E.experiment_env(preset)
trainer = make_train(env, preset.train)
txt = trainer.init.trace(jax.random.PRNGKey(0)).lower().as_text()
print("MB", len(txt)/1e6)
consts = re.findall(r"stablehlo.constant dense<(.{0,20})[^>]*> : tensor<([^>]*)>", txt)
import collections
sizes = collections.Counter()
for m in re.finditer(r"stablehlo.constant dense<([^>]*)> : tensor<([^>]*)>", txt):
    sizes[m.group(2)] += len(m.group(1))
print(sizes.most_common(5))
print(type(env.tree.grid.values_mm), env.tree.grid.values_mm.shape)
