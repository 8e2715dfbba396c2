"""Session 27: turns this folder's training records into benchmarks/train_per_target_nvidia-h200_session27.{json,md}
(run from the repository root): DDPG per target (finished, 524,288 env steps) and the SAC run the timeout killed."""
import json
from pathlib import Path

RAW = Path("benchmarks/raw/gpu_h200_session27_2026-12-24")
OUT = Path("benchmarks/train_per_target_nvidia-h200_session27")
TARGETS = ("bct", "lcca", "lsa")
EVAL_KEYS = ("env_steps", "wall_clock_s", "episodes", "success_rate", "length_mean", "path_ratio_mean", "return_mean")
TRAIN_KEYS = ("env_steps", "wall_clock_s", "chunk_s", "episodes", "episode_success", "episode_path_ratio")
ENVSET = ("--env-set stiffness_scale_range=(1.0,1.0) --env-set friction_range=None --env-set action_noise_std=0.0 "
          "--env-set initial_insertion_extra_mm=10.0")
RUNS = {
    "ddpg": ("train_ddpg_per_target", "XLA_FLAGS= PERT=1 ALGOS=ddpg STEPS=524288 BUDGET_ddpg=400 TMO_ddpg=430 CKPT_S=20 "
             "EXPORT=0 TRAINSET=\"--train-set checkpoint_replay=False --train-set eval_every_chunks=0\" bash train2.sh",
             "finished: 524,288 env steps per target, 194 s in the trainer (232 s for the process)"),
    "sac": ("train_sac_per_target_killed", "XLA_FLAGS= PERT=1 ALGOS=sac STEPS=524288 BUDGET_sac=440 TMO_sac=470 CKPT_S=30 "
            "EXPORT=0 TRAINSET=\"--train-set checkpoint_replay=False --train-set eval_every_chunks=2\" bash train2.sh",
            "killed by its 470 s timeout (exit 124): nothing was recorded after the first in-training evaluation "
            "(written at 253 s), so that evaluation, its best-policy export and the third chunk took over 210 s; not "
            "diagnosed"),
}
rec = {"date": "2026-12-24", "per_target": True, "XLA_FLAGS": "", "env_set": ENVSET, "runs": {}}
md = []
for algo, (folder, command, outcome) in RUNS.items():
    card = (RAW / folder / "gpu.txt").read_text().splitlines()[1].split(",")[0].strip()
    rec["device"] = card
    run = {"command": f'ENVSET="{ENVSET}" ' + command, "outcome": outcome, "targets": {}}
    for t in TARGETS:
        rs = [json.loads(line) for line in open(RAW / folder / f"metrics_{algo}_{t}.jsonl") if line.strip()]
        run["targets"][t] = {"train": [{k: r.get(k) for k in TRAIN_KEYS} for r in rs if r["kind"] == "train"],
                             "eval": [{k: r.get(k) for k in EVAL_KEYS} for r in rs if r["kind"] == "eval"]}
    rec["runs"][algo] = run
    md += [f"## {algo.upper()} + LSTM per target", "", f"`{run['command']}`: {outcome}. Raw: `{RAW / folder}/`.", "",
           "Training chunks (sampled training episodes of each chunk):", "",
           "| env steps per target | chunk (s) | wall clock (s) | BCT success | LCCA success | LSA success | BCT path | LCCA path | LSA path |",
           "|---|---|---|---|---|---|---|---|---|"]
    for i, r in enumerate(run["targets"]["lsa"]["train"]):
        b, c, s = (run["targets"][t]["train"][i] for t in TARGETS)
        md.append(f"| {r['env_steps']:,} | {r['chunk_s']:.1f} | {r['wall_clock_s']:.0f} | {b['episode_success']:.3f} | "
                  f"{c['episode_success']:.3f} | {s['episode_success']:.3f} | {b['episode_path_ratio']:.3f} | "
                  f"{c['episode_path_ratio']:.3f} | {s['episode_path_ratio']:.3f} |")
    ev = run["targets"]["lsa"]["eval"]
    if ev:
        md += ["", "Deterministic evaluations (50 episodes per target, the trainer's evaluation keys):", "",
               "| env steps per target | BCT success | LCCA success | LSA success | LSA steps | BCT path | LCCA path | LSA path |",
               "|---|---|---|---|---|---|---|---|"]
        for i, r in enumerate(ev):
            b, c, s = (run["targets"][t]["eval"][i] for t in TARGETS)
            md.append(f"| {r['env_steps']:,} | {b['success_rate']:.2f} | {c['success_rate']:.2f} | {s['success_rate']:.2f} | "
                      f"{s['length_mean']:.1f} | {b['path_ratio_mean']:.3f} | {c['path_ratio_mean']:.3f} | {s['path_ratio_mean']:.3f} |")
    md.append("")
head = [f"# Per-target training on one {rec['device']} (2026-12-24, session 27)", "",
        "`compare_anatomies.py --train-only --per-target` (three targets in one vmapped program, 2048 envs each) with "
        f"the session-24 LCCA settings (`{ENVSET}`), XLA's GEMM autotuning on (`XLA_FLAGS=`). One chunk = 131,072 env "
        "steps per target; its time includes the compile in the first.", ""]
OUT.with_suffix(".json").write_text(json.dumps(rec, indent=1))
OUT.with_suffix(".md").write_text("\n".join(head + md))
print("written")
