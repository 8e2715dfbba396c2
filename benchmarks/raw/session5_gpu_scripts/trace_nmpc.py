"""Session 17: kernel trace of bench_nmpc's timed receding-horizon step (fast configuration) at one batch size.

Run from gpu_src with experiments/ on PYTHONPATH:  python3 trace_nmpc.py 4096 $OUT/nmpc_trace [SPEC]
(SPEC a bench_nmpc --configs entry, default "fast"; session 19 added it, e.g. "fast:linear_solve=cg").
Writes nmpc_trace_<batch>.json / .md (endojax.kernel_profile: kernel time, launches, busy fraction, top kernels).
"""
import json, sys
from pathlib import Path
import jax
import bench_nmpc as B
from endojax import kernel_profile as kp

batch, out = int(sys.argv[1]), Path(sys.argv[2])
out.mkdir(parents=True, exist_ok=True)
spec = sys.argv[3] if len(sys.argv) > 3 else "fast"
tag = "" if spec == "fast" else "_" + "".join(c if c.isalnum() else "_" for c in spec)
cfg = B.config_from_spec(spec)
inst = B.make_instances(0, 200, cfg)
f = B.step_fn(cfg)
(x0, url, path), w = B.device_args(B.tile(inst, batch), cfg)
args = (x0, url, path, B.cold_batch(cfg, batch), w)
compiled = f.lower(*args).compile()
p = kp.profile_compiled(compiled, args, scopes=[], calls=5, top=40)
rec = {"device": B.device_name(), "batch": batch, "config": spec, **p.to_json()}
(out / f"nmpc_trace_{batch}{tag}.json").write_text(json.dumps(rec, indent=1))
(out / f"nmpc_trace_{batch}{tag}.md").write_text(kp.markdown(p, f"Kernels of one {spec} NMPC step, {batch} solves, {rec['device']}"))
print(json.dumps({k: v for k, v in rec.items() if k != "top_ops"}))
