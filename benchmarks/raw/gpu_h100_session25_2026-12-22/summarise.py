"""Session 25: turns this folder's raw files into the benchmark records (run from the repository root):
benchmarks/train_autotune_nvidia-h100_session25.{json,md} and benchmarks/train_sac_per_target_nvidia-h100_session25.{json,md,png}.
"""
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

RAW = Path("benchmarks/raw/gpu_h100_session25_2026-12-22")
S14 = Path("benchmarks/raw/gpu_h100_session14_2026-12-14")
OUT = Path("benchmarks")
CARD = "NVIDIA H100 80GB HBM3"


def rows(path):
    return [json.loads(line) for line in open(path) if line.strip()]


# ---- the A/B: bench_train gpu-arch, updates from the first step, 2 chunks, one process per flag
ab = {"device": CARD, "jax": "0.11.2", "date": "2026-12-22",
      "command": "bench17.sh: bench_train.py --preset gpu-arch --total-env-steps 262144 --no-env-only "
                 "--set learning_starts_env_steps=0 --set random_actions_env_steps=0 (timeout 175 s per process)",
      "runs": {}}
for tag, flags in (("autotune_on", ""), ("autotune_0", "--xla_gpu_autotune_level=0")):
    ch = [{k: r[k] for k in ("env_steps", "grad_steps", "wall_clock_s", "env_steps_per_s")}
          for r in rows(RAW / "autotune_ab" / f"metrics_{tag}.jsonl") if r["kind"] == "train"]
    ab["runs"][tag] = {"XLA_FLAGS": flags, "chunks": ch, "timed_out_at_s": 175,
                       "steady_env_steps_per_s": ch[1]["env_steps_per_s"] if len(ch) > 1 else None}
# ---- per-target SAC (compare_anatomies --train-only --per-target): chunk seconds, autotuning on (s25) vs off (s14)
s25 = {t: [r for r in rows(RAW / "train_sac_per_target" / f"metrics_sac_{t}.jsonl") if r["kind"] == "train"]
       for t in ("bct", "lcca", "lsa")}
s14 = [r for r in rows(S14 / "metrics_sac_lsa.jsonl") if r["kind"] == "train"]


def steady(rs):
    # chunks that neither compile nor restore (the first chunk of each call does)
    xs = sorted(r["chunk_s"] for r in rs[1:])
    return xs[len(xs) // 2]


pt = {"device": CARD, "targets": 3, "env_steps_per_chunk_per_target": 131072,
      "session25_autotune_on": {"median_chunk_s": steady(s25["lsa"]), "first_chunk_s": s25["lsa"][0]["chunk_s"],
                                "first_chunk_wall_clock_s": s25["lsa"][0]["wall_clock_s"]},
      "session14_autotune_0": {"median_chunk_s": steady(s14), "first_chunk_s": s14[0]["chunk_s"],
                               "first_chunk_wall_clock_s": s14[0]["wall_clock_s"]}}
for k in ("session25_autotune_on", "session14_autotune_0"):
    pt[k]["env_steps_per_s_all_targets"] = 3 * 131072 / pt[k]["median_chunk_s"]
ab["per_target_sac"] = pt
(OUT / "train_autotune_nvidia-h100_session25.json").write_text(json.dumps(ab, indent=1))
on, off = ab["runs"]["autotune_on"], ab["runs"]["autotune_0"]
md = [f"# XLA GEMM autotuning and the training loop ({CARD}, jax 0.11.2, 2026-12-22, session 25)", "",
      "bench_train `gpu-arch` (SAC + LSTM 700, critics 400 x 3, 2048 envs, 10-segment wire), updates from the first step "
      "(512 per chunk of 131,072 env steps), one process per XLA flag in one call (`benchmarks/raw/session5_gpu_scripts/bench17.sh`; "
      "raw: `benchmarks/raw/gpu_h100_session25_2026-12-22/autotune_ab/`).", "",
      "| XLA_FLAGS | chunk 1 (compile included): wall clock at its end | chunk 2 (512 updates) env steps/s |", "|---|---|---|"]
for tag, r in (("autotune_on", on), ("autotune_0", off)):
    c = r["chunks"]
    s2 = f"{c[1]['env_steps_per_s']:,.0f}" if len(c) > 1 else "not reached before the 175 s timeout"
    md.append(f"| `{r['XLA_FLAGS'] or '(empty: autotuning on)'}` | {c[0]['wall_clock_s']:.1f} s | {s2} |")
md += ["", "Per-target SAC (`compare_anatomies.py --train-only --algo sac --per-target`, three targets in one vmapped "
       "program, 2048 envs each), chunk of 131,072 env steps per target:", "",
       "| run | XLA_FLAGS | first chunk (compile) | steady chunk | env steps/s, three targets |", "|---|---|---|---|---|",
       f"| session 25 | (empty) | {pt['session25_autotune_on']['first_chunk_s']:.1f} s | {pt['session25_autotune_on']['median_chunk_s']:.1f} s | "
       f"{pt['session25_autotune_on']['env_steps_per_s_all_targets']:,.0f} |",
       f"| session 14 (`benchmarks/raw/gpu_h100_session14_2026-12-14/`) | `--xla_gpu_autotune_level=0` | "
       f"{pt['session14_autotune_0']['first_chunk_s']:.1f} s | {pt['session14_autotune_0']['median_chunk_s']:.1f} s | "
       f"{pt['session14_autotune_0']['env_steps_per_s_all_targets']:,.0f} |", "",
       "The session-14 row is older code on another H100 of the same kind; session 24's bisect found no code change in the "
       "single-target loop's speed between 2026-12-13 and today (`docs/training.md`)."]
(OUT / "train_autotune_nvidia-h100_session25.md").write_text("\n".join(md) + "\n")

# ---- the per-target SAC learning curves (training episodes of each chunk)
rec = {"device": CARD, "date": "2026-12-22", "algorithm": "sac", "per_target": True,
       "env_set": ["stiffness_scale_range=(1.0,1.0)", "friction_range=None", "action_noise_std=0.0",
                   "initial_insertion_extra_mm=10.0"],
       "XLA_FLAGS": "", "calls": 3, "budget_s_per_call": [370, 300, 250], "curves": {}}
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
for t, rs in s25.items():
    cur = [{"env_steps": r["env_steps"], "wall_clock_s": r["wall_clock_s"], "success": r.get("episode_success"),
            "steps": r.get("episode_steps"), "path_ratio": r.get("episode_path_ratio"), "episodes": r["episodes"]}
           for r in rs]
    rec["curves"][t] = cur
    x = [c["env_steps"] / 1e6 for c in cur]
    axes[0].plot(x, [c["success"] for c in cur], marker="o", label=t.upper())
    axes[1].plot(x, [c["path_ratio"] for c in cur], marker="o", label=t.upper())
rec["env_steps_per_target"] = s25["lsa"][-1]["env_steps"]
rec["wall_clock_s"] = s25["lsa"][-1]["wall_clock_s"]
for ax, name in zip(axes, ("training-episode success rate", "training-episode path ratio")):
    ax.set_xlabel("env steps per target (M)")
    ax.set_ylabel(name)
    ax.grid(alpha=0.3)
    ax.legend()
fig.suptitle(f"SAC + LSTM, one policy per target, {CARD}")
fig.tight_layout()
fig.savefig(OUT / "train_sac_per_target_nvidia-h100_session25.png", dpi=110)
(OUT / "train_sac_per_target_nvidia-h100_session25.json").write_text(json.dumps(rec, indent=1))
md = [f"# SAC + LSTM per target on the default arch ({CARD}, 2026-12-22, session 25)", "",
      "`XLA_FLAGS= PERT=1 ENVSET=... ALGOS=sac bash train2.sh` three times (BUDGET_sac 370, 300, 250 s; each resumes the last "
      "checkpoint): `compare_anatomies.py --train-only --algo sac --per-target` with `--env-set stiffness_scale_range=(1.0,1.0) "
      "--env-set friction_range=None --env-set action_noise_std=0.0 --env-set initial_insertion_extra_mm=10.0` (the session-24 "
      "LCCA settings). Training episodes of each chunk (not the deterministic evaluation); raw: "
      "`benchmarks/raw/gpu_h100_session25_2026-12-22/train_sac_per_target/`.", "",
      "| env steps per target | wall clock (s) | BCT success | LCCA success | LSA success | BCT path | LCCA path | LSA path |",
      "|---|---|---|---|---|---|---|---|"]
for i, r in enumerate(s25["lsa"]):
    b, c, s = (s25[t][i] for t in ("bct", "lcca", "lsa"))
    md.append(f"| {r['env_steps']:,} | {r['wall_clock_s']:.0f} | {b['episode_success']:.3f} | {c['episode_success']:.3f} | "
              f"{s['episode_success']:.3f} | {b['episode_path_ratio']:.3f} | {c['episode_path_ratio']:.3f} | {s['episode_path_ratio']:.3f} |")
md += ["", "![curves](train_sac_per_target_nvidia-h100_session25.png)"]
(OUT / "train_sac_per_target_nvidia-h100_session25.md").write_text("\n".join(md) + "\n")
print("written")
