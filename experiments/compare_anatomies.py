"""Comparison across targets: SAC, DDPG and SAC + NMPC refinement (ours), plus held-out arches.

    python experiments/compare_anatomies.py --quick
    python experiments/compare_anatomies.py --train-only --algo sac  --budget-s 400   # full: repeat until finished
    python experiments/compare_anatomies.py --train-only --algo ddpg --budget-s 400
    python experiments/compare_anatomies.py --out results/compare_anatomies/full
    python experiments/compare_anatomies.py --per-target ...   # one policy per target (same commands)

Training: one SAC+LSTM and one DDPG+LSTM policy, identical settings and budgets
(`endojax.evaluation.experiment_preset`), each on the default arch with the target drawn per
episode from brachiocephalic (BCT), left common carotid (LCCA) and left subclavian (LSA); the
target's image position is in the observation. With --per-target instead one policy per target and
algorithm, the three trained together as one vmapped program (`evaluation.train_targets_with_budget`;
<run-root>/<algo>/<target>/), each evaluated on its own target. (The paper does not say which it did.)
"Ours" is the SAC policy refined by the NMPC at the preset's lambda (quick 0.1, the method's; full 0.7,
session 29's LSA ablation), the decoupled design: the policy is not retrained with the refinement.

Evaluation: per target, the same episodes (reset keys) for every method, deterministic policies,
50 episodes (quick: 3). Table as in the paper: success k/n, steps of successful episodes
mean +- std, path ratio mean +- std, reward (episode return) mean +- std; aggregated success rate,
relative step reduction of ours against each baseline and Welch's t-test p-values on the steps of
successful episodes (scipy). The same episodes again with the SAC policy sampled, unrefined and
refined ("SAC sampled", "Ours sampled": `table_sampled`, `aggregate_sampled`), in the same compiled
program. Generalisation row: the same policies on generated arches of seeds
never used in training (types I, II, IV), episodes spread over the three targets.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from endojax import evaluation as E
from endojax import metrics as M

EXPERIMENT = "compare_anatomies"
# Table "Comparison of performance evaluations ... across multiple anatomical geometries".
PUBLISHED = {
    "bct": {"SAC": {"success": (46, 50), "steps": (85.89, 18.23), "path_ratio": (0.957, 0.075), "reward": (2.198, 0.195)},
            "DDPG": {"success": (43, 50), "steps": (88.51, 9.89), "path_ratio": (0.978, 0.032), "reward": (2.205, 0.186)},
            "Ours": {"success": (49, 50), "steps": (71.55, 10.14), "path_ratio": (0.984, 0.008), "reward": (2.215, 0.056)}},
    "lcca": {"SAC": {"success": (47, 50), "steps": (94.24, 14.65), "path_ratio": (0.965, 0.069), "reward": (2.123, 0.165)},
             "DDPG": {"success": (46, 50), "steps": (118.24, 25.62), "path_ratio": (0.959, 0.019), "reward": (2.105, 0.086)},
             "Ours": {"success": (48, 50), "steps": (71.74, 3.62), "path_ratio": (0.981, 0.016), "reward": (2.142, 0.074)}},
    "lsa": {"SAC": {"success": (45, 50), "steps": (98.75, 8.21), "path_ratio": (0.982, 0.007), "reward": (2.038, 0.112)},
            "DDPG": {"success": (42, 50), "steps": (128.74, 13.21), "path_ratio": (0.985, 0.023), "reward": (2.045, 0.074)},
            "Ours": {"success": (49, 50), "steps": (70.92, 5.18), "path_ratio": (0.986, 0.005), "reward": (2.221, 0.064)}},
    "headline": {"ours_success_above": 0.96, "step_reduction": 0.293, "welch_p_below": 0.003},
}
METHODS = ("SAC", "DDPG", "Ours")
# The same SAC policy sampled (tanh(mean + std * eps)) instead of tanh(mean), unrefined and refined:
# the paper's 50 episodes "with identical initialization conditions" have a spread of steps, which a
# deterministic policy in a deterministic simulator would not give. (DDPG's actor is deterministic.)
SAMPLED = ("SAC sampled", "Ours sampled")
MAIN_ONLY = "main table only (generalisation running)"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    E.add_common_args(ap)
    ap.add_argument("--checkpoint-ddpg", default=None, help="DDPG policy (folder, checkpoint or run); skips training")
    ap.add_argument("--algo", choices=("sac", "ddpg", "both"), default="both", help="with --train-only: which to train")
    ap.add_argument("--lambda", dest="lam", type=float, default=None, help="refinement weight of ours (default: the preset's)")
    ap.add_argument("--skip-generalisation", action="store_true", help="no held-out arches row")
    ap.add_argument("--train-targets", default=None,
                    help="with --train-only --per-target: train only these targets (comma-separated, e.g. lcca), "
                         "in <run-root>/<algo>/<target>/ as one vmapped program of that many members")
    args = ap.parse_args(argv)
    train_targets = None
    if args.train_targets is not None:
        if not (args.train_only and args.per_target):
            ap.error("--train-targets needs --train-only and --per-target (the comparison evaluates every target)")
        train_targets = tuple(t.strip().lower() for t in args.train_targets.split(",") if t.strip())
        if not train_targets or any(t not in E.TARGETS for t in train_targets):
            ap.error(f"--train-targets {args.train_targets!r}: choose from {', '.join(E.TARGETS)}")
    t_start = time.perf_counter()
    preset, env = E.setup(args)
    want = ("sac", "ddpg") if args.algo == "both" or not args.train_only else (args.algo,)
    pols, prov = {}, {}
    for algo in want:
        ck = args.checkpoint if algo == "sac" else args.checkpoint_ddpg
        pols[algo], prov[algo] = E.provide_policy(algo, args, preset, env, ck, targets=train_targets)
    if args.train_only or any(p is None for p in pols.values()):
        if any(p is None for p in pols.values()):
            print("training not finished: run the same command again to resume")
        E.write_training_status(args, prov)
        return prov
    out = E.results_dir(args.out, EXPERIMENT)
    n_ep = args.episodes or preset.episodes
    lam = preset.lambda_selected if args.lam is None else args.lam
    ncfg = E.experiment_nmpc_config(env, preset, args.nmpc)
    keys = {t: E.keys_for_target(env, t, n_ep, args.seed) for t in E.TARGETS}

    evaluators = []

    per_target = bool(args.per_target)

    def params(algo: str, t: str):
        return pols[algo][t].params if per_target else pols[algo].params

    def evaluate(env_, keys_by_target):
        """{method: {target: per-episode dict}} on env_."""
        spec = {a: (next(iter(pols[a].values())) if per_target else pols[a]).spec for a in pols}
        ev_sac = E.make_evaluator(env_, spec["sac"], ncfg, block=preset.block, record=True)
        ev_ddpg = E.make_evaluator(env_, spec["ddpg"], None, block=preset.block)
        evaluators.extend([ev_sac, ev_ddpg])
        # Per policy, one program for the four SAC rows: deterministic and sampled, each unrefined and
        # refined (the sampled rows share their policy keys, so refined and unrefined see the same noise).
        # One policy for the three targets runs them in one call; per-target policies one call each.
        groups = [tuple(E.TARGETS)] if not per_target else [(t,) for t in E.TARGETS]
        per = {name: {} for name in METHODS + SAMPLED}
        for group in groups:
            allkeys = np.concatenate([keys_by_target[t] for t in group])
            lanes = E.concat_lanes(*(E.make_lanes(allkeys, stochastic=sto, refine_on=on, lambda_mpc=lam if on else 0.0)
                                     for sto in (False, True) for on in (False, True)))
            r_sac = ev_sac.run(params("sac", group[0]), lanes)
            r_ddpg = ev_ddpg.run(params("ddpg", group[0]), E.make_lanes(allkeys))
            m = len(allkeys)
            split = {"SAC": (r_sac, 0), "Ours": (r_sac, m), "SAC sampled": (r_sac, 2 * m),
                     "Ours sampled": (r_sac, 3 * m), "DDPG": (r_ddpg, 0)}
            for name, (r, off) in split.items():
                for j, t in enumerate(group):
                    sl = slice(off + j * n_ep, off + (j + 1) * n_ep)
                    per[name][t] = {k: np.asarray(v)[sl] for k, v in r.items()}
        return per

    run_key = {"mode": preset.name, "episodes_per_target": n_ep, "seed": args.seed, "lambda_mpc": lam,
               "policy_per_target": per_target, "policies": prov, "nmpc_config": ncfg.__dict__,
               "env": {"kw": dict(preset.env_kw), "targets": E.TARGETS}}
    result = None if args.skip_generalisation else _interrupted_main_table(out / "results.json", run_key)
    if result is not None:
        # Resume: the main table of an interrupted run with the same policies and settings is kept, so a
        # command cut off during the generalisation row does not pay for the main table again.
        print(f"main table reused from {out / 'results.json'} (an interrupted run with the same settings)")
        result["main_table_run"] = {k: result[k] for k in ("hardware", "compile_plus_first_block_s", "rollout_s",
                                                           "wall_clock_s", "command")}
    else:
        per = evaluate(env, keys)
        result = {
            "experiment": EXPERIMENT, "deterministic_policies": True, "targets": E.TARGETS, **run_key,
            "table": {t: {name: E.summarize(per[name][t]) for name in METHODS} for t in E.TARGETS},
            "aggregate": _aggregate(per), "generalisation": None,
            "table_sampled": {t: {name: E.summarize(per[name][t]) for name in SAMPLED} for t in E.TARGETS},
            "aggregate_sampled": _aggregate_sampled(per),
            "per_episode": {name: {t: {k: v.tolist() for k, v in per[name][t].items() if k not in E.TRAJECTORY_KEYS}
                                   for t in E.TARGETS} for name in METHODS + SAMPLED},
            "published": PUBLISHED,
        }
    result.update(hardware=E.hardware(), command=sys.argv)

    def write(status: str):
        result.update(status=status, compile_plus_first_block_s=[e.compile_s for e in evaluators],
                      rollout_s=[e.run_s for e in evaluators], wall_clock_s=time.perf_counter() - t_start)
        E.write_json(out / "results.json", result)
        (out / "results.md").write_text(_markdown(result))

    # The main table is written before the generalisation row, so an interrupted run keeps it.
    write("complete" if args.skip_generalisation else MAIN_ONLY)
    _figure(out / "comparison.png", result["table"])
    if not args.skip_generalisation:
        bank, configs = E.held_out_bank(preset)
        env_bank = E.experiment_env(preset, bank)
        keys_bank = {t: E.keys_for_target(env_bank, t, n_ep, args.seed + 7) for t in E.TARGETS}
        per_bank = evaluate(env_bank, keys_bank)
        result["generalisation"] = {
            "arches": [c.__dict__ for c in configs], "seed": E.HELD_OUT_SEED,
            "per_target": {t: {name: E.summarize(per_bank[name][t]) for name in METHODS} for t in E.TARGETS},
            **_aggregate(per_bank)}
        write("complete")
    print(f"results in {out}")
    return result


def _interrupted_main_table(path, run_key: dict) -> dict | None:
    """The results of an earlier run at `path` cut off during its generalisation row, if its settings
    (policies, NMPC, env, episodes, seed, lambda) equal `run_key`; else None."""
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text())
    except ValueError:
        return None
    if old.get("status") != MAIN_ONLY:
        return None
    same = all(json.dumps(E.to_jsonable(v), sort_keys=True) == json.dumps(old.get(k), sort_keys=True)
               for k, v in run_key.items())
    return old if same else None


def _pooled(per: dict, names) -> tuple[dict, dict]:
    """Per method over all targets: ({name: success rate}, {name: steps of the successful episodes})."""
    success, steps = {}, {}
    for name in names:
        s = np.concatenate([per[name][t]["success"] for t in E.TARGETS])
        success[name] = M.success_rate(s)
        steps[name] = M.steps_of_successes(np.concatenate([per[name][t]["steps"] for t in E.TARGETS]), s)
    return success, steps


def _aggregate(per: dict) -> dict:
    """Success over all targets, step reduction of ours and Welch tests (steps of successes, pooled)."""
    success, steps = _pooled(per, METHODS)
    out = {"success": success, "steps_success": {name: M.mean_std(steps[name]) for name in METHODS},
           "step_reduction_vs": {}, "welch_steps_vs": {}, "welch_steps_vs_per_target": {}}
    for base in ("SAC", "DDPG"):
        out["step_reduction_vs"][base] = M.relative_reduction(out["steps_success"]["Ours"]["mean"],
                                                              out["steps_success"][base]["mean"])
        out["welch_steps_vs"][base] = M.welch_t_test(steps["Ours"], steps[base])
        out["welch_steps_vs_per_target"][base] = {
            t: M.welch_t_test(M.steps_of_successes(per["Ours"][t]["steps"], per["Ours"][t]["success"]),
                              M.steps_of_successes(per[base][t]["steps"], per[base][t]["success"]))
            for t in E.TARGETS}
    return out


def _aggregate_sampled(per: dict) -> dict:
    """Success of the sampled SAC policy, unrefined and refined, and the refined one's step reduction."""
    s, steps = _pooled(per, SAMPLED)
    ms = {name: M.mean_std(steps[name]) for name in SAMPLED}
    return {"success": s, "steps_success": ms,
            "step_reduction": M.relative_reduction(ms["Ours sampled"]["mean"], ms["SAC sampled"]["mean"]),
            "welch_steps": M.welch_t_test(steps["Ours sampled"], steps["SAC sampled"])}


def _figure(path, table):
    from endojax import figures  # noqa: F401  (Agg backend)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    x = np.arange(len(E.TARGETS))
    for k, name in enumerate(METHODS):
        sr = [table[t][name]["success"]["rate"] for t in E.TARGETS]
        st = [table[t][name]["steps_success"]["mean"] for t in E.TARGETS]
        sd = [table[t][name]["steps_success"]["std"] for t in E.TARGETS]
        pr = [table[t][name]["path_ratio"]["mean"] for t in E.TARGETS]
        axes[0].bar(x + 0.27 * (k - 1), sr, 0.27, label=name)
        axes[1].bar(x + 0.27 * (k - 1), np.nan_to_num(st), 0.27, yerr=np.nan_to_num(sd), label=name)
        axes[2].bar(x + 0.27 * (k - 1), pr, 0.27, label=name)
    for ax, title in zip(axes, ("success rate", "steps (successes)", "path ratio")):
        ax.set_xticks(x, [t.upper() for t in E.TARGETS])
        ax.set_title(title)
    axes[0].set_ylim(0.0, 1.05)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _row(table, metric, fmt, methods=METHODS):
    return [fmt(table[t][name][metric], t, name) for t in E.TARGETS for name in methods]


def _markdown(r: dict) -> str:
    hw, n = r["hardware"], r["episodes_per_target"]

    def header(methods):
        return ["| metric | " + " | ".join(f"{t.upper()} {m}" for t in E.TARGETS for m in methods) + " |",
                "|---|" + "---|" * (len(E.TARGETS) * len(methods))]

    def table_lines(table, methods=METHODS):
        def row(label, metric, fmt):
            return f"| {label} | " + " | ".join(_row(table, metric, lambda s, t, m: fmt(s), methods)) + " |"

        return header(methods) + [
            row("success", "success", lambda s: f"{100 * s['rate']:.0f}% ({s['k']}/{s['n']})"),
            row("steps", "steps_success", lambda s: E.fmt_ms(s, 2)),
            row("path ratio", "path_ratio", lambda s: E.fmt_ms(s, 3)),
            row("reward", "return", lambda s: E.fmt_ms(s, 3)),
            row("tip near wall (episodes)", "boundary_violation_rate", lambda s: f"{100 * s:.0f}%"),
            row("sim. failures", "failure_rate", lambda s: f"{100 * s:.0f}%"),
            row("wall force mean (uN)", "wall_force_mean_un", lambda s: f"{s['mean']:.0f}"),
        ]

    def agg_lines(a):
        lines = ["| method | success (all targets) | steps (successes) |", "|---|---|---|"]
        for m in METHODS:
            s = a["success"][m]
            lines.append(f"| {m} | {100 * s['rate']:.1f}% ({s['k']}/{s['n']}) | {E.fmt_ms(a['steps_success'][m], 2)} |")
        lines.append("")
        for base in ("SAC", "DDPG"):
            w = a["welch_steps_vs"][base]
            red = a["step_reduction_vs"][base]
            lines.append(f"- ours vs {base}: " + (f"{100 * red:.1f}% fewer steps " if np.isfinite(red) else "no steps to compare ")
                         + f"(Welch t = {w['t']:.2f}, df = {w['df']:.1f}, p = {w['p']:.3g}; n = {w['n_a']} vs {w['n_b']})")
        return lines

    lines = [f"# Comparison across targets ({r['mode']})", "",
             f"Default arch, {n} episodes per target and method from identical reset keys (seed {r['seed']}), "
             f"deterministic policies; ours = SAC + NMPC at lambda = {r['lambda_mpc']}. Hardware: {hw['device']} "
             f"({hw['cpu']}, {hw['cpu_count']} cores), jax {hw['jax']}; wall clock {r['wall_clock_s']:.0f} s. "
             f"Policies ({'one per target' if r.get('policy_per_target') else 'one for the three targets'}): "
             f"SAC `{r['policies']['sac']['source']}`, DDPG `{r['policies']['ddpg']['source']}`.", ""]
    if r.get("main_table_run"):
        m = r["main_table_run"]
        lines += [f"The main table comes from an earlier run cut off during its generalisation row "
                  f"({m['hardware']['device']}, wall clock {m['wall_clock_s']:.0f} s); this run added the generalisation row.", ""]
    if r["status"] != "complete":
        lines += [f"**Status: {r['status']}.**", ""]
    lines += table_lines(r["table"]) + ["", "Aggregated:", ""] + agg_lines(r["aggregate"])
    ts, a_s = r["table_sampled"], r["aggregate_sampled"]
    lines += ["", "Sampled SAC policy (tanh(mean + std * eps)), the same episodes, unrefined and refined "
                  "(the paper's identical-start episodes vary, which a deterministic policy would not):", ""]
    lines += table_lines(ts, SAMPLED) + [""]
    w = a_s["welch_steps"]
    lines.append("Aggregated, sampled: " + ", ".join(
        f"{m} {100 * a_s['success'][m]['rate']:.1f}% ({a_s['success'][m]['k']}/{a_s['success'][m]['n']})" for m in SAMPLED)
        + "; refined vs unrefined: " + (f"{100 * a_s['step_reduction']:.1f}% fewer steps" if np.isfinite(a_s["step_reduction"])
                                         else "no steps to compare")
        + f" (Welch p = {w['p']:.3g}; n = {w['n_a']} vs {w['n_b']}).")
    if r["generalisation"] is not None:
        g = r["generalisation"]
        lines += ["", f"## Generalisation: {len(g['arches'])} held-out generated arches (seed {g['seed']})", ""]
        lines += table_lines(g["per_target"]) + [""] + agg_lines(g)
    p = r["published"]
    lines += ["", "## Published (the method's paper, per-anatomy table, 50 episodes each)", "", *header(METHODS),
              "| success | " + " | ".join(f"{100 * p[t][m]['success'][0] / p[t][m]['success'][1]:.0f}% "
                                          f"({p[t][m]['success'][0]}/{p[t][m]['success'][1]})"
                                          for t in E.TARGETS for m in METHODS) + " |"]
    for key, label, d in (("steps", "steps", 2), ("path_ratio", "path ratio", 3), ("reward", "reward", 3)):
        lines.append(f"| {label} | " + " | ".join(f"{p[t][m][key][0]:.{d}f} +- {p[t][m][key][1]:.{d}f}"
                                                  for t in E.TARGETS for m in METHODS) + " |")
    a = r["aggregate"]
    ours = a["success"]["Ours"]["rate"]
    red = a["step_reduction_vs"]["SAC"]
    lines += ["", f"Published headline: ours above 96% success aggregated, 29.3% fewer steps than the RL baselines, "
                  f"Welch p < 0.003. Here: {100 * ours:.1f}% success ("
                  + ("meets" if ours > 0.96 else "misses") + " > 96%), "
                  + (f"{100 * red:.1f}% fewer steps than SAC" if np.isfinite(red) else "no step comparison (too few successes)")
                  + "."]
    if r["mode"] == "quick":
        lines += ["", f"**Quick mode**: tiny policies, {r['env']['kw']['max_steps']}-step episodes, reduced NMPC: "
                      "a pipeline test, not a result."]
    lines += ["", "![comparison](comparison.png)"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
