"""Seed populations: one vmapped program per population, standard run folders per seed, exact resume."""

import json
import shutil

import jax
import numpy as np
import pytest

from endojax.agents import checkpoint as ckpt
from endojax.agents.policy import export_policy, load_policy
from endojax.agents.seeds import make_seed_train, seed_folder, train_seeds, unstack
from endojax.agents.train import train, train_preset
from endojax.env.toy import PointNavigation

SEEDS = (0, 3)


@pytest.fixture(scope="module")
def toy():
    env = PointNavigation()
    # learning starts after the first chunk (2048 env steps), so chunk 1 only collects: random
    # actions, then (from 1024 env steps) the policy's sampled actions
    config = train_preset("cpu-toy", learning_starts_env_steps=2049, random_actions_env_steps=1024,
                          eval_every_chunks=2, checkpoint_every_chunks=2, eval_episodes=8)
    return env, config, make_seed_train(env, config, SEEDS)


def _identical(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_each_seed_collects_as_its_own_single_run(toy, tmp_path):
    env, config, st = toy
    steps = config.env_steps_per_chunk
    pop = train_seeds(env, config, SEEDS, None, total_env_steps=steps, progress=False, seed_trainer=st)
    assert config.seed == SEEDS[0]  # (so that the single run can reuse the population's trainer)
    one = train(env, config, None, total_env_steps=steps, progress=False, trainer=st.trainer)
    member = unstack(pop.state, 0)
    assert int(member.grad_steps) == 0 and int(member.env_steps) == steps
    _identical(member.agent, one.state.agent)  # same initialisation from PRNGKey(3), no update yet
    _identical(member.replay, one.state.replay)  # observations, actions, rewards, LSTM carries
    _identical(member.collector.env_state.obs, one.state.collector.env_state.obs)
    # and the seeds are different runs
    assert not np.array_equal(np.asarray(pop.state.replay.data["obs"][1]), np.asarray(member.replay.data["obs"]))


def test_population_resumes_exactly_and_leaves_standard_run_folders(toy, tmp_path):
    env, config, st = toy
    steps = 2 * config.env_steps_per_chunk  # (the second chunk updates: learning starts after the first)
    full = train_seeds(env, config, SEEDS, tmp_path / "full", total_env_steps=steps, progress=False,
                       seed_trainer=st)
    train_seeds(env, config, SEEDS, tmp_path / "split", total_env_steps=steps // 2, progress=False,
                seed_trainer=st)
    with pytest.raises(FileExistsError, match="resume"):
        train_seeds(env, config, SEEDS, tmp_path / "split", total_env_steps=steps, progress=False,
                    seed_trainer=st)
    resumed = train_seeds(env, config, SEEDS, tmp_path / "split", resume=True, total_env_steps=steps,
                          progress=False, seed_trainer=st)
    assert np.all(np.asarray(full.state.grad_steps) > 0)
    _identical(full.state, resumed.state)  # parameters, optimisers, replay, environments, keys

    # the aggregate is the per-seed summaries' values
    agg = json.loads((tmp_path / "full" / "summary.json").read_text())
    per_seed = [json.loads((seed_folder(tmp_path / "full", s) / "summary.json").read_text()) for s in SEEDS]
    assert agg["seeds"] == list(SEEDS) and [p["seed"] for p in per_seed] == list(SEEDS)
    for k, v in agg["trained"].items():
        vals = [p["trained"][k] for p in per_seed]
        assert v["per_seed"] == vals and v["mean"] == pytest.approx(np.mean(vals))
    assert (tmp_path / "full" / "curves.png").stat().st_size > 0
    records = [json.loads(line) for line in (seed_folder(tmp_path / "full", 3) / "metrics.jsonl").open()]
    assert {r["seed"] for r in records} == {3} and records[-1]["kind"] == "eval"
    # keep_best: each seed kept the policy of its best evaluation (the only one here: the final), with
    # its own evaluation record and env description
    for s, p in zip(SEEDS, per_seed):
        lines = (seed_folder(tmp_path / "full", s) / "metrics.jsonl").read_text().splitlines()
        evals = [r for r in map(json.loads, lines) if r["kind"] == "eval"]
        kept = json.loads((seed_folder(tmp_path / "full", s) / "best_policy" / "best.json").read_text())
        assert len(evals) == 1 and kept["success_rate"] == evals[0]["success_rate"] == p["trained"]["success_rate"]
        assert p["best"]["is_final"] and p["best"]["selected_by"]["env_steps"] == steps
        meta = json.loads((seed_folder(tmp_path / "full", s) / "best_policy" / "policy.json").read_text())
        assert meta["provenance"]["env_steps"] == steps

    # a seed's folder is a standard run: its exported policy acts as the population member does
    policy = load_policy(export_policy(seed_folder(tmp_path / "full", 3), tmp_path / "policy3"))
    member = unstack(full.state, 1)
    obs = jax.random.normal(jax.random.PRNGKey(5), (4, env.observation_size))
    first = np.zeros((4,), np.float32)
    _, expected = st.trainer.policy_step(member.agent.params, member.obs_norm,
                                         st.trainer.networks.initial_carry((4,)), obs, first)
    got, _ = policy.act(obs, policy.initial_carry(4))
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-5, atol=1e-6)

    # an interrupted save (seed 3 lacks the newest checkpoint) resumes from the step both have
    newest = ckpt.latest_checkpoint(seed_folder(tmp_path / "split", 3))
    shutil.rmtree(newest)
    again = train_seeds(env, config, SEEDS, tmp_path / "split", resume=True, total_env_steps=steps,
                        progress=False, seed_trainer=st)
    assert np.all(np.asarray(again.state.env_steps) == steps)
    for p in ckpt.list_checkpoints(seed_folder(tmp_path / "split", 3)):
        shutil.rmtree(p)
    with pytest.raises(ckpt.CheckpointError, match="every member folder"):
        train_seeds(env, config, SEEDS, tmp_path / "split", resume=True, total_env_steps=steps,
                    progress=False, seed_trainer=st)


def test_bad_seed_lists_are_refused(toy):
    env, config, st = toy
    with pytest.raises(ValueError, match="empty"):
        make_seed_train(env, config, ())
    with pytest.raises(ValueError, match="repeat"):
        make_seed_train(env, config, (1, 1), trainer=st.trainer)
    with pytest.raises(ValueError, match="other seeds"):
        train_seeds(env, config, (0, 1), None, progress=False, seed_trainer=st)


def test_seed_curves_figure_means_the_seeds_at_common_steps():
    from endojax.figures import plt, seed_curves_figure

    curves = {0: [{"env_steps": 10, "success_rate": 0.0}, {"env_steps": 20, "success_rate": 1.0}],
              # (seed 1 resumed: step 20 logged twice, the last record counts; step 30 only here)
              1: [{"env_steps": 10, "success_rate": 0.5}, {"env_steps": 20, "success_rate": 0.0},
                  {"env_steps": 20, "success_rate": 0.5}, {"env_steps": 30, "success_rate": 1.0}]}
    fig = seed_curves_figure(curves, random={"success_rate": 0.1})
    (ax,) = fig.axes  # (no path ratio in the records: one panel)
    mean = next(line for line in ax.lines if line.get_label().startswith("mean"))
    np.testing.assert_allclose(mean.get_xdata(), [1e-5, 2e-5])
    np.testing.assert_allclose(mean.get_ydata(), [0.25, 0.75])
    plt.close(fig)
    with pytest.raises(ValueError, match="evaluation point"):
        seed_curves_figure({0: []})
