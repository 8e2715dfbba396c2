"""Session 26: turns this folder's raw files into benchmarks/train_sac_per_target_kept_best_nvidia-h100_session26.{json,md}
(run from the repository root)."""
import json
from pathlib import Path

RAW = Path("benchmarks/raw/gpu_h100_session26_2026-12-24/train_sac_per_target")
OUT = Path("benchmarks")
CARD = (RAW / "gpu.txt").read_text().splitlines()[1].split(",")[0].strip()
TARGETS = ("bct", "lcca", "lsa")
EVAL_KEYS = ("env_steps", "wall_clock_s", "episodes", "success_rate", "length_mean", "path_ratio_mean", "return_mean")
TRAIN_KEYS = ("env_steps", "wall_clock_s", "chunk_s", "episodes", "episode_success", "episode_path_ratio")


def rows(t):
    return [json.loads(line) for line in open(RAW / f"metrics_sac_{t}.jsonl") if line.strip()]


rec = {"device": CARD, "date": "2026-12-24", "algorithm": "sac", "per_target": True, "XLA_FLAGS": "",
       "command": "XLA_FLAGS= PERT=1 ALGOS=sac STEPS=786432 BUDGET_sac=420 TMO_sac=470 CKPT_S=30 EXPORT=0 "
                  "TRAINSET=\"--train-set checkpoint_replay=False --train-set eval_every_chunks=3\" ENVSET=\"--env-set "
                  "stiffness_scale_range=(1.0,1.0) --env-set friction_range=None --env-set action_noise_std=0.0 "
                  "--env-set initial_insertion_extra_mm=10.0\" bash train2.sh",
       "call_wall_s": 470.4, "targets": {}}
for t in TARGETS:
    rs = rows(t)
    rec["targets"][t] = {"train": [{k: r.get(k) for k in TRAIN_KEYS} for r in rs if r["kind"] == "train"],
                         "eval": [{k: r.get(k) for k in EVAL_KEYS} for r in rs if r["kind"] == "eval"]}
tr = rec["targets"]["lsa"]["train"]
ev = rec["targets"]["lsa"]["eval"]
# the first evaluation (its compile included) sits between the end of chunk 3 and the start of chunk 4
rec["first_eval_s"] = tr[3]["wall_clock_s"] - tr[3]["chunk_s"] - tr[2]["wall_clock_s"]
rec["env_steps_per_target"] = tr[-1]["env_steps"]
(OUT / "train_sac_per_target_kept_best_nvidia-h100_session26.json").write_text(json.dumps(rec, indent=1))
md = [f"# SAC + LSTM per target with the kept best policy ({CARD}, 2026-12-24, session 26)", "",
      "`compare_anatomies.py --train-only --algo sac --per-target` (three targets in one vmapped program, 2048 envs each) "
      "with the session-24 LCCA settings (`--env-set stiffness_scale_range=(1.0,1.0) --env-set friction_range=None "
      "--env-set action_noise_std=0.0 --env-set initial_insertion_extra_mm=10.0`), XLA autotuning on, "
      "`--train-set checkpoint_replay=False --train-set eval_every_chunks=3`, a 420 s time box in one call "
      f"({rec['call_wall_s']:.0f} s). It stopped at {rec['env_steps_per_target']:,} of the planned 786,432 env steps per target: "
      f"the first deterministic evaluation took {rec['first_eval_s']:.0f} s (its compile), which cost a chunk. "
      "Raw: `benchmarks/raw/gpu_h100_session26_2026-12-24/train_sac_per_target/`.", "",
      "Training chunks (sampled training episodes of each chunk):", "",
      "| env steps per target | chunk (s) | wall clock (s) | BCT success | LCCA success | LSA success | BCT path | LCCA path | LSA path |",
      "|---|---|---|---|---|---|---|---|---|"]
for i, r in enumerate(tr):
    b, c, s = (rec["targets"][t]["train"][i] for t in TARGETS)
    md.append(f"| {r['env_steps']:,} | {r['chunk_s']:.1f} | {r['wall_clock_s']:.0f} | {b['episode_success']:.3f} | "
              f"{c['episode_success']:.3f} | {s['episode_success']:.3f} | {b['episode_path_ratio']:.3f} | "
              f"{c['episode_path_ratio']:.3f} | {s['episode_path_ratio']:.3f} |")
md += ["", "Deterministic evaluations (50 episodes per target, the trainer's evaluation keys; each target's best is kept "
       "in `<target>/best_policy/`):", "",
       "| env steps per target | BCT success | LCCA success | LSA success | LSA steps | BCT path | LCCA path | LSA path |",
       "|---|---|---|---|---|---|---|---|"]
for i, r in enumerate(ev):
    b, c, s = (rec["targets"][t]["eval"][i] for t in TARGETS)
    md.append(f"| {r['env_steps']:,} | {b['success_rate']:.2f} | {c['success_rate']:.2f} | {s['success_rate']:.2f} | "
              f"{s['length_mean']:.1f} | {b['path_ratio_mean']:.3f} | {c['path_ratio_mean']:.3f} | {s['path_ratio_mean']:.3f} |")
(OUT / "train_sac_per_target_kept_best_nvidia-h100_session26.md").write_text("\n".join(md) + "\n")
print("written")
