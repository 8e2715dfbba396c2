"""Refinement-weight ablation: one SAC+LSTM policy, NMPC refinement at each lambda_MPC.

    python experiments/ablation_lambda.py --quick                       # CPU, a few minutes
    python experiments/ablation_lambda.py --train-only --budget-s 400   # full: train / resume SAC (repeat)
    python experiments/ablation_lambda.py --out results/ablation_lambda/full

Every row is evaluated on the same episodes (identical reset keys, so identical initial
conditions), deterministic policy (tanh of the mean; --sampled: sampled in every row), target
--target (default lcca) on the default arch; the rows are the plain policy ("RL only", no
refinement) and RL + NMPC at each lambda of the grid (full: 0.0, 0.1, ..., 1.0; quick: 0, 0.1,
0.5, 1). All rows x episodes run as the lanes of one compiled rollout (endojax.evaluation),
lambda being a per-lane input.

Per row: success rate (k/n), steps of successful episodes (mean +- std), path ratio, return,
intervention of the refinement (R-norm, |dv| mm/s, |domega| rad/s, per step), boundary
violations (share of episodes whose tip came closer than d_min to the wall; share of steps),
wall force (mean and max, uN), failures. Writes results.json, results.md and
lambda_heatmap.png (normalised scores, 1 = best, of success, return, steps, path ratio).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from endojax import evaluation as E
from endojax import metrics as M

EXPERIMENT = "ablation_lambda"
# The paper reports these only as statements about the grid (Sec. "Ablation on Refinement
# Weighting Factor"); numbers quoted: success > 85% for lambda in [0, 0.5], 70% -> 40% above 0.5,
# best at lambda = 0.1.
PUBLISHED = {"success_above_for_lambda_le_0.5": 0.85, "success_range_above_0.5": [0.70, 0.40], "best_lambda": 0.1}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    E.add_common_args(ap)
    ap.add_argument("--target", default="lcca", choices=E.TARGETS)
    ap.add_argument("--sampled", action="store_true",
                    help="sample the policy (tanh(mean + std * eps)) in every row instead of tanh(mean); the same "
                         "compiled program, so a second run hits the compilation cache")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    preset, env = E.setup(args)
    pol, prov = E.provide_policy("sac", args, preset, env, args.checkpoint, targets=(args.target,))
    if pol is None or args.train_only:
        print("training not finished: run the same command again to resume" if pol is None else "trained")
        E.write_training_status(args, prov)
        return None if pol is None else prov
    if args.per_target:
        pol = pol[args.target]  # (the policy trained on this target alone)
        prov = {**prov, "policy_folder": str(pol.folder), "per_target_policy_of": args.target}
    out = E.results_dir(args.out, EXPERIMENT)
    n_ep = args.episodes or preset.episodes
    lambdas = list(preset.lambdas)
    keys = E.keys_for_target(env, args.target, n_ep, args.seed)
    rows = [("RL only", False, 0.0)] + [(f"lambda={lam:.1f}", True, lam) for lam in lambdas]
    # (sampled: every row draws the same policy noise, fold_in(reset key, 1), so rows differ by lambda alone)
    lanes = E.concat_lanes(*[E.make_lanes(keys, stochastic=args.sampled, refine_on=on, lambda_mpc=lam)
                             for _, on, lam in rows])
    ncfg = E.experiment_nmpc_config(env, preset, args.nmpc)
    ev = E.make_evaluator(env, pol.spec, ncfg, block=preset.block, record=True)
    res = ev.run(pol.params, lanes)
    table = []
    for i, (name, on, lam) in enumerate(rows):
        idx = slice(i * n_ep, (i + 1) * n_ep)
        table.append({"row": name, "refine": on, "lambda_mpc": lam if on else None, **E.summarize(res, idx)})

    # Heatmap over the refined rows: normalised so that 1 = the best lambda of each metric.
    refined = [r for r in table if r["refine"]]
    scores = {
        "success": M.normalised_scores([r["success"]["rate"] for r in refined]),
        "return": M.normalised_scores([r["return"]["mean"] for r in refined]),
        "steps": M.normalised_scores([r["steps_success"]["mean"] for r in refined], higher_is_better=False),
        "path_ratio": M.normalised_scores([r["path_ratio"]["mean"] for r in refined]),
    }
    _heatmap(out / "lambda_heatmap.png", lambdas, scores)
    result = {
        "experiment": EXPERIMENT, "mode": preset.name, "target": args.target, "episodes_per_row": n_ep,
        "seed": args.seed, "deterministic_policy": not args.sampled, "lambdas": lambdas, "rows": table,
        "normalised_scores": {k: v.tolist() for k, v in scores.items()},
        "per_episode": {k: np.asarray(v).tolist() for k, v in res.items() if k not in E.TRAJECTORY_KEYS},
        "policy": prov, "nmpc_config": ncfg.__dict__, "env": {"kw": dict(preset.env_kw), "targets": E.TARGETS},
        "hardware": E.hardware(), "compile_plus_first_block_s": ev.compile_s, "rollout_s": ev.run_s,
        "wall_clock_s": time.perf_counter() - t_start, "published": PUBLISHED, "command": sys.argv,
    }
    E.write_json(out / "results.json", result)
    (out / "results.md").write_text(_markdown(result))
    print(f"results in {out}")
    return result


def _heatmap(path, lambdas, scores):
    from endojax import figures  # noqa: F401  (sets the Agg backend)
    import matplotlib.pyplot as plt

    names = list(scores)
    data = np.stack([scores[k] for k in names])
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * len(lambdas), 3.0))
    im = ax.imshow(data, cmap="viridis", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(range(len(lambdas)), [f"{lam:.1f}" for lam in lambdas])
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("lambda_MPC")
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            if np.isfinite(data[i, j]):
                ax.text(j, i, f"{data[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        color="w" if data[i, j] < 0.5 else "k")
    fig.colorbar(im, ax=ax, label="normalised score (1 = best)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _markdown(r: dict) -> str:
    hw = r["hardware"]
    lines = [
        f"# Refinement-weight ablation ({r['mode']})", "",
        f"Target {r['target'].upper()} on the default arch, {r['episodes_per_row']} episodes per row from identical "
        f"reset keys (seed {r['seed']}), "
        + ("deterministic policy" if r["deterministic_policy"] else "sampled policy (tanh(mean + std * eps))")
        + f". Hardware: {hw['device']} ({hw['cpu']}, "
        f"{hw['cpu_count']} cores), jax {hw['jax']}; wall clock {r['wall_clock_s']:.0f} s "
        f"(rollout compile + first block {r['compile_plus_first_block_s']:.0f} s). Policy: `{r['policy']['source']}`.", "",
        "| row | success | steps (successes) | path ratio | return | intervention (R-norm) | |dv| mm/s | "
        "|domega| rad/s | tip near wall (episodes) | near-wall steps | wall force mean / max (uN) | failures |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        s = row["success"]
        lines.append(
            f"| {row['row']} | {100 * s['rate']:.0f}% ({s['k']}/{s['n']}) | {E.fmt_ms(row['steps_success'], 1)} | "
            f"{E.fmt_ms(row['path_ratio'])} | {E.fmt_ms(row['return'])} | {E.fmt_ms(row['intervention_norm'])} | "
            f"{row['intervention_v_mm_s']['mean']:.2f} | {row['intervention_omega_rad_s']['mean']:.2f} | "
            f"{100 * row['boundary_violation_rate']:.0f}% | {100 * row['near_wall_step_fraction']:.1f}% | "
            f"{row['wall_force_mean_un']['mean']:.0f} / {row['wall_force_max_un']['mean']:.0f} | "
            f"{100 * row['failure_rate']:.0f}% |")
    best = max((row for row in r["rows"] if row["refine"]), key=lambda x: (x["success"]["rate"], -np.nan_to_num(
        x["steps_success"]["mean"], nan=1e9)))
    lines += [
        "", "![normalised scores](lambda_heatmap.png)", "",
        "## Against the published ablation", "",
        "Published (the method's paper, Sec. IV ablation and Fig. 4a): success above 85% for lambda in [0, 0.5], "
        "falling from 70% to 40% above 0.5; lambda = 0.1 best.", "",
        f"Here: best refined row by success (then fewer steps) is **{best['row']}** with "
        f"{100 * best['success']['rate']:.0f}% success; success for lambda <= 0.5: "
        + ", ".join(f"{100 * x['success']['rate']:.0f}%" for x in r["rows"] if x["refine"] and x["lambda_mpc"] <= 0.5)
        + "; above 0.5: "
        + (", ".join(f"{100 * x['success']['rate']:.0f}%" for x in r["rows"] if x["refine"] and x["lambda_mpc"] > 0.5)
           or "-")
        + ".",
    ]
    if r["mode"] == "quick":
        lines += ["", "**Quick mode**: a tiny policy trained for a few hundred steps on a 7-segment wire, "
                      f"{r['env']['kw']['max_steps']}-step episodes and a reduced NMPC; these numbers test the "
                      "pipeline and say nothing about the method."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
