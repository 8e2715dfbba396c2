"""Image observations: the env wrapper renders the simulated wire inside jit, and the trainer learns on them.

One tiny setup keeps the CPU cost down: a straight tube, a 5-segment wire, 32 x 32 frames, a
2-level encoder. The MJX step compiles once, inside the trainer's collection scan.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.agents import policy as policy_lib
from endojax.agents.train import TrainConfig, _with_trunk, make_train
from endojax.anatomy.vessel import Branch, Target, VesselTree
from endojax.env import image_obs
from endojax.perception import detector as det
from endojax.perception import fluoro

WIRE = dict(n_body=3, n_tip=2, length_mm=150.0, j_tip=False)
# A clean frame (no lumen contrast, texture, blur or noise) so that the wire alone is dark.
CLEAN = fluoro.FluoroConfig(height_px=32, width_px=32, fov_mm=64.0, center_uv_mm=(0.0, 20.0),
                            contrast_mu_per_mm=0.0, tissue_texture=0.0, vignette=0.0, blur_sigma_px=0.0,
                            photons_per_pixel=0.0, noise_std=0.0)
CHANNELS = (4, 8)


def tube_tree():
    y = np.linspace(0.0, 120.0, 25)
    pts = np.stack([0 * y, y, 0 * y], 1)
    return VesselTree.from_branches([Branch("tube", pts, np.full(25, 8.0))], [Target("goal", "tube", 40.0)])


def make(fl, **kw):
    return image_obs.make_env(tube_tree(), observation="image", image=image_obs.ImageObsConfig(fluoro=fl, **kw),
                              targets=("goal",), max_steps=30, initial_insertion_mm=5.0, **WIRE)


@pytest.fixture(scope="module")
def clean_env():
    return make(CLEAN)


def test_observation_option_and_layout(clean_env):
    env = clean_env
    assert isinstance(env.env, image_obs.navigation.NavigationEnv)
    with pytest.raises(ValueError, match="observation"):
        image_obs.make_env(tube_tree(), observation="pixels", targets=("goal",), **WIRE)
    assert env.image_shape == (32, 32) and env.state_size == env.env.observation_size == 16
    assert env.observation_size == 16 + 32 * 32
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert s.obs.shape == (env.observation_size,) and s.obs.dtype == jnp.float32
    vec, frame = image_obs.split_observation(s.obs, env.image_shape)
    # the vector part is the state observation the plain env gives for the same key
    inner = jax.jit(env.env.reset)(jax.random.split(jax.random.PRNGKey(0), 3)[0])
    np.testing.assert_allclose(np.asarray(vec), np.asarray(inner.obs), atol=1e-6)
    assert float(frame.min()) >= 0.0 and float(frame.max()) <= 1.0


def test_frame_shows_the_wire_ending_at_the_tip(clean_env):
    """The rendered frame in the observation has the wire's pixels dark up to the tip and
    background beyond it; it equals a separate render of the same state (the wire from physics)."""
    env = clean_env
    s = jax.jit(env.reset)(jax.random.PRNGKey(1))
    vec, frame = image_obs.split_observation(s.obs, env.image_shape)
    frame = np.asarray(frame)
    tip_uv = np.asarray(s.info["tip_state"][:2])
    col, row = np.asarray(fluoro.uv_to_pixel(jnp.asarray(tip_uv), CLEAN))
    c = int(round(col))
    bg = CLEAN.tissue_level / CLEAN.window_hi
    # the straight wire runs down the tube axis (u = 0) from below the frame up to the tip
    below = np.arange(int(np.ceil(row)) + 1, 32)
    above = np.arange(0, int(np.floor(row)) - 1)
    assert len(below) > 3 and len(above) > 3
    assert np.all(frame[below, c] < bg - 0.1)  # the 0.89 mm wire over a 2 mm pixel: clearly darker
    np.testing.assert_allclose(frame[above, c], bg, atol=1e-5)  # nothing beyond the tip
    np.testing.assert_allclose(frame[:, c + 3], bg, atol=1e-5)  # nor beside the wire
    again = jax.jit(lambda st: env.render(st, jax.random.PRNGKey(0)))(s)
    np.testing.assert_allclose(np.asarray(again), frame, atol=1e-6)  # noise-free: the key does not matter


def test_detector_tip_vector_and_fallback(clean_env):
    """tip='detector': the vector is [tracked p_tip, p_target, u_prev]; below the confidence
    threshold the tracked position stays the last valid one."""
    dconf = det.DetectorConfig(channels=CHANNELS, fluoro=CLEAN)
    params = det.init_params(dconf, jax.random.PRNGKey(0))
    env = image_obs.ImageObservationWrapper(
        clean_env.env, image_obs.ImageObsConfig(fluoro=CLEAN, tip="detector", conf_threshold=1.0),
        detector=(params, dconf))
    assert env.state_size == 6 and env.observation_size == 6 + 32 * 32
    s = jax.jit(env.reset)(jax.random.PRNGKey(2))
    first = np.asarray(s.info["tip_track_uv"])
    pos, _ = det.detect(params, image_obs.split_observation(s.obs, env.image_shape)[1], dconf)
    np.testing.assert_allclose(first, np.asarray(pos), atol=1e-4)  # no valid position yet: the detection
    assert float(s.info["tip_track_valid"]) == 0.0
    scale = env.env.config.obs_scale_mm
    np.testing.assert_allclose(np.asarray(s.obs[:2]), (first - np.asarray(s.info["origin_uv"])) / scale, atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.obs[4:6]), 0.0)  # no previous action
    # a different frame, a confidence never reaching the threshold of 1.0 -> keep the last position
    frame = jnp.zeros(env.image_shape).at[5:8, 5:8].set(1.0)
    s_info = {**s.info, "tip_track_valid": jnp.ones(())}
    obs, info = jax.jit(lambda st, inf, f: env._observe(st, inf, f, first=False))(s, s_info, frame)
    np.testing.assert_allclose(np.asarray(info["tip_track_uv"]), first, atol=1e-6)
    moved, _ = det.detect(params, frame, dconf)
    np.testing.assert_allclose(np.asarray(info["tip_detect_uv"]), np.asarray(moved), atol=1e-4)  # the raw detection
    # threshold 0: every detection is taken
    env0 = image_obs.ImageObservationWrapper(
        env.env, image_obs.ImageObsConfig(fluoro=CLEAN, tip="detector", conf_threshold=0.0), detector=(params, dconf))
    _, info0 = jax.jit(lambda st, inf, f: env0._observe(st, inf, f, first=False))(s, s_info, frame)
    new, _ = det.detect(params, frame, dconf)
    np.testing.assert_allclose(np.asarray(info0["tip_track_uv"]), np.asarray(new), atol=1e-4)


def tiny_config(**kw):
    return TrainConfig(
        lstm_hidden=16, hidden_layers=(32,), num_envs=2, unroll_length=4, batch_size=4, episode_length=30,
        replay_capacity_episodes=4, update_to_data=0.25, learning_starts_env_steps=0,
        random_actions_env_steps=8, unrolls_per_chunk=2, image_features=8, image_channels=CHANNELS,
        normalize_observations=True, reset_mode="unroll", devices=1, **kw)


def test_trainer_updates_on_image_observations(clean_env, tmp_path):
    """SAC + LSTM on [state, frame] observations, end to end: collection renders frames into
    the replay, updates train the encoder with the critic loss ("trained") or only its head
    ("frozen": the trunk stays the pre-trained detector's), and the policy exports and reloads."""
    env = clean_env
    dconf = det.DetectorConfig(channels=CHANNELS, fluoro=CLEAN)
    det_params = det.init_params(dconf, jax.random.PRNGKey(3))
    det.save_detector(tmp_path / "det", det_params, dconf)
    cfg = tiny_config(image_encoder="trained", image_encoder_init=str(tmp_path / "det"))
    trainer = make_train(env, cfg)
    nc = trainer.network_config
    assert nc.image_shape == (32, 32) and nc.state_size == 16 and nc.input_size == 16 + 8
    assert not nc.image_trunk_frozen
    state = trainer.init(jax.random.PRNGKey(0))
    trunk0 = jax.device_get(state.agent.params["embedder"]["image"]["params"]["trunk"])
    jax.tree.map(np.testing.assert_array_equal, trunk0, jax.device_get(det_params["trunk"]))  # initialised from it
    state, m = trainer.chunk(state)
    m = jax.device_get(m)
    assert int(state.grad_steps) == 2 * 2 and int(m["updated_unrolls"]) == 2
    assert np.isfinite(m["critic_loss"]) and np.isfinite(m["actor_loss"])
    # the replay holds the rendered frames (pixels in [0, 1], varying), unnormalised statistics for them
    obs = np.asarray(state.replay.data["obs"][: int(state.replay.size)])
    frames = obs[..., 16:]
    assert np.all(np.isfinite(obs))  # (random-action collection: no NaN reaches a frame)
    assert frames.min() >= 0.0 and frames.max() <= 1.0 and frames.std() > 0.01
    np.testing.assert_allclose(np.asarray(state.obs_norm.mean[16:]), 0.0)
    np.testing.assert_allclose(np.asarray(state.obs_norm.std[16:]), 1.0, rtol=1e-6)
    assert np.any(np.asarray(state.obs_norm.mean[:16]) != 0.0)
    trunk1 = jax.device_get(state.agent.params["embedder"]["image"]["params"]["trunk"])
    moved = [float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(trunk0), jax.tree.leaves(trunk1))]
    assert max(moved) > 0.0  # "trained": the critic loss reaches the trunk

    # "frozen": the same state, trunk reset to the detector's; the update half of a chunk only
    frozen = make_train(env, tiny_config(image_encoder="frozen", image_encoder_init=str(tmp_path / "det")))
    assert frozen.network_config.image_trunk_frozen
    # (fresh optimiser moments: the "trained" run's momentum would keep moving the trunk)
    agent_f = _with_trunk(state.agent, det_params["trunk"])
    agent_f = agent_f.replace(critic_opt=jax.tree.map(jnp.zeros_like, agent_f.critic_opt))
    state_f = state.replace(agent=agent_f)
    head0 = jax.device_get(state_f.agent.params["embedder"]["image"]["params"]["proj"])
    state_f, mf = frozen.update(state_f)
    assert np.isfinite(float(mf["critic_loss"]))
    img = jax.device_get(state_f.agent.params["embedder"]["image"]["params"])
    jax.tree.map(np.testing.assert_array_equal, img["trunk"], jax.device_get(det_params["trunk"]))
    assert any(np.abs(a - b).max() > 0 for a, b in zip(jax.tree.leaves(head0), jax.tree.leaves(img["proj"])))

    # the exported policy reads the same flat [state, frame] observation
    out = policy_lib.export_policy(state_f, tmp_path / "policy", trainer=frozen)
    pol = policy_lib.load_policy(out)
    o = obs[:2, 0]
    carry = pol.initial_carry(2)
    a, _ = pol.act(jnp.asarray(o), carry)
    _, a_ref = frozen.policy_step(state_f.agent.params, state_f.obs_norm, frozen.networks.initial_carry((2,)),
                                  jnp.asarray(o), jnp.ones((2,)))
    np.testing.assert_allclose(np.asarray(a), np.asarray(a_ref), atol=1e-5)
