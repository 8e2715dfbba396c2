"""Benchmark a training preset: learning curve against wall clock and env steps, and the
throughput of the whole training loop against the environment alone.

    python experiments/bench_train.py --preset cpu-toy --out benchmarks/
    python experiments/bench_train.py --preset gpu-toy --max-wall-s 600 --out benchmarks/

    python experiments/bench_train.py --preset gpu-toy --seed-scaling 1,2,4 --out benchmarks/

Writes `train_<preset>_<device>.json`, `.md` and `.png` (the learning curve) into --out. The JSON has `device`, `task`,
`wall_clock_s` (compilation included), `env_steps`, `success_rate` (final deterministic
evaluation), `eval_episodes`, `curve` (one point per evaluation), `train_env_steps_per_s`
(steady state, per chunk, median), `env_only_env_steps_per_s` (the same number of
environments stepped with random actions under jit, no agent), and `compile_s`.

`--seed-scaling 1,2,4` measures instead what a population of S seeds in one vmapped program
(`endojax.agents.seeds`) costs: per S, the compile and the steady-state chunk time, and the env
steps per second summed over the seeds (`train_seeds_<preset>_<device>.json`, `.md`).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from endojax.agents.train import hardware_description, train


def _presets_module():
    """experiments/train.py as a module (the scripts are not a package), loaded once."""
    if "endojax_train_cli" not in sys.modules:
        spec = importlib.util.spec_from_file_location("endojax_train_cli", Path(__file__).with_name("train.py"))
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # (dataclasses look their module up there)
        spec.loader.exec_module(mod)
    return sys.modules["endojax_train_cli"]


def _presets():
    mod = _presets_module()
    return mod.PRESETS, mod.DEFAULT_PRESET


def env_only_throughput(env, num_envs: int, steps: int = 64, repeats: int = 3) -> dict:
    """Environment steps per second of jit(scan(vmap(step))) with random actions."""
    v_step = jax.vmap(env.step)

    @jax.jit
    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return v_step(s, a), None

        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    t0 = time.perf_counter()
    state = jax.block_until_ready(rollout(state, jax.random.PRNGKey(1)))
    compile_and_first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(rollout(state, jax.random.PRNGKey(2 + r)))
        times.append(time.perf_counter() - t0)
    best = min(times)
    return {"env_only_env_steps_per_s": num_envs * steps / best, "env_only_compile_s": compile_and_first - best}


def seed_scaling(env, config, sizes, chunks: int = 3) -> list[dict]:
    """Per population size S: compile + first chunk, median steady chunk time, summed env steps/s."""
    from endojax.agents.seeds import make_seed_train

    rows, trainer = [], None
    for S in sizes:
        st = make_seed_train(env, config, range(S), trainer=trainer)
        trainer = st.trainer
        t0 = time.perf_counter()
        state = jax.block_until_ready(st.init())
        init_s = time.perf_counter() - t0
        times = []
        for _ in range(chunks + 1):
            t0 = time.perf_counter()
            state, m = st.chunk(state)
            jax.block_until_ready(m)
            times.append(time.perf_counter() - t0)
        chunk_s = float(np.median(times[1:]))
        rows.append({"seeds": S, "init_s": init_s, "compile_and_first_chunk_s": times[0], "chunk_s": chunk_s,
                     "updates_started": bool(np.all(np.asarray(m["updated_unrolls"]) > 0)),
                     "env_steps_per_s_all_seeds": S * config.env_steps_per_chunk / chunk_s})
        print(f"{S} seeds: chunk {chunk_s:.3f} s, {rows[-1]['env_steps_per_s_all_seeds']:.0f} env steps/s "
              f"over the seeds (compile + first chunk {times[0]:.1f} s)", flush=True)
        del state
    return rows


def write_seed_scaling(rows, preset_name, env_name, config, argv, outdir: Path) -> Path:
    hw = hardware_description()
    out = {"device": hw["device"], "hardware": hw, "task": f"{env_name} ({preset_name})",
           "train_config": config.to_dict(), "env_steps_per_chunk_per_seed": config.env_steps_per_chunk,
           "rows": rows}
    stem = outdir / f"train_seeds_{preset_name}_{hw['device'].replace(' ', '_').replace('/', '_')}"
    stem.with_suffix(".json").write_text(json.dumps(out, indent=2))
    base = rows[0]["env_steps_per_s_all_seeds"] / rows[0]["seeds"]  # (throughput of one seed)
    lines = [f"# Seed populations in one program: {out['task']}", "",
             f"Device: {hw['device']} ({hw['platform']}); CPU: {hw['cpu']} x{hw['cpu_count']}; jax {hw['jax']}. "
             f"{config.num_envs} envs and {config.env_steps_per_chunk} env steps per chunk per seed; "
             "steady chunk time = median of the chunks after the first.", "",
             f"Command: `{' '.join(['python experiments/bench_train.py'] + list(argv))}`", "",
             "| seeds | compile + first chunk (s) | chunk (s) | env steps/s, all seeds | vs one seed alone | updates ran |",
             "|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['seeds']} | {r['compile_and_first_chunk_s']:.1f} | {r['chunk_s']:.3f} | "
                     f"{r['env_steps_per_s_all_seeds']:.0f} | {r['env_steps_per_s_all_seeds'] / base:.2f}x | "
                     f"{'yes' if r['updates_started'] else 'no (before learning_starts)'} |")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {stem}.json, .md")
    return stem


def main(argv=None):
    presets, default = _presets()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default=default, choices=sorted(presets))
    ap.add_argument("--total-env-steps", type=int, default=None)
    ap.add_argument("--max-wall-s", type=float, default=None, help="stop after this much wall clock")
    ap.add_argument("--run-dir", default=None, help="keep the run folder here (default: a temp dir)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a TrainConfig field of the preset, repeatable")
    ap.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an environment setting of the preset, repeatable")
    ap.add_argument("--no-env-only", action="store_true",
                    help="skip the environment-only throughput (one env compile fewer)")
    ap.add_argument("--name", default=None, help="output name (default: the preset's)")
    ap.add_argument("--seed-scaling", default=None, metavar="S1,S2,...",
                    help="measure populations of these seed counts in one vmapped program instead")
    ap.add_argument("--out", default="benchmarks/")
    args = ap.parse_args(argv)

    cli = sys.modules["endojax_train_cli"]
    preset = presets[args.preset]
    config = preset.config.replace(**dict(cli._parse_override(s, preset.config) for s in args.set))
    env_kw = dict(cli.parse_env_override(s) for s in args.env_set)
    env = preset.make_env(**env_kw)
    if args.seed_scaling:
        outdir = Path(args.out)
        outdir.mkdir(parents=True, exist_ok=True)
        sizes = [int(x) for x in args.seed_scaling.split(",")]
        argv_list = list(argv if argv is not None else sys.argv[1:])
        return write_seed_scaling(seed_scaling(env, config, sizes), args.name or args.preset, preset.env_name,
                                  config, argv_list, outdir)
    import tempfile

    run_dir = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="bench_train_"))
    records = []
    t0 = time.perf_counter()
    res = train(env, config, run_dir, total_env_steps=args.total_env_steps, progress=True,
                env_name=preset.env_name, log_fn=records.append, max_wall_clock_s=args.max_wall_s)
    wall = time.perf_counter() - t0
    train_recs = [r for r in records if r["kind"] == "train"]
    evals = [r for r in records if r["kind"] == "eval"]
    steady = [r["env_steps_per_s"] for r in train_recs[1:]] or [train_recs[0]["env_steps_per_s"]]
    first_chunk_s = config.env_steps_per_chunk / train_recs[0]["env_steps_per_s"]
    steady_chunk_s = config.env_steps_per_chunk / float(np.median(steady))
    hw = hardware_description()
    out = {
        "device": hw["device"],
        "hardware": hw,
        "task": f"{preset.env_name} ({args.preset})",
        "preset": args.preset,
        "env_overrides": {k: repr(v) for k, v in env_kw.items()},
        "train_config": config.to_dict(),
        "wall_clock_s": wall,
        "env_steps": int(res.state.env_steps),
        "grad_steps": int(res.state.grad_steps),
        "success_rate": res.summary["trained"].get("success_rate"),
        "eval_episodes": config.eval_episodes,
        "random_policy_success_rate": res.summary["random"].get("success_rate"),
        "train_env_steps_per_s": float(np.median(steady)),
        "overall_env_steps_per_s": int(res.state.env_steps) / wall,
        "compile_s": max(first_chunk_s - steady_chunk_s, 0.0),
        "curve": [{k: r.get(k) for k in ("env_steps", "wall_clock_s", "success_rate", "return_mean",
                                          "path_ratio_mean", "length_mean")} for r in evals],
        "best": res.summary.get("best"),
    }
    if not args.no_env_only:
        out.update(env_only_throughput(env, config.num_envs))
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    tag = hw["device"].replace(" ", "_").replace("/", "_")
    stem = outdir / f"train_{args.name or args.preset}_{tag}"
    stem.with_suffix(".json").write_text(json.dumps(out, indent=2))
    lines = [
        f"# Training benchmark: {out['task']}",
        "",
        f"Device: {hw['device']} ({hw['platform']}); CPU: {hw['cpu']} x{hw['cpu_count']}; jax {hw['jax']}.",
        "",
        f"- {out['env_steps']} environment steps, {out['grad_steps']} gradient updates in "
        f"{wall:.1f} s wall clock (compilation included, about {out['compile_s']:.1f} s).",
        f"- Final deterministic success: {out['success_rate']:.2f} over {out['eval_episodes']} episodes "
        f"(uniform random policy: {out['random_policy_success_rate']:.2f}).",
        *([f"- Kept {_presets_module().best_line(out['best'])}."] if out["best"] else []),
        f"- Training loop: {out['train_env_steps_per_s']:.0f} env steps/s steady state"
        + (f"; environment alone ({config.num_envs} envs, random actions): "
           f"{out['env_only_env_steps_per_s']:.0f} env steps/s." if "env_only_env_steps_per_s" in out else "."),
        f"- Command: `{' '.join(['python experiments/bench_train.py'] + list(argv if argv is not None else sys.argv[1:]))}`",
        "",
        "| env steps | wall clock (s) | success | return | path ratio | length |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for p in out["curve"]:
        lines.append(f"| {p['env_steps']} | {p['wall_clock_s']:.1f} | {p['success_rate']:.2f} | "
                     f"{p['return_mean']:.3f} | {p['path_ratio_mean']:.3f} | {p['length_mean']:.1f} |")
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    if out["curve"]:
        from endojax.figures import plt, training_curve_figure

        fig = training_curve_figure(out["curve"], f"{out['task']}, {hw['device']}",
                                    out["random_policy_success_rate"])
        fig.savefig(stem.with_suffix(".png"), dpi=110)
        plt.close(fig)
    print(f"wrote {stem}.json, .md" + (" and .png" if out["curve"] else ""))
    return out


if __name__ == "__main__":
    main()
