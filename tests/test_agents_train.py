"""Trainer: learning on the toy task, what collection stores, exact resume, DDPG/MLP paths."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.agents.train import TrainConfig, make_train, train, train_preset
from endojax.env.toy import PointNavigation


@pytest.fixture(scope="module")
def toy():
    env = PointNavigation()
    config = train_preset("cpu-toy")
    return env, config, make_train(env, config)


def assert_trees_identical(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_sac_lstm_learns_the_toy_task_well_above_random(toy, tmp_path):
    env, config, trainer = toy
    run = tmp_path / "run"
    res = train(env, config, run, total_env_steps=30_720, progress=False, trainer=trainer)
    s = res.summary
    trained, rand = s["trained"], s["random"]
    assert s["env_steps"] == 30_720 and s["eval_episodes"] == 50
    # Random driving almost never reaches the target within 50 steps.
    assert trained["success_rate"] >= 0.7 and trained["success_rate"] > rand["success_rate"] + 0.5
    assert trained["return_mean"] > rand["return_mean"] + 1.0
    assert trained["path_ratio_mean"] > rand["path_ratio_mean"] + 0.4
    assert all(v["trained_better"] for v in s["comparison"].values())
    # the run folder holds the logs, a checkpoint and the summary
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    kinds = {r["kind"] for r in records}
    assert kinds == {"train", "eval"}
    evals = [r for r in records if r["kind"] == "eval"]
    assert evals[-1]["env_steps"] == 30_720 and evals[0]["success_rate"] < evals[-1]["success_rate"]
    assert all(r["env_steps_per_s"] > 0 for r in records if r["kind"] == "train")
    assert json.loads((run / "summary.json").read_text())["env_steps"] == 30_720
    assert any((run / "tensorboard").iterdir())
    assert (run / "checkpoints" / "ckpt_000000030720" / "manifest.json").exists()
    # the learning rate decays linearly on environment steps, 1e-3 -> 0.15e-3 over 2e5 steps;
    # the chunk logs the mean over its 8 unrolls, which end at 28672 + 256 k, k = 1..8
    last_train = [r for r in records if r["kind"] == "train"][-1]
    lrs = [1e-3 * (1 - 0.85 * (28_672 + 256 * k) / 200_000) for k in range(1, 9)]
    assert last_train["learning_rate"] == pytest.approx(np.mean(lrs), rel=1e-5)


def test_collected_sequences_respect_episode_boundaries(toy):
    env, config, trainer = toy
    state, metrics = trainer.chunk(trainer.init(jax.random.PRNGKey(1)))
    n = int(state.replay.size)
    assert n == config.unrolls_per_chunk * config.num_envs
    d = jax.tree.map(lambda x: np.asarray(x[:n]), state.replay.data)
    obs, nxt, first, term = d["obs"], d["next_obs"], d["is_first"], d["terminal"]
    assert obs.shape[1] == config.unroll_length and np.all(d["mask"] == 1.0)
    cont = first[:, 1:] == 0
    # inside an episode the successor is the next stored observation
    np.testing.assert_array_equal(nxt[:, :-1][cont], obs[:, 1:][cont])
    # a new episode starts from the origin with no previous action (a fresh reset)
    starts = obs[:, 1:][~cont]
    assert len(starts) > 0 and np.all(starts[:, [0, 1, 6, 7]] == 0.0)
    # episode ends: terminal only where the true final observation reached the target,
    # time-limit ends (truncation) are not terminal
    dist = 30.0 * np.linalg.norm(nxt[..., 4:6] - nxt[..., 0:2], axis=-1)
    ended = np.zeros_like(first, bool)
    ended[:, :-1] = ~cont
    reached = dist <= 5.0
    # (a 1e-3 mm band around the radius: the observation is scaled by 1/30 in float32)
    assert np.all(term[dist < 4.999] == 1.0) and np.all(term[dist > 5.001] == 0.0)
    truncated = ended & ~reached
    assert truncated.sum() > 0  # the random warm-up policy hits the 50-step limit
    assert np.all(nxt[:, :-1][truncated[:, :-1]] != obs[:, 1:][truncated[:, :-1]])
    # carries stored at the start of the first unroll's sequences are the initial zeros
    first_unroll = d["carry"][0][: config.num_envs]
    assert np.all(first_unroll == 0.0)
    # every boundary inside a sequence is an episode counted by the chunk metrics (episodes
    # ending on a sequence's last step are counted too, hence >=)
    assert float(metrics["episodes"]) >= ended.sum() > 0


def test_staggered_starts_end_each_first_episode_early_by_truncation(toy):
    env, config, trainer = toy
    assert np.all(np.asarray(trainer.init(jax.random.PRNGKey(1)).collector.episode_step) == 0)
    staggered = make_train(env, config.replace(stagger_episode_starts=True)).init(jax.random.PRNGKey(1))
    u = np.asarray(staggered.collector.episode_step)
    assert np.all((u >= 0) & (u < config.episode_length)) and len(np.unique(u)) >= config.num_envs // 2
    # Only the collector differs (so the default trainer's compiled chunk runs it).
    state, _ = trainer.chunk(staggered)
    n, N = int(state.replay.size), config.num_envs
    first = np.asarray(state.replay.data["is_first"][:n]).reshape(-1, N, config.unroll_length)
    per_env = np.concatenate(list(first), axis=1)  # (N, unrolls x T): each env's steps in order
    ends = np.array([np.flatnonzero(f[1:])[0] + 1 for f in per_env])  # length of each first episode
    # Uniform random actions (the whole chunk) rarely reach the target: nearly every first
    # episode is cut at the time limit minus its offset, none later.
    assert np.all(ends <= config.episode_length - u)
    assert np.mean(ends == config.episode_length - u) >= 0.75


def test_best_policy_is_kept_across_resumes_and_scored_on_held_out_episodes(toy, tmp_path):
    from endojax.agents.policy import load_policy
    from endojax.agents.train import summarize_episodes

    env, config, trainer = toy
    e1 = config.eval_every_chunks * config.env_steps_per_chunk
    # The scenario needs a run whose last evaluation is its best: training resumes one evaluation at a time until
    # the last is strictly better than all before (the first two can tie while learning has barely started: 0.28
    # and 0.28 on a 2-core AMD EPYC, session 34, then 0.44 at the third; with session 36's XLA:CPU fusion
    # default the second and third tied at 0.36). Each run keeps the best so far: the first evaluation of the
    # highest success.
    a, n = train(env, config, tmp_path / "a", total_env_steps=3 * e1, progress=False, trainer=trainer), 3
    while True:
        evals = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
        evals = [r for r in evals if r["kind"] == "eval"]
        assert len(evals) == n
        kept = json.loads((tmp_path / "a" / "best_policy" / "best.json").read_text())
        first_best = next(r for r in evals if r["success_rate"] == max(e["success_rate"] for e in evals))
        assert kept["env_steps"] == first_best["env_steps"]
        assert a.summary["best"]["is_final"] == (first_best is evals[-1])
        if first_best is evals[-1] or n == 8:
            break
        n += 1
        a = train(env, config, tmp_path / "a", total_env_steps=n * e1, resume=True, progress=False, trainer=trainer)
    assert kept["env_steps"] == n * e1 and a.summary["best"]["is_final"], [r["success_rate"] for r in evals]
    assert {k: kept[k] for k in evals[-1]} == evals[-1]
    load_policy(tmp_path / "a" / "best_policy")
    # a fresh run ignores a best policy left in its folder
    best_a = tmp_path / "a" / "best_policy"
    (tmp_path / "b").mkdir()
    shutil.copytree(best_a, tmp_path / "b" / "best_policy")
    b = train(env, config, tmp_path / "b", total_env_steps=e1, progress=False, trainer=trainer)
    assert json.loads((tmp_path / "b" / "best_policy" / "best.json").read_text())["env_steps"] == e1
    # a resumed run keeps a better kept policy (here a's) over its own worse evaluation, and scores
    # both on held-out episodes: the kept policy's score is exactly a's final policy's
    shutil.rmtree(tmp_path / "b" / "best_policy")
    shutil.copytree(best_a, tmp_path / "b" / "best_policy")
    again = train(env, config, tmp_path / "b", total_env_steps=e1, resume=True, progress=False, trainer=trainer)
    assert json.loads((tmp_path / "b" / "best_policy" / "best.json").read_text()) == kept
    best = again.summary["best"]
    assert not best["is_final"] and best["heldout_seed"] == config.eval_seed + 1
    for key, state in (("heldout", a.state), ("final_heldout", b.state)):
        want = summarize_episodes(jax.device_get(trainer.evaluate(state.agent.params, state.obs_norm,
                                                                  config.eval_seed + 1)))
        assert best[key] == {k: want[k] for k in best[key]} and "success_rate" in best[key]
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["best"] == best


def test_resume_is_bit_identical_to_uninterrupted_training(toy, tmp_path):
    env, config, trainer = toy
    steps = 4 * config.env_steps_per_chunk
    full = train(env, config, tmp_path / "full", total_env_steps=steps, progress=False, trainer=trainer)
    train(env, config, tmp_path / "split", total_env_steps=steps // 2, progress=False, trainer=trainer)
    resumed = train(env, config, tmp_path / "split", resume=True, total_env_steps=steps,
                    progress=False, trainer=trainer)
    assert int(full.state.grad_steps) > 0
    assert int(resumed.state.env_steps) == steps
    assert_trees_identical(full.state.agent, resumed.state.agent)
    assert_trees_identical(full.state, resumed.state)  # replay, collector, keys, counters too
    with pytest.raises(FileExistsError, match="resume"):
        train(env, config, tmp_path / "full", total_env_steps=steps, progress=False, trainer=trainer)


def test_ddpg_plain_mlp_with_burn_in_and_normalisation_runs():
    env = PointNavigation()
    config = train_preset(
        "cpu-toy", algorithm="ddpg", recurrent=False, burn_in=3, normalize_observations=True,
        num_envs=4, unroll_length=8, unrolls_per_chunk=4, learning_starts_env_steps=64,
        random_actions_env_steps=64, hidden_layers=(16,), eval_episodes=4, reset_mode="unroll",
    )
    assert config.critics == 1
    trainer = make_train(env, config)
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state, m = trainer.chunk(state)
    m = jax.device_get(m)
    assert int(state.grad_steps) > 0 and np.isfinite(m["critic_loss"]) and np.isfinite(m["actor_loss"])
    assert float(state.obs_norm.count) == 2 * 4 * 4 * 8
    seq = jax.tree.map(np.asarray, state.replay.data)
    assert seq["obs"].shape[1] == 3 + 8
    n = int(state.replay.size)
    # burn-in steps carry no loss; they repeat the previous unroll's last steps
    assert np.all(seq["mask"][:n, :3] == 0.0) and np.all(seq["mask"][:n, 3:] == 1.0)
    later = seq["obs"][4:8, :3]  # second unroll's burn-in = first unroll's last 3 steps
    np.testing.assert_array_equal(later, seq["obs"][0:4, 8:11])
    # reset_mode="unroll": episodes still restart from fresh reset states
    starts = seq["obs"][:n][seq["is_first"][:n] == 1.0]
    assert len(starts) > config.num_envs and np.all(starts[:, [0, 1, 6, 7]] == 0.0)
    ev = jax.device_get(trainer.evaluate(state.agent.params, state.obs_norm, 0))
    assert ev["return"].shape == (4,) and np.all(np.isfinite(ev["return"]))


class _CountingToy(PointNavigation):
    """PointNavigation counting the Python calls of reset and step (each is a trace under jit)."""

    def __init__(self):
        super().__init__()
        self.calls = {"reset": 0, "step": 0}

    def reset(self, rng):
        self.calls["reset"] += 1
        return super().reset(rng)

    def step(self, state, action):
        self.calls["step"] += 1
        return super().step(state, action)


def test_the_env_is_traced_once_for_both_trainers_and_all_their_programs():
    # An MJX env step is seconds of tracing: make_train's checks, init, the chunk's collection and the
    # evaluation of a SAC and of a DDPG trainer on one env share one trace of reset and one of step
    # (endojax.compilation.env_functions). Traced only, not compiled.
    env = _CountingToy()
    for algorithm in ("sac", "ddpg"):
        trainer = make_train(env, train_preset("cpu-toy", algorithm=algorithm, num_envs=2, unroll_length=4,
                                               unrolls_per_chunk=1, eval_episodes=2))
        shape = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
        trainer.chunk.trace(shape)
        trainer.evaluate.trace(shape.agent.params, shape.obs_norm, 0)
    assert env.calls == {"reset": 1, "step": 1}


def test_bad_configs_and_envs_are_refused():
    with pytest.raises(ValueError, match="algorithm"):
        TrainConfig(algorithm="ppo")
    with pytest.raises(ValueError, match="update_to_data"):
        TrainConfig(update_to_data=0.0)
    from brax.envs.wrappers.training import AutoResetWrapper

    with pytest.raises(ValueError, match="AutoResetWrapper"):
        make_train(AutoResetWrapper(PointNavigation()), train_preset("cpu-toy"))


def test_train_cli_presets_and_overrides(capsys):
    import importlib.util
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "train.py"
    spec = importlib.util.spec_from_file_location("endojax_train_cli_test", script)
    cli = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = cli
    spec.loader.exec_module(cli)
    assert cli.DEFAULT_PRESET in cli.PRESETS and "cpu-toy" in cli.PRESETS
    cli.main(["--list-presets"])
    assert "cpu-toy" in capsys.readouterr().out
    cfg = cli.PRESETS["cpu-toy"].config
    assert cli._parse_override("learning_rate=1", cfg) == ("learning_rate", 1.0)
    assert cli._parse_override("hidden_layers=(8, 8)", cfg) == ("hidden_layers", (8, 8))
    assert cli._parse_override("algorithm=ddpg", cfg) == ("algorithm", "ddpg")
    with pytest.raises(SystemExit, match="unknown TrainConfig field"):
        cli._parse_override("lstm_size=3", cfg)
    with pytest.raises(SystemExit, match="comma-separated integers"):
        cli.main(["--preset", "cpu-toy", "--seeds", "0,x", "--run-dir", "unused"])
    with pytest.raises(SystemExit, match="give one"):
        cli.main(["--preset", "cpu-toy", "--seed", "1", "--seeds", "0,1", "--run-dir", "unused"])
    sel = {"env_steps": 100, "success_rate": 1.0}
    assert cli.best_line({"policy_dir": "r/best_policy", "selected_by": sel, "is_final": True}).endswith(
        "at 100 env steps: success 1.00; the final policy)")
    line = cli.best_line({"policy_dir": "r/best_policy", "selected_by": sel, "is_final": False, "heldout_seed": 7,
                          "heldout": {"success_rate": 0.9}, "final_heldout": {"success_rate": 0.0}})
    assert line.endswith("(seed 7): success 0.90, the final policy 0.00")


def test_chunk_runs_keep_the_best_policy_of_a_run_and_of_each_member(toy, tmp_path):
    """The experiments' chunk-only training (`evaluation._run_chunks`: the full preset's runs and the
    per-target populations) evaluates every `eval_every_chunks` chunks and at the end of each call, and
    keeps `best_policy/` as `train` does: for one run, across a resumed call, and for each member of a
    vmapped population with its own env description; `evaluation.policy_source` then picks it."""
    import time

    from endojax import evaluation as E
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.policy import load_policy
    from endojax.agents.seeds import make_seed_train, unstack
    from endojax.agents.train import describe_env

    env, config, trainer = toy
    per = config.env_steps_per_chunk
    info = describe_env(env, "toy")
    # (the run's config differs from the trainer's only where _run_chunks reads it: the compiled chunk is shared)
    cfg = config.replace(eval_every_chunks=2, checkpoint_every_chunks=0, keep_best=True)

    def evaluate(s):
        return [jax.device_get(trainer.evaluate(s.agent.params, s.obs_norm, cfg.eval_seed))]

    def records(folder, kind):
        recs = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines()]
        return [r for r in recs if r["kind"] == kind]

    def top(evals):
        best = max(evals, key=lambda r: (r["success_rate"], r["return_mean"]))
        return best["success_rate"], best["return_mean"]

    run = tmp_path / "one"
    first = E._run_chunks(trainer.chunk, trainer.init(jax.random.PRNGKey(0)), [run], [info],
                          cfg.replace(total_env_steps=3 * per), 0.0, None, time.perf_counter(), stacked=False,
                          evaluate=evaluate, trainer=trainer)[0]
    # chunk 2 by the schedule, chunk 3 as the call's end
    assert [r["env_steps"] for r in records(run, "eval")] == [2 * per, 3 * per]
    state, _ = ckpt.restore_checkpoint(first["checkpoint"], trainer.init(jax.random.PRNGKey(0)), config=cfg, env_info=info)
    E._run_chunks(trainer.chunk, state, [run], [info], cfg.replace(total_env_steps=5 * per), 0.0, None,
                  time.perf_counter(), stacked=False, evaluate=evaluate, trainer=trainer, resume=True)
    evals = records(run, "eval")
    assert [r["env_steps"] for r in evals] == [2 * per, 3 * per, 4 * per, 5 * per]
    kept = json.loads((run / "best_policy" / "best.json").read_text())
    assert (kept["success_rate"], kept["return_mean"]) == top(evals)  # over both calls
    assert load_policy(run / "best_policy").meta["provenance"]["env_steps"] == kept["env_steps"]
    assert E.policy_source(run) == (run / "best_policy", {"selected": "best_policy", **{
        k: kept[k] for k in ("env_steps", "success_rate", "return_mean", "path_ratio_mean", "episodes")}})

    # a population of two: each member evaluated on its own and its policy recording its own env description
    st = make_seed_train(env, config, (0, 1), trainer=trainer)
    folders, infos = [tmp_path / "m0", tmp_path / "m1"], [describe_env(env, "toy [m0]"), describe_env(env, "toy [m1]")]

    def evaluate_members(s):
        per_ep = jax.device_get(st.evaluate(s))
        return [unstack(per_ep, i) for i in range(2)]

    res = E._run_chunks(st.chunk, st.init(), folders, infos, cfg.replace(total_env_steps=2 * per, eval_every_chunks=1),
                        0.0, None, time.perf_counter(), stacked=True, evaluate=evaluate_members, trainer=trainer)
    for f, i, r in zip(folders, infos, res):
        kept = json.loads((f / "best_policy" / "best.json").read_text())
        assert (kept["success_rate"], kept["return_mean"]) == top(records(f, "eval"))
        assert r["best_policy"] == str(f / "best_policy")
        assert load_policy(f / "best_policy").meta["provenance"]["env"]["name"] == i["name"]
    assert records(folders[0], "eval") != records(folders[1], "eval")  # (two seeds, two policies)
