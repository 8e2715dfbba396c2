"""Checkpoints (round trip, no-replay, corrupt / incompatible refused) and policy export/load."""

import importlib.util
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.agents import checkpoint as ckpt
from endojax.agents.policy import PolicyLoadError, export_policy, load_policy
from endojax.agents.train import describe_env, make_train, train_preset
from endojax.env.toy import PointNavigation

ENV_INFO = describe_env(PointNavigation())


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


def copy_tree(t):
    return jax.tree.map(lambda x: jnp.array(x, copy=True), t)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A few chunks of training (with observation normalisation on) and a saved checkpoint."""
    env = PointNavigation()
    config = train_preset("cpu-toy", num_envs=4, unroll_length=8, unrolls_per_chunk=2,
                          learning_starts_env_steps=32, random_actions_env_steps=32,
                          normalize_observations=True, eval_episodes=4)
    trainer = make_train(env, config)
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(3):
        state, _ = trainer.chunk(state)
    run = tmp_path_factory.mktemp("run")
    path = ckpt.save_checkpoint(run, state, config=config, env_info=ENV_INFO)
    return env, config, trainer, state, run, path


def test_round_trip_restores_every_leaf_and_the_same_actions(trained):
    env, config, trainer, state, run, path = trained
    assert path.name == f"ckpt_{int(state.env_steps):012d}" and ckpt.latest_checkpoint(run) == path
    template = trainer.init(jax.random.PRNGKey(123))  # other values, same structure
    restored, manifest = ckpt.restore_checkpoint(path, template, config=config, env_info=ENV_INFO)
    assert manifest["env_steps"] == int(state.env_steps) and manifest["include_replay"]
    assert leaves_equal(state, restored)
    obs = state.collector.env_state.obs
    first = jnp.zeros((config.num_envs,))
    a1 = trainer.policy_step(state.agent.params, state.obs_norm, state.collector.carry, obs, first)[1]
    a2 = trainer.policy_step(restored.agent.params, restored.obs_norm, restored.collector.carry, obs, first)[1]
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    # and training continues identically from both
    s1, _ = trainer.chunk(copy_tree(state))
    s2, _ = trainer.chunk(restored)
    assert leaves_equal(s1, s2)


def test_checkpoint_without_replay_is_small_and_resumes_approximately(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    p = ckpt.save_checkpoint(tmp_path, state, config=config, env_info=ENV_INFO, include_replay=False)
    assert not (p / "replay").exists() and (p / "state").exists()
    with pytest.warns(UserWarning, match="approximate"):
        restored, _ = ckpt.restore_checkpoint(p, trainer.init(jax.random.PRNGKey(5)), config=config)
    assert int(restored.replay.size) == 0 and int(state.replay.size) > 0
    assert leaves_equal(state.agent, restored.agent) and leaves_equal(state.collector, restored.collector)


def test_resuming_with_changed_settings_warns(trained):
    env, config, trainer, state, run, path = trained
    with pytest.warns(UserWarning, match="learning_rate: 0.001 -> 0.0005"):
        ckpt.restore_checkpoint(path, trainer.init(jax.random.PRNGKey(0)),
                                config=config.replace(learning_rate=5e-4))


def test_keep_only_the_newest_checkpoints(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    for steps in (10, 20, 30):
        ckpt.save_checkpoint(tmp_path, state.replace(env_steps=jnp.int32(steps)), config=config,
                             env_info=ENV_INFO, include_replay=False, keep=2)
    assert [p.name for p in ckpt.list_checkpoints(tmp_path)] == ["ckpt_000000000020", "ckpt_000000000030"]


def test_corrupt_or_incomplete_checkpoints_are_refused(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    template = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    bad = tmp_path / path.name
    shutil.copytree(path, bad)
    data = max((p for p in (bad / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="corrupt") as e:
        ckpt.restore_checkpoint(bad, template, config=config)
    assert str(data) in str(e.value)
    data.unlink()
    with pytest.raises(ckpt.CheckpointError, match="missing"):
        ckpt.restore_checkpoint(bad, template, config=config)
    (bad / "manifest.json").write_text("{ not json")
    with pytest.raises(ckpt.CheckpointError, match="manifest.json.*corrupt"):
        ckpt.restore_checkpoint(bad, template, config=config)
    (bad / "manifest.json").unlink()
    with pytest.raises(ckpt.CheckpointError, match="incomplete"):
        ckpt.restore_checkpoint(bad, template, config=config)
    assert ckpt.latest_checkpoint(tmp_path) is None  # incomplete ones are never "latest"


def test_incompatible_checkpoint_is_refused_naming_the_mismatch(trained):
    env, config, trainer, state, run, path = trained
    other = config.replace(lstm_hidden=8)
    template = jax.eval_shape(make_train(env, other).init, jax.random.PRNGKey(0))
    with pytest.raises(ckpt.CheckpointError) as e:
        ckpt.restore_checkpoint(path, template, config=other, env_info=ENV_INFO)
    msg = str(e.value)
    assert str(path) in msg and "lstm_hidden: checkpoint 32" in msg and "['embedder']" in msg
    with pytest.raises(ckpt.CheckpointError, match="observation_size"):
        ckpt.restore_checkpoint(path, jax.eval_shape(trainer.init, jax.random.PRNGKey(0)),
                                env_info=dict(ENV_INFO, observation_size=9))


def test_exported_policy_reproduces_training_time_actions(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    from_state = export_policy(state, tmp_path / "a", trainer=trainer)
    from_run = export_policy(run, tmp_path / "b")  # latest checkpoint of the run folder
    assert (from_state / "params.msgpack").read_bytes() == (from_run / "params.msgpack").read_bytes()
    meta = json.loads((from_run / "policy.json").read_text())
    assert meta["observation_normalization"]["enabled"] and meta["network"]["lstm_hidden"] == 32
    assert meta["action_limits"]["low"] == [-1.0, -1.0] and meta["endojax_version"]
    # the env it was trained in, config fields included (evaluation.policy_env_differences reads them)
    trained_env = json.loads((from_state / "policy.json").read_text())["provenance"]["env"]
    assert meta["provenance"]["env"]["config"] == trained_env["config"] == ENV_INFO["config"]
    assert ENV_INFO["config"]["v_max_mm_s"] == env.config.v_max_mm_s
    scale = meta["action_limits"]["physical"]["unit_action_scale"]
    np.testing.assert_allclose(scale, [15.0, 3.14], rtol=1e-6)  # the env's v mm/s, omega rad/s
    np.testing.assert_allclose(meta["observation_normalization"]["std"], np.asarray(state.obs_norm.std), rtol=1e-6)
    assert not np.allclose(meta["observation_normalization"]["std"], 1.0)  # statistics were learnt

    policy = load_policy(from_run)
    E = 3
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(7), E))
    carry_train, carry_pol = trainer.networks.initial_carry((E,)), policy.initial_carry(E)
    step = jax.jit(jax.vmap(env.step))
    for t in range(15):
        carry_train, a_train = trainer.policy_step(state.agent.params, state.obs_norm, carry_train,
                                                   states.obs, jnp.full((E,), float(t == 0)))
        a_pol, carry_pol = policy.act(states.obs, carry_pol)
        np.testing.assert_allclose(np.asarray(a_pol), np.asarray(a_train), rtol=1e-5, atol=1e-6)
        states = step(states, a_train)
    # single (unbatched) observations work too, and equal row 0 of the batch
    a0, _ = policy.act(states.obs[0], jax.tree.map(lambda c: c[0], carry_pol))
    a_b, _ = policy.act(states.obs, carry_pol)
    np.testing.assert_allclose(np.asarray(a0), np.asarray(a_b[0]), rtol=1e-5, atol=1e-6)
    # a stochastic policy needs a key and stays within the action limits
    stochastic = load_policy(from_run, deterministic=False)
    with pytest.raises(ValueError, match="key"):
        stochastic.act(states.obs, carry_pol)
    a_s, _ = stochastic.act(states.obs, carry_pol, jax.random.PRNGKey(0))
    assert bool(jnp.all(jnp.abs(a_s) <= 1.0))


def test_load_policy_fails_clearly(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    good = export_policy(state, tmp_path / "good", trainer=trainer)
    policy = load_policy(good)
    with pytest.raises(ValueError, match=r"expects \(8,\)"):
        policy.act(jnp.zeros((5,)), policy.initial_carry())
    with pytest.raises(ValueError, match="carry"):
        policy.act(jnp.zeros((2, 8)), policy.initial_carry())

    def variant(name, edit_json=None, edit_params=None):
        d = tmp_path / name
        shutil.copytree(good, d)
        if edit_json:
            meta = json.loads((d / "policy.json").read_text())
            edit_json(meta)
            (d / "policy.json").write_text(json.dumps(meta))
        if edit_params:
            (d / "params.msgpack").write_bytes(edit_params((d / "params.msgpack").read_bytes()))
        return d

    old = variant("old", lambda m: m.update(endojax_version="0.0.1"))
    with pytest.raises(PolicyLoadError, match="0.0.1"):
        load_policy(old)
    assert load_policy(old, check_version=False).action_size == 2
    with pytest.raises(PolicyLoadError, match="format"):
        load_policy(variant("fmt", lambda m: m.update(format_version=99)))
    with pytest.raises(PolicyLoadError, match="shape"):
        load_policy(variant("shape", lambda m: m["network"].update(lstm_hidden=16)))
    with pytest.raises(PolicyLoadError, match="corrupt"):
        load_policy(variant("bytes", edit_params=lambda b: b[:-10] + bytes(10)))
    with pytest.raises(PolicyLoadError, match="missing"):
        load_policy(tmp_path / "nowhere")


def test_export_policy_cli(trained, tmp_path):
    env, config, trainer, state, run, path = trained
    script = Path(__file__).resolve().parents[1] / "experiments" / "export_policy.py"
    spec = importlib.util.spec_from_file_location("export_policy_cli", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main([str(run), str(tmp_path / "cli")])
    assert load_policy(out).observation_size == 8


def _tiny_state_class():
    from flax import struct

    @struct.dataclass
    class Tiny:
        env_steps: jax.Array
        grad_steps: jax.Array
        w: jax.Array
        empty: jax.Array

    return Tiny


def test_zero_size_leaves_round_trip(tmp_path):
    """MJX states carry empty arrays (no constraints yet); orbax refuses them, so they are not stored."""
    Tiny = _tiny_state_class()
    state = Tiny(jnp.asarray(7), jnp.asarray(3), jnp.arange(4.0), jnp.zeros((0, 3)))
    path = ckpt.save_checkpoint(tmp_path, state, config=train_preset("cpu-toy"), env_info={})
    template = Tiny(jnp.asarray(0), jnp.asarray(0), jnp.zeros(4), jnp.zeros((0, 3)))
    restored, manifest = ckpt.restore_checkpoint(path, template)
    np.testing.assert_array_equal(np.asarray(restored.w), np.arange(4.0))
    assert restored.empty.shape == (0, 3) and int(restored.env_steps) == 7
    leaves, _ = ckpt.restore_leaves(path, (".empty",))
    assert leaves[".empty"].shape == (0, 3)


def test_relative_run_folder_round_trip(tmp_path, monkeypatch):
    """The main job writes to runs/<name> relative to the working directory; orbax >= 0.12.13 refuses
    relative paths, so saving and restoring must not hand it one."""
    Tiny = _tiny_state_class()
    monkeypatch.chdir(tmp_path)
    state = Tiny(jnp.asarray(5), jnp.asarray(1), jnp.arange(3.0), jnp.zeros((0, 2)))
    path = ckpt.save_checkpoint(Path("runs") / "rel", state, config=train_preset("cpu-toy"), env_info={})
    assert path.is_absolute() and path.is_relative_to(tmp_path) and path.is_dir()
    relative = Path("runs") / "rel" / "checkpoints" / path.name
    template = Tiny(jnp.asarray(0), jnp.asarray(0), jnp.zeros(3), jnp.zeros((0, 2)))
    restored, _ = ckpt.restore_checkpoint(relative, template)
    np.testing.assert_array_equal(np.asarray(restored.w), np.arange(3.0))
    assert int(restored.env_steps) == 5 and ckpt.latest_checkpoint(Path("runs") / "rel").name == path.name
