"""Trajectory consistency: N stochastic rollouts from one start to one goal, RL vs RL + refinement.

    python experiments/trajectory_consistency.py --quick
    python experiments/trajectory_consistency.py --checkpoint runs/experiments/full/sac --out results/...

All N rollouts (full 20, quick 8) start from the same reset key (identical initial state and
target --target, default lcca); only the policy-sampling keys differ (the env adds no noise), so
the spread is the policy's own variability. Methods: the plain SAC policy with sampling on
("RL"), and the same samples refined by the NMPC at --lambda (default: the preset's, quick 0.1, full 0.7;
"RL + NMPC"). Both methods use the same policy keys.

Metrics, in mm (endojax.metrics.trajectory_consistency, 3D tip positions, world axes: x left,
y cranial, z posterior; the C-arm images the x-y plane): rollouts aligned by **arc length**
(K = 100 samples; --align time for normalised time), per-axis RMS spread about the mean
trajectory (sigma_x, sigma_y, sigma_z) and lateral widths across the mean trajectory's PCA
navigation axis (sigma_w_xy, sigma_w_xz, sigma_w_3d); also the paper-style spread of the pooled
visitation cloud (visit_*); the reduction of each in percent. Figures: trajectories_3d.png
(superimposed rollouts, mean, start = green circle, mean end = red square) and density_xy.png /
density_xz.png (visitation density of the pooled tip positions, mean trajectory overlaid).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from endojax import evaluation as E
from endojax import metrics as M

EXPERIMENT = "trajectory_consistency"
# Table "Comparison of trajectory consistency metrics" of the method's paper (mm).
PUBLISHED = {
    "Baseline RL": {"sigma_x": 16.86, "sigma_y": 11.77, "sigma_z": 82.50, "sigma_w_xy": 6.50, "sigma_w_xz": 13.98,
                    "sigma_w_3d": 17.59},
    "Ours": {"sigma_x": 14.67, "sigma_y": 11.02, "sigma_z": 78.87, "sigma_w_xy": 5.76, "sigma_w_xz": 13.11,
             "sigma_w_3d": 17.11},
}
KEYS = ("sigma_x", "sigma_y", "sigma_z", "sigma_w_xy", "sigma_w_xz", "sigma_w_3d")
METHODS = ("RL", "RL + NMPC")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    E.add_common_args(ap)
    ap.add_argument("--target", default="lcca", choices=E.TARGETS)
    ap.add_argument("--lambda", dest="lam", type=float, default=None, help="refinement weight (default: preset)")
    ap.add_argument("--rollouts", type=int, default=None, help="N (default: preset, 20 in full mode)")
    ap.add_argument("--align", default="arclength", choices=("arclength", "time"))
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
    if not pol.spec.gaussian:
        raise SystemExit("trajectory_consistency needs a stochastic (SAC) policy")
    out = E.results_dir(args.out, EXPERIMENT)
    n = args.rollouts or preset.rollouts
    lam = preset.lambda_selected if args.lam is None else args.lam
    start = E.keys_for_target(env, args.target, 1, args.seed)
    reset = np.repeat(start, n, axis=0)
    pkeys = np.asarray(jax.random.split(jax.random.PRNGKey(args.seed + 1), n))
    lanes = E.concat_lanes(E.make_lanes(reset, pkeys, stochastic=True, refine_on=False),
                           E.make_lanes(reset, pkeys, stochastic=True, refine_on=True, lambda_mpc=lam))
    ncfg = E.experiment_nmpc_config(env, preset, args.nmpc)
    ev = E.make_evaluator(env, pol.spec, ncfg, block=preset.block, record=True)
    res = ev.run(pol.params, lanes)
    methods = {}
    for i, name in enumerate(METHODS):
        idx = slice(i * n, (i + 1) * n)
        tips, lens = res["tip_mm"][idx], res["traj_len"][idx]
        cons = M.trajectory_consistency(tips, lens, align=args.align)
        aligned = M.align_trajectories(tips, lens, 100, args.align)
        methods[name] = {"consistency": cons, "episodes": E.summarize(res, idx),
                         "mean_trajectory_mm": aligned.mean(axis=0), "_tips": tips, "_lens": lens}
    reduction = {}
    for k in KEYS + tuple(f"visit_{k[6:]}" if k.startswith("sigma_w") else f"visit_{k}" for k in KEYS):
        base, ours = methods["RL"]["consistency"][k], methods["RL + NMPC"]["consistency"][k]
        reduction[k] = M.relative_reduction(ours, base)
    _figures(out, methods, env)
    result = {
        "experiment": EXPERIMENT, "mode": preset.name, "target": args.target, "rollouts": n, "lambda_mpc": lam,
        "align": args.align, "seed": args.seed,
        "start_tip_mm": res["tip_mm"][0, 0].tolist(),
        "methods": {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in methods.items()},
        "reduction": reduction,
        "trajectories": {name: {"tip_mm": methods[name]["_tips"].tolist(), "traj_len": methods[name]["_lens"].tolist()}
                         for name in METHODS},
        "policy": prov, "nmpc_config": ncfg.__dict__, "env": {"kw": dict(preset.env_kw), "targets": E.TARGETS},
        "hardware": E.hardware(), "compile_plus_first_block_s": ev.compile_s, "rollout_s": ev.run_s,
        "wall_clock_s": time.perf_counter() - t_start, "published": PUBLISHED, "command": sys.argv,
    }
    E.write_json(out / "results.json", result)
    (out / "results.md").write_text(_markdown(result))
    print(f"results in {out}")
    return result


def _figures(out, methods, env):
    from endojax import figures  # noqa: F401  (Agg backend)
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    colours = {"RL": "tab:orange", "RL + NMPC": "tab:blue"}
    # One box for both panels, so that their spreads compare by eye (matplotlib fits each to its own data).
    every = np.concatenate([t[:ln] for m in methods.values() for t, ln in zip(m["_tips"], m["_lens"])])
    box_lo, box_hi = every.min(0) - 2.0, every.max(0) + 2.0
    fig = plt.figure(figsize=(11, 5))
    for j, (name, m) in enumerate(methods.items()):
        ax = fig.add_subplot(1, 2, j + 1, projection="3d")
        for tip, ln in zip(m["_tips"], m["_lens"]):
            ax.plot(tip[:ln, 0], tip[:ln, 2], tip[:ln, 1], color=colours[name], alpha=0.35, lw=0.8)
        mean = m["mean_trajectory_mm"]
        ax.plot(mean[:, 0], mean[:, 2], mean[:, 1], color="k", lw=2.0, label="mean")
        ax.scatter(*mean[0, [0, 2, 1]], color="g", s=40, marker="o", label="start")
        ax.scatter(*mean[-1, [0, 2, 1]], color="r", s=40, marker="s", label="mean end")
        ax.set_xlim(box_lo[0], box_hi[0])
        ax.set_ylim(box_lo[2], box_hi[2])
        ax.set_zlim(box_lo[1], box_hi[1])
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.set_zlabel("y (mm)")
        ax.set_title(f"{name}: {len(m['_lens'])} stochastic rollouts")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "trajectories_3d.png", dpi=120)
    plt.close(fig)

    pooled = {name: np.concatenate([t[:ln] for t, ln in zip(m["_tips"], m["_lens"])]) for name, m in methods.items()}
    allp = np.concatenate(list(pooled.values()))
    for plane, (a, b) in M.PLANES.items():
        lo, hi = allp[:, [a, b]].min(0) - 2.0, allp[:, [a, b]].max(0) + 2.0
        bins = [np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60)]
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
        for ax, (name, p) in zip(axes, pooled.items()):
            h, xe, ye = np.histogram2d(p[:, a], p[:, b], bins=bins, density=True)
            # Log colour scale: the start, where every rollout begins, would otherwise hide the rest.
            h = np.ma.masked_less_equal(h, 0.0)
            norm = LogNorm(vmin=h.min(), vmax=h.max()) if h.count() and h.min() < h.max() else None
            im = ax.imshow(h.T, origin="lower", extent=[xe[0], xe[-1], ye[0], ye[-1]], cmap="magma", aspect="equal",
                           norm=norm)
            ax.set_facecolor("black")
            mean = methods[name]["mean_trajectory_mm"]
            ax.plot(mean[:, a], mean[:, b], color="c", lw=1.5)
            ax.set_title(f"{name}: visitation density ({plane})")
            ax.set_xlabel(f"{plane[0]} (mm)")
            ax.set_ylabel(f"{plane[1]} (mm)")
            fig.colorbar(im, ax=ax, fraction=0.046)
        fig.tight_layout()
        fig.savefig(out / f"density_{plane}.png", dpi=120)
        plt.close(fig)


def _markdown(r: dict) -> str:
    hw = r["hardware"]
    lines = [
        f"# Trajectory consistency ({r['mode']})", "",
        f"{r['rollouts']} stochastic rollouts per method from one start (target {r['target'].upper()}, default arch, "
        f"seed {r['seed']}); refinement at lambda = {r['lambda_mpc']}. Rollouts aligned by {r['align']} "
        f"(100 samples). Hardware: {hw['device']} ({hw['cpu']}, {hw['cpu_count']} cores), jax {hw['jax']}; "
        f"wall clock {r['wall_clock_s']:.0f} s. Policy: `{r['policy']['source']}`.", "",
        "Spread about the mean trajectory and lateral widths across its navigation axis (mm):", "",
        "| method | success | sim. failures | " + " | ".join(KEYS) + " |", "|---|---|---|" + "---|" * len(KEYS),
    ]
    for name, m in r["methods"].items():
        s = m["episodes"]["success"]
        fails = int(round(m["episodes"]["failure_rate"] * s["n"]))
        lines.append(f"| {name} | {s['k']}/{s['n']} | {fails}/{s['n']} | "
                     + " | ".join(f"{m['consistency'][k]:.2f}" for k in KEYS) + " |")
    lines.append("| reduction | | | " + " | ".join(f"{100 * r['reduction'][k]:.1f}%" for k in KEYS) + " |")
    lines += ["", "All rollouts count, also those ended early by a simulation failure (their trajectory stops "
                  "where the failure kept the last good state): many failures shrink a method's spread."]
    vk = ("visit_sigma_x", "visit_sigma_y", "visit_sigma_z", "visit_w_xy", "visit_w_xz", "visit_w_3d")
    lines += ["", "Pooled visitation cloud (all rollouts, all steps; per-axis std and PCA minor widths, mm) - the "
                  "construction the published table's sigma_z = 82.5 mm suggests:", "",
              "| method | " + " | ".join(vk) + " |", "|---|" + "---|" * len(vk)]
    for name, m in r["methods"].items():
        lines.append(f"| {name} | " + " | ".join(f"{m['consistency'][k]:.2f}" for k in vk) + " |")
    lines.append("| reduction | " + " | ".join(f"{100 * r['reduction'][k]:.1f}%" for k in vk) + " |")
    p = r["published"]
    lines += ["", "Published (the method's paper, trajectory-consistency table, mm; N = 20):", "",
              "| method | " + " | ".join(KEYS) + " |", "|---|" + "---|" * len(KEYS)]
    for name, vals in p.items():
        lines.append(f"| {name} | " + " | ".join(f"{vals[k]:.2f}" for k in KEYS) + " |")
    lines.append("| reduction | " + " | ".join(
        f"{100 * M.relative_reduction(p['Ours'][k], p['Baseline RL'][k]):.1f}%" for k in KEYS) + " |")
    lines += ["", "(Reductions computed from the published values; the paper's table gives none for sigma_y.)"]
    ours_x = r["reduction"]["sigma_x"]
    lines += ["", f"Published headline: 13.0% lower sigma_x, 11.4% lower sigma_w_xy. Here: "
                  f"{100 * ours_x:.1f}% (sigma_x about the mean), {100 * r['reduction']['sigma_w_xy']:.1f}% "
                  f"(sigma_w_xy), {100 * r['reduction']['visit_sigma_x']:.1f}% (pooled sigma_x) - "
                  + ("a reduction" if np.isfinite(ours_x) and ours_x > 0 else "no reduction") + " on sigma_x.",
              "", "![3D trajectories](trajectories_3d.png)", "", "![density xy](density_xy.png)", "",
              "![density xz](density_xz.png)"]
    if r["mode"] == "quick":
        lines += ["", f"**Quick mode**: tiny policy, {r['env']['kw']['max_steps']}-step episodes, reduced NMPC: "
                      "a pipeline test, not a result."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main(sys.argv[1:])
