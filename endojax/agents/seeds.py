"""Several seeds of one training run as one jitted program (PureJaxRL's vmap over seeds).

`make_seed_train(env, config, seeds)` vmaps `make_train`'s `init`, `chunk` and `evaluate` over a
leading seed axis S of the whole `TrainState` (parameters, optimiser states, replay, environments,
keys): every seed's collection and updates run in the same compiled program, so S seeds cost one
program's kernel launches with S times the work in each. (Why it should pay on a GPU: one seed's updates,
batches of a few hundred sequences, leave much of the card idle. Measured so far only on a 2-core CPU,
where 4 seeds gave 1.13x one seed's throughput: `experiments/bench_train.py --seed-scaling`.)

`train_seeds` is `train` for such a population. Seed `s` is the run `train(env,
config.replace(seed=s), run_dir / f"seed_{s}")` would make: its collection (environments, policy
actions, LSTM carries, replay) is that run's bit for bit until learning starts (tested); the
gradient updates then round differently under vmap (on CPU the parameters differed by up to 6e-4
after one chunk of 128 updates of the toy task, Adam amplifying float32 rounding), so later the
two runs are statistically, not bitwise, the same. Each seed
keeps that standard run folder (`config.json`, `metrics.jsonl`, `tensorboard/`, `checkpoints/`,
`summary.json`), so `export_policy`, `load_policy_params` and a plain `train(..., resume=True)` work
on it unchanged; `run_dir/summary.json` aggregates the final evaluations over the seeds (mean, std
and the per-seed values) and `run_dir/curves.png` draws every seed's evaluation curve and their mean.
All seeds evaluate on the same `config.eval_seed` episodes.

`make_variant_train(env, config, variant, variant_args)` vmaps the same way over members that differ
in their env instead of their seed (e.g. one policy per target: `NavigationEnv.with_target_ids`).

One device only: the data-parallel mesh (`TrainConfig.devices` > 1) and the seed axis are not
combined yet.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env

from endojax.agents import checkpoint as ckpt
from endojax.agents.train import (
    RunLog,
    TrainConfig,
    Trainer,
    TrainState,
    _BEST_KEYS,
    _chunk_record,
    build_summary,
    describe_env,
    export_if_best,
    hardware_description,
    kept_best_score,
    make_train,
    summarize_episodes,
    time_box_allows_next_chunk,
)

# Final-evaluation quantities aggregated over the seeds in run_dir/summary.json.
AGGREGATED = ("success_rate", "path_ratio_mean", "return_mean", "length_mean")


def seed_folder(run_dir: str | Path, seed: int) -> Path:
    """Where seed `seed` of a population run keeps its standard run folder."""
    return Path(run_dir) / f"seed_{seed}"


def stack(states: Sequence) -> TrainState:
    """Pytrees of the same structure -> one with a leading axis of len(states)."""
    return jax.tree.map(lambda *x: jnp.stack(x), *states)


def unstack(state, i: int):
    """Member `i` of a stacked pytree."""
    return jax.tree.map(lambda x: x[i], state)


@dataclasses.dataclass(frozen=True)
class SeedTrainer:
    """`make_seed_train`'s result; every function is jitted and vmapped over the seed axis S.

    init() -> TrainState with leading axis S (seed s from `jax.random.PRNGKey(s)`, as `train`).
    chunk(state) -> (state, metrics (S,) each): one chunk of every seed (donates state).
    evaluate(state, random_policy=False) -> per-episode arrays (S, eval_episodes).
    variant_args: `make_variant_train`'s per-member rows (M, ...) (None for a seed population).
    """

    trainer: Trainer
    seeds: tuple[int, ...]
    init: Callable
    chunk: Callable
    evaluate: Callable
    variant_args: Optional[jax.Array] = None

    @property
    def config(self) -> TrainConfig:
        return self.trainer.config


def _check_seeds(seeds) -> tuple[int, ...]:
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ValueError("make_seed_train: seeds is empty; give at least one seed.")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"make_seed_train: seeds {seeds} repeat a seed (the runs would be identical).")
    return seeds


def make_seed_train(env: Env, config: TrainConfig, seeds: Sequence[int],
                    trainer: Optional[Trainer] = None) -> SeedTrainer:
    """The jitted functions of `make_train(env, config)`, vmapped over `seeds`."""
    seeds = _check_seeds(seeds)
    trainer = trainer or make_train(env, config)
    if trainer.config != config or trainer.env is not env:
        raise ValueError("make_seed_train(trainer=...): the trainer was built for another env or config.")
    if trainer.mesh is not None:
        raise ValueError(
            f"make_seed_train: the trainer spans {trainer.device_count} devices (TrainConfig.devices); "
            "a seed population runs on one device for now. Set devices=1 (--set devices=1)."
        )
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    eval_seed = config.eval_seed

    def evaluate(state, random_policy):
        # (random_policy is traced, as in Trainer.evaluate: one compiled program for both)
        return jax.vmap(lambda p, n: trainer.evaluate(p, n, eval_seed, random_policy))(
            state.agent.params, state.obs_norm)

    jit_evaluate = jax.jit(evaluate)
    return SeedTrainer(
        trainer=trainer,
        seeds=seeds,
        init=jax.jit(lambda: jax.vmap(trainer.init)(keys)),
        chunk=jax.jit(jax.vmap(trainer.chunk), donate_argnums=0),
        evaluate=lambda state, random_policy=False: jit_evaluate(state, jnp.asarray(random_policy)),
    )


def make_variant_train(env: Env, config: TrainConfig, variant: Callable[[Env, jax.Array], Env],
                       variant_args: jax.Array) -> SeedTrainer:
    """`make_train` for M members that differ in their env, vmapped over the member axis as seeds are.

    variant(env, arg) -> the member's env, given that member's row of `variant_args` (M, ...). It is
    called while the program is traced, so it may change only arrays the env's functions read, never
    shapes or structure: e.g. `lambda e, ids: e.with_target_ids(ids)` with `variant_args` (M, 1) trains
    one policy per target of a NavigationEnv in one program (the issue's method x target grid).
    Every member starts from `config.seed`'s key: identical settings, only the env differs.
    Returns a SeedTrainer whose `seeds` are M copies of config.seed (`train_seeds` does not take it: its
    folders are named by seed; `endojax.evaluation.train_targets_with_budget` names them by target).
    """
    args = jnp.asarray(variant_args)
    if args.ndim < 1 or args.shape[0] == 0:
        raise ValueError(f"make_variant_train: variant_args has shape {args.shape}; give one row per member.")
    trainer = make_train(env, config)
    if trainer.mesh is not None:
        raise ValueError("make_variant_train: one device only (TrainConfig.devices=1), as make_seed_train.")
    M = int(args.shape[0])
    keys = jnp.stack([jax.random.PRNGKey(config.seed)] * M)
    eval_seed = config.eval_seed

    def member(a) -> Trainer:
        return make_train(variant(env, a), config)  # (Python only: the closures over the traced arg)

    def evaluate(state, random_policy):
        return jax.vmap(lambda p, n, a: member(a).evaluate(p, n, eval_seed, random_policy))(
            state.agent.params, state.obs_norm, args)

    jit_evaluate = jax.jit(evaluate)
    return SeedTrainer(
        trainer=trainer,
        seeds=(int(config.seed),) * M,
        init=jax.jit(lambda: jax.vmap(lambda k, a: member(a).init(k))(keys, args)),
        chunk=jax.jit(lambda state: jax.vmap(lambda s, a: member(a).chunk(s))(state, args), donate_argnums=0),
        evaluate=lambda state, random_policy=False: jit_evaluate(state, jnp.asarray(random_policy)),
        variant_args=args,
    )


@dataclasses.dataclass
class SeedsResult:
    """state: the stacked TrainState (S, ...); summaries: each seed's `train` summary;
    summary: the aggregate written to run_dir/summary.json."""

    state: TrainState
    seed_trainer: SeedTrainer
    run_dir: Optional[Path]
    summaries: list
    summary: dict


def common_checkpoints(folders: Sequence[Path]) -> list[Path]:
    """Per member folder, its checkpoint at the newest env-step count every member has one of (a save
    interrupted between members leaves some members one checkpoint ahead)."""
    by_steps = [{int(ckpt.read_manifest(p)["env_steps"]): p for p in ckpt.list_checkpoints(f)} for f in folders]
    common = set.intersection(*(set(d) for d in by_steps))
    if not common:
        have = {str(f): sorted(d) for f, d in zip(folders, by_steps)}
        raise ckpt.CheckpointError(
            f"resume: no env-step count has a checkpoint in every member folder (per folder: {have}). "
            "Resume the members one by one with train(), or start a new run directory.")
    return [d[max(common)] for d in by_steps]


def restore_members(state, paths: Sequence[Path], configs: Sequence, env_infos: Sequence[dict]):
    """(stacked state with member i restored from paths[i], the largest saved wall clock [s])."""
    restored, wall = [], 0.0
    for i, (path, c, info) in enumerate(zip(paths, configs, env_infos)):
        one, manifest = ckpt.restore_checkpoint(path, unstack(state, i), config=c, env_info=info)
        restored.append(one)
        wall = max(wall, float(manifest.get("wall_clock_s", 0.0)))
    return stack(restored), wall


def _write_curves(run_dir: Path, seeds, summary: dict) -> None:
    """run_dir/curves.png: every seed's evaluations (from its metrics.jsonl, so resumed runs are whole)."""
    from endojax.figures import plt, seed_curves_figure

    curves = {}
    for s in seeds:
        lines = (seed_folder(run_dir, s) / "metrics.jsonl").read_text().splitlines()
        curves[s] = [r for r in map(json.loads, lines) if r["kind"] == "eval"]
    fig = seed_curves_figure(curves, f"{summary['env']['name']}, {summary['algorithm']}, "
                             f"{len(seeds)} seeds, {summary['hardware']['device']}", summary["random"])
    fig.savefig(run_dir / "curves.png", dpi=110)
    plt.close(fig)


def aggregate(summaries: Sequence[dict], seeds: Sequence[int]) -> dict:
    """Mean, std (population, ddof 0) and per-seed values of the final evaluations."""
    out = {}
    for k in AGGREGATED:
        vals = [s["trained"][k] for s in summaries if k in s["trained"]]
        if len(vals) == len(summaries):
            out[k] = {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "per_seed": vals}
    rand = summaries[0]["random"]  # (the random policy's episodes do not depend on the seed's parameters)
    return {"seeds": list(seeds), "trained": out,
            "random": {k: rand[k] for k in AGGREGATED if k in rand}}


def train_seeds(
    env: Env,
    config: TrainConfig,
    seeds: Sequence[int],
    run_dir: Optional[str | Path] = None,
    *,
    resume: bool = False,
    total_env_steps: Optional[int] = None,
    progress: bool = True,
    env_name: Optional[str] = None,
    log_fn: Optional[Callable[[dict], None]] = None,
    seed_trainer: Optional[SeedTrainer] = None,
    max_wall_clock_s: Optional[float] = None,
) -> SeedsResult:
    """`train` for every seed in `seeds` at once (one vmapped program; see the module docstring).

    `total_env_steps` and `max_wall_clock_s` are per seed (each seed makes that many env steps),
    as in `train`; records carry a `seed` key. `resume=True` continues every seed from the newest
    checkpoint they all have.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    seeds = _check_seeds(seeds)
    if jax.process_count() > 1:
        raise ValueError("train_seeds: single-process only (see train() for jobs of several processes).")
    st = seed_trainer or make_seed_train(env, config, seeds)
    if st.seeds != seeds or st.config != config or st.trainer.env is not env:
        raise ValueError("train_seeds(seed_trainer=...): it was built for other seeds, env or config.")
    configs = [config.replace(seed=s) for s in seeds]
    total = int(total_env_steps if total_env_steps is not None else config.total_env_steps)
    env_info = describe_env(env, env_name)
    wall_offset = 0.0
    if run_dir is not None:
        run_dir = Path(run_dir)
        held = [s for s in seeds if ckpt.latest_checkpoint(seed_folder(run_dir, s)) is not None]
        if held and not resume:
            raise FileExistsError(
                f"{run_dir} already holds checkpoints of seeds {held}; pass resume=True (--resume) to "
                "continue them, or choose a new run directory.")
    state = st.init()
    if resume:
        if run_dir is None:
            raise ValueError("train_seeds(resume=True) needs run_dir.")
        paths = common_checkpoints([seed_folder(run_dir, s) for s in seeds])
        state, wall_offset = restore_members(state, paths, configs, [env_info] * len(seeds))
    logs = [RunLog(None if run_dir is None else seed_folder(run_dir, s), c, env_info,
                   st.trainer.network_config, log_fn) for s, c in zip(seeds, configs)]
    # TrainConfig.keep_best, as `train`: each seed's best evaluated policy in <seed folder>/best_policy/
    # (a resumed run keeps the best of its earlier calls; a fresh one replaces a stale best)
    best_dirs = ([seed_folder(run_dir, s) / "best_policy" for s in seeds]
                 if run_dir is not None and config.keep_best else [])
    best = [kept_best_score(d) if resume else None for d in best_dirs]

    def evaluate(state, random_policy=False) -> list[dict]:
        per_ep = jax.device_get(st.evaluate(state, random_policy))
        return [summarize_episodes(unstack(per_ep, i)) for i in range(len(seeds))]

    def run_eval(state, wall) -> list[dict]:
        recs = [{"kind": "eval", "seed": s, "env_steps": int(state.env_steps[i]), "wall_clock_s": wall, **e}
                for i, (s, e) in enumerate(zip(seeds, evaluate(state)))]
        for i, (log, rec) in enumerate(zip(logs, recs)):
            log(rec)
            if best_dirs:
                best[i] = export_if_best(best_dirs[i], best[i], unstack(state, i), rec, st.trainer,
                                         env_info=env_info)
        return recs

    def save(state, wall):
        if run_dir is None:
            return
        for i, (s, c) in enumerate(zip(seeds, configs)):
            ckpt.save_checkpoint(seed_folder(run_dir, s), unstack(state, i), config=c, env_info=env_info,
                                 include_replay=config.checkpoint_replay, keep=config.keep_checkpoints,
                                 wall_clock_s=wall)

    per_chunk = config.env_steps_per_chunk
    S = len(seeds)
    bar = tqdm(total=total, initial=int(state.env_steps[0]), unit="step", disable=not progress,
               dynamic_ncols=True, desc=f"train x{S} seeds")
    last_eval = None
    try:
        while int(state.env_steps[0]) < total:
            t0 = time.perf_counter()
            state, m = st.chunk(state)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            wall = wall_offset + time.perf_counter() - t_start
            recs = [{"kind": "train", "seed": s, "wall_clock_s": wall,
                     **_chunk_record(unstack(m, i), dt, per_chunk)} for i, s in enumerate(seeds)]
            for log, rec in zip(logs, recs):
                log(rec)
            chunk_index = recs[0]["env_steps"] // per_chunk
            if config.eval_every_chunks > 0 and chunk_index % config.eval_every_chunks == 0:
                last_eval = run_eval(state, wall)
            success = [r.get("success_rate", float("nan")) for r in last_eval] if last_eval else []
            bar.set_postfix(steps_s=f"{S * per_chunk / dt:.0f}",
                            eval=" ".join(f"{x:.2f}" for x in success) or "-", refresh=False)
            bar.update(recs[0]["env_steps"] - bar.n)
            if config.checkpoint_every_chunks > 0 and chunk_index % config.checkpoint_every_chunks == 0:
                save(state, wall)
            if not time_box_allows_next_chunk(wall, dt, max_wall_clock_s):
                break
    finally:
        bar.close()

    wall = wall_offset + time.perf_counter() - t_start
    if last_eval is None or last_eval[0]["env_steps"] != int(state.env_steps[0]):
        last_eval = run_eval(state, wall)
    save(state, wall)
    rand = evaluate(state, random_policy=True)
    summaries = []
    for i, (log, c) in enumerate(zip(logs, configs)):
        summary = build_summary(last_eval[i], rand[i], c, env_info, int(state.env_steps[i]),
                                int(state.grad_steps[i]), wall)
        summary["seed"] = seeds[i]
        if best_dirs and best[i] is not None:
            rec = json.loads((best_dirs[i] / "best.json").read_text())
            summary["best"] = {"policy_dir": str(best_dirs[i]), "is_final": rec["env_steps"] == int(state.env_steps[i]),
                               "selected_by": {k: rec[k] for k in _BEST_KEYS if k in rec}}
        log.close(summary)
        summaries.append(summary)
    summary = {"env": env_info, "algorithm": config.algorithm, "recurrent": config.recurrent,
               "env_steps_per_seed": int(state.env_steps[0]), "wall_clock_s": wall,
               "eval_seed": config.eval_seed, "eval_episodes": config.eval_episodes,
               "hardware": hardware_description(), **aggregate(summaries, seeds)}
    if run_dir is not None:
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        _write_curves(run_dir, seeds, summary)
    return SeedsResult(state=state, seed_trainer=st, run_dir=run_dir, summaries=summaries, summary=summary)
