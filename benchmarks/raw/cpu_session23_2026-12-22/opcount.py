"""Static op counts of one vmapped env step (16 envs, default arch, 10-segment wire) at the commit on PYTHONPATH:
StableHLO ops (lowered, before XLA) and, after XLA:CPU optimisation, the instructions executed per step
(fusions, custom calls, while loops, ...) in the entry and in every while body. A proxy for the GPU's kernel count."""
import collections, json, os, re
import jax
from endojax.anatomy.arch import default_arch
from endojax.env.navigation import make_env
env = make_env(default_arch(), n_segments=10) if "n_segments" in make_env.__code__.co_varnames else make_env(default_arch())
try:
    env = make_env(default_arch(), n_body=6, n_tip=4)
except TypeError:
    pass
keys = jax.random.split(jax.random.PRNGKey(0), 16)
state = jax.jit(jax.vmap(env.reset))(keys)
act = jax.numpy.zeros((16, 2))
lowered = jax.jit(jax.vmap(env.step)).lower(state, act)
shlo = lowered.as_text()
ops = collections.Counter(re.findall(r"= (stablehlo\.[a-z_]+)", shlo))
compiled = lowered.compile().as_text()
# computations: name -> list of instruction opcodes
comps, cur = {}, None
for line in compiled.splitlines():
    m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
    if m and ("ENTRY" in line or line.startswith("%") or re.match(r"^[\w.\-]+ ", line)):
        cur = m.group(1); comps[cur] = []; continue
    if line.strip() == "}":
        cur = None; continue
    if cur is not None:
        m2 = re.match(r"^\s*(?:ROOT )?%?[\w.\-]+ = (.+?) ([a-z][a-z\-]*)\(", line)
        if m2: comps[cur].append(m2.group(2))
fusion_bodies = set(re.findall(r"calls=%?([\w.\-]+)", compiled))
whiles = re.findall(r"while\(.*condition=%?([\w.\-]+), body=%?([\w.\-]+)", compiled)
skip = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}
def executed(name):
    return [op for op in comps.get(name, []) if op not in skip]
entry = [n for n in comps if "main" in n.lower() or n.startswith("ENTRY")]
entry_name = re.search(r"ENTRY %?([\w.\-]+)", compiled).group(1)
out = {"commit": os.environ.get("TAG"), "stablehlo_ops": sum(ops.values()),
       "stablehlo_top": ops.most_common(8),
       "entry_executed_ops": len(executed(entry_name)),
       "while_bodies": {b: {"ops": len(executed(b)), "kinds": collections.Counter(executed(b)).most_common(5)} for _, b in whiles},
       "fusions_total": sum(1 for n in comps for op in comps[n] if op == "fusion"),
       "custom_calls_total": sum(1 for n in comps for op in comps[n] if op == "custom-call"),
       "substeps": getattr(env, "substeps", None),
       "whiles_in": {n[:40]: comps[n].count("while") for n in comps if comps[n].count("while")}}
print(json.dumps(out))
if os.environ.get("DETAIL"):
    big = max((b for _, b in whiles), key=lambda b: len(executed(b)))
    print("biggest body kinds:", collections.Counter(executed(big)).most_common())
    print("entry kinds:", collections.Counter(executed(entry_name)).most_common())
    # which computations contain while ops
    for n in comps:
        c = comps[n].count("while")
        if c: print("while ops in", n[:60], c)
