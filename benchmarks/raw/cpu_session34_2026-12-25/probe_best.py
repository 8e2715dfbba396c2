import json, tempfile, pathlib
import endojax
from endojax.agents.train import train, train_preset, make_train
from endojax.env.toy import PointNavigation
env = PointNavigation(); config = train_preset("cpu-toy"); trainer = make_train(env, config)
e1 = config.eval_every_chunks * config.env_steps_per_chunk
print("e1", e1, config.eval_every_chunks, config.env_steps_per_chunk, config.eval_episodes)
d = pathlib.Path(tempfile.mkdtemp())
train(env, config, d / "a", total_env_steps=5 * e1, progress=False, trainer=trainer)
for x in (d / "a" / "metrics.jsonl").read_text().splitlines():
    r = json.loads(x)
    if r["kind"] == "eval": print(r["env_steps"], r["success_rate"], r.get("return_mean"))
