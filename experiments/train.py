"""Train a recurrent SAC (or DDPG) navigation policy from a named preset.

    python experiments/train.py                                  # default preset (CPU)
    python experiments/train.py --preset cpu-toy --run-dir runs/toy
    python experiments/train.py --run-dir runs/toy --resume      # continue after an interruption
    python experiments/train.py --preset cpu-toy --set algorithm='ddpg' --set recurrent=False
    python experiments/train.py --preset cpu-toy --seeds 0,1,2   # three seeds in one vmapped program

Writes into the run directory: config.json, metrics.jsonl, tensorboard/, checkpoints/
and summary.json (the trained policy's deterministic evaluation against a uniform
random policy on the same evaluation seeds: success rate, path ratio, return, length).
With --seeds, each seed gets that run folder as <run-dir>/seed_<s>/, and <run-dir>/summary.json
the mean and std over the seeds (endojax.agents.seeds).
A preset is an environment factory plus a TrainConfig; adding one is one entry in PRESETS.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:  # (brax imports MJX: endojax.sim imports it first, quietly)
    from brax.envs.base import Env

from endojax.agents.train import TrainConfig, train, train_preset
from endojax.env.navigation import MILD_RANDOMISATION
from endojax.env.toy import PointNavigation, PointNavigationConfig
from endojax.overrides import field_names, parse_override


@dataclasses.dataclass(frozen=True)
class RunPreset:
    """An environment factory and the training configuration to run on it.

    `make_env(**overrides)` builds the environment; keyword overrides (e.g. `n_body=6`,
    `max_steps=100`, from `--env-set`) replace the preset's own environment settings.
    """

    make_env: Callable[..., Env]
    config: TrainConfig
    env_name: str
    description: str


# The guidewire presets' domain randomisation (wire stiffness x0.8-1.2, wall friction 0.05-0.15, 5%
# actuator noise), as in the experiments, so that evaluation episodes differ (see MILD_RANDOMISATION).
RANDOMISATION = dict(MILD_RANDOMISATION)

PRESETS: dict[str, RunPreset] = {
    "cpu-toy": RunPreset(
        make_env=lambda **kw: PointNavigation(PointNavigationConfig(**kw)),
        config=train_preset("cpu-toy"),
        env_name="PointNavigation",
        description="2D unicycle toy task, small networks; about a minute on 2 CPU cores",
    ),
    "gpu-toy": RunPreset(
        make_env=lambda **kw: PointNavigation(PointNavigationConfig(**kw)),
        config=train_preset("gpu", episode_length=50, replay_capacity_episodes=100_000,
                            total_env_steps=5_000_000),
        env_name="PointNavigation",
        description="toy task at GPU scale (4096 envs, paper-sized networks): trainer throughput",
    ),
    # One update per env step: the physics, not the updates, is the CPU's cost here (the same wall clock as
    # 1/4), and at 1/4 the final success was a coin toss over seeds (0/8 for 3 of 4 runs; 1/8 and 7/8 at 1.0:
    # benchmarks/raw/train_cpu_preset_seeds_lr_cpu_2026-12-13.txt).
    # The grid SDF (0.5 mm): on the CPU the analytic one is most of the step; 2.7x faster training here
    # (109-111 s against 293 s, 3 seeds: 7/8, 8/8, 8/8; docs/training.md).
    "cpu": RunPreset(
        make_env=lambda **kw: _arch_env(**{"targets": ("lsa",), "max_steps": 60, "n_body": 6, "n_tip": 4,
                                           "sdf": "grid", **RANDOMISATION, **kw}),
        config=train_preset("cpu-toy", num_envs=8, unroll_length=8, episode_length=60,
                            replay_capacity_episodes=200, learning_starts_env_steps=512,
                            random_actions_env_steps=512, total_env_steps=4_096, unrolls_per_chunk=8,
                            eval_every_chunks=4, eval_episodes=8, checkpoint_every_chunks=4,
                            update_to_data=1.0),
        env_name="NavigationEnv(default arch, LSA, 10-segment wire, grid SDF)",
        description="guidewire to the left subclavian on the default arch; a few minutes on 2 CPU cores",
    ),
    # Measured on an H200 before the randomisation below: 100% deterministic success from 1.2M env
    # steps (197 s wall clock, compile included) on (benchmarks/train_gpu-arch-10seg-lccafix_*).
    # The 10-segment wire: the 20-segment default costs 2.7x per env step (benchmarks/env_nvidia-h200*).
    # No replay in the checkpoints (4M transitions): resuming this preset is approximate.
    "gpu-arch": RunPreset(
        make_env=lambda **kw: _arch_env(**{"targets": ("lcca",), "max_steps": 200, "n_body": 6, "n_tip": 4,
                                           **RANDOMISATION, **kw}),
        config=train_preset("gpu", num_envs=2048, episode_length=200, replay_capacity_episodes=20_000,
                            total_env_steps=3_000_000, eval_episodes=50, eval_every_chunks=3,
                            checkpoint_replay=False),
        env_name="NavigationEnv(default arch, LCCA, 10-segment wire)",
        description="fixed arch, left common carotid, 2048 envs on one GPU; about 8 minutes",
    ),
    "gpu-random-arch": RunPreset(
        # 260 mm: the bank's longest target path is 231 mm, past the 250 mm default wire's reach (the env refuses it)
        make_env=lambda **kw: _bank_env(**{"targets": ("bct", "lcca", "lsa"), "max_steps": 200, "length_mm": 260.0,
                                           **kw}),
        config=train_preset("gpu", episode_length=200, replay_capacity_episodes=20_000,
                            total_env_steps=50_000_000, eval_episodes=50),
        env_name="NavigationEnv(bank of 64 generated arches, BCT/LCCA/LSA)",
        description="a new generated arch and target per episode, 4096 envs on one GPU",
    ),
}
DEFAULT_PRESET = "cpu"


def _arch_env(**kw) -> Env:
    from endojax.anatomy.arch import default_arch
    from endojax.env.navigation import make_env

    return make_env(default_arch(), **kw)


def _bank_env(**kw) -> Env:
    from endojax.anatomy.arch import make_bank, random_configs
    from endojax.env.navigation import make_env

    return make_env(make_bank(random_configs(64, seed=0)), **kw)


def parse_env_override(text: str) -> tuple[str, object]:
    """`--env-set KEY=VALUE` -> (key, Python literal or string); KEY a NavigationConfig or GuidewireConfig
    field, or make_env's `observation`."""
    from endojax.env.navigation import parse_env_overrides

    try:
        return next(iter(parse_env_overrides([text], extra={"observation"}).items()))
    except ValueError as e:
        raise SystemExit(str(e)) from None


def _parse_override(text: str, config: TrainConfig) -> tuple[str, object]:
    try:
        key, value = parse_override(text, field_names(TrainConfig), what="TrainConfig")
    except ValueError as e:
        raise SystemExit(str(e)) from None
    if isinstance(getattr(config, key), float) and isinstance(value, int):
        value = float(value)
    return key, value


def main(argv=None):
    # A job of several processes (srun, mpirun, JAX_COORDINATOR_ADDRESS=...) joins up first,
    # before anything touches a device; a plain single process is left alone.
    from endojax.agents.distributed import initialize_distributed

    initialize_distributed()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                    help=f"named run preset (default {DEFAULT_PRESET})")
    ap.add_argument("--list-presets", action="store_true", help="print the presets and exit")
    ap.add_argument("--run-dir", default=None, help="run folder (default runs/<preset>-<time>)")
    ap.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --run-dir")
    ap.add_argument("--total-env-steps", type=int, default=None,
                    help="stop after this many environment steps (summed over parallel envs)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--seeds", default=None, metavar="S1,S2,...",
                    help="train these seeds together, vmapped in one program (one folder per seed)")
    ap.add_argument("--no-checkpoint-replay", action="store_true",
                    help="leave the replay buffer out of checkpoints (smaller; resume is then approximate)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a TrainConfig field (Python literal), repeatable")
    ap.add_argument("--env-set", action="append", default=[], metavar="KEY=VALUE",
                    help="override an environment setting of the preset (NavigationConfig or "
                         "GuidewireConfig field, e.g. n_body=6), repeatable")
    ap.add_argument("--export", default=None, metavar="DIR", help="also export the final policy to DIR")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--compile-cache", default=os.environ.get("ENDOJAX_JAX_CACHE", ".jax_cache"),
                    metavar="DIR", help="JAX persistent compilation cache (a rerun skips most of the MJX "
                    "compile); '' turns it off (default $ENDOJAX_JAX_CACHE or .jax_cache)")
    args = ap.parse_args(argv)
    from endojax.evaluation import enable_compilation_cache

    enable_compilation_cache(args.compile_cache or None)

    if args.list_presets:
        for name, p in PRESETS.items():
            print(f"{name:10s} {p.description}")
        return None
    preset = PRESETS[args.preset]
    config = preset.config
    changes = dict(_parse_override(s, config) for s in args.set)
    if args.seed is not None:
        changes["seed"] = args.seed
    if args.no_checkpoint_replay:
        changes["checkpoint_replay"] = False
    config = config.replace(**changes)
    run_dir = Path(args.run_dir or f"runs/{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    if args.resume and args.run_dir is None:
        raise SystemExit("--resume needs --run-dir")
    if args.seeds and args.seed is not None:
        raise SystemExit("--seed and --seeds: give one (--seeds sets each member's seed)")
    env_kw = dict(parse_env_override(s) for s in args.env_set)
    env = preset.make_env(**env_kw)
    if args.seeds:
        return _train_seeds(args, env, config, run_dir, preset)
    result = train(env, config, run_dir, resume=args.resume,
                   total_env_steps=args.total_env_steps, progress=not args.no_progress,
                   env_name=preset.env_name)
    s = result.summary
    print(f"run dir: {run_dir}")
    print(f"{s['env_steps']} env steps, {s['grad_steps']} gradient steps, {s['wall_clock_s']:.1f} s "
          f"on {s['hardware']['device']}")
    for k, v in s["comparison"].items():
        print(f"  {k:16s} trained {v['trained']:8.3f}   random {v['random']:8.3f}"
              f"   {'better' if v['trained_better'] else 'NOT better'}")
    if "best" in s:
        print(best_line(s["best"]))
    if args.export:
        from endojax.agents.policy import export_policy

        print(f"policy exported to {export_policy(run_dir, args.export)}")
    return result


def best_line(best: dict) -> str:
    """One line on the summary's kept best policy (TrainConfig.keep_best)."""
    sel = best["selected_by"]
    line = (f"best policy: {best['policy_dir']} (evaluation at {sel['env_steps']} env steps: success "
            f"{sel.get('success_rate', float('nan')):.2f}")
    if best["is_final"]:
        return line + "; the final policy)"
    return line + (f"); on held-out episodes (seed {best['heldout_seed']}): success "
                   f"{best['heldout'].get('success_rate', float('nan')):.2f}, the final policy "
                   f"{best['final_heldout'].get('success_rate', float('nan')):.2f}")


def _train_seeds(args, env, config, run_dir, preset):
    from endojax.agents.seeds import seed_folder, train_seeds

    try:
        seeds = [int(x) for x in args.seeds.split(",")]
    except ValueError:
        raise SystemExit(f"--seeds expects comma-separated integers, got {args.seeds!r}") from None
    result = train_seeds(env, config, seeds, run_dir, resume=args.resume, total_env_steps=args.total_env_steps,
                         progress=not args.no_progress, env_name=preset.env_name)
    s = result.summary
    print(f"run dir: {run_dir} (one folder per seed: seed_<s>/)")
    print(f"{s['env_steps_per_seed']} env steps per seed, {len(seeds)} seeds, {s['wall_clock_s']:.1f} s "
          f"on {s['hardware']['device']}")
    for k, v in s["trained"].items():
        print(f"  {k:16s} trained {v['mean']:8.3f} +- {v['std']:.3f} over the seeds   "
              f"random {s['random'].get(k, float('nan')):8.3f}")
    if args.export:
        from endojax.agents.policy import export_policy

        for seed in seeds:
            print(f"seed {seed}: policy exported to "
                  f"{export_policy(seed_folder(run_dir, seed), Path(args.export) / f'seed_{seed}')}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
