"""NavigationEnv: reward and termination, failure isolation, Brax compatibility, stability.

Short wires (10 segments in the arch, 5 in the straight tube, where the reward and termination logic does
not depend on the wire) keep the MJX compiles on CPU short.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.anatomy.arch import default_arch
from endojax.anatomy.vessel import Branch, Target, VesselTree
from endojax.env.navigation import NavigationConfig, NavigationEnv, make_env

WIRE = dict(n_body=6, n_tip=4, length_mm=250.0)
# The tube env is the one tests/test_image_obs.py wraps (same tree, wire and limits), so its reset compiles once.
TUBE_WIRE = dict(n_body=3, n_tip=2, length_mm=150.0)


def tube_tree():
    """A straight 8 mm-radius tube along +y with a target 40 mm in."""
    y = np.linspace(0.0, 120.0, 25)
    pts = np.stack([0 * y, y, 0 * y], 1)
    return VesselTree.from_branches([Branch("tube", pts, np.full(25, 8.0))], [Target("goal", "tube", 40.0)])


@pytest.fixture(scope="module")
def tube_env():
    env = make_env(tube_tree(), targets=("goal",), max_steps=30, j_tip=False, initial_insertion_mm=5.0, **TUBE_WIRE)
    return env, jax.jit(env.reset), jax.jit(env.step)


# One batch size for every test of the arch env: its vmapped reset and step compile once.
ARCH_BATCH = 16


@pytest.fixture(scope="module")
def arch_env():
    env = make_env(default_arch(), targets=("lcca",), max_steps=1000, **WIRE)
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def test_reaching_target_rewards_once_and_ends(tube_env):
    env, reset, step = tube_env
    state = reset(jax.random.PRNGKey(0))
    assert state.obs.shape == (env.observation_size,)
    initial = float(state.info["remaining_mm"])
    rewards, dones = [], []
    for _ in range(40):
        state = step(state, jnp.array([1.0, 0.0]))
        rewards.append(float(state.reward))
        dones.append(float(state.done))
        if state.done:
            break
    cfg = env.config
    assert dones[-1] == 1.0 and sum(dones) == 1.0
    assert float(state.metrics["success"]) == 1.0 and float(state.metrics["failure"]) == 0.0
    n = len(rewards)
    # ~30 mm to the 5 mm reach sphere: at most 35 mm/s / 7.5 Hz = 4.67 mm a frame, so >= 6 frames;
    # the 0.2 N drive limit may make it slower (7 frames measured, with this wire and the 10-segment one alike),
    # and it must not stall.
    assert 6 <= n <= 25
    final = float(state.info["remaining_mm"])
    path_total = sum(rewards) - cfg.w_target - n * cfg.w_step
    assert path_total == pytest.approx(cfg.w_path * (initial - final), abs=1e-4)
    # Only the last step carries the sparse reward.
    assert rewards[-1] > cfg.w_target * 0.9 and max(rewards[:-1]) < 0.2 * cfg.w_target
    assert float(state.metrics["path_ratio"]) == pytest.approx(1 - final / initial, abs=1e-5)
    assert float(state.metrics["return"]) == pytest.approx(sum(rewards), abs=1e-4)


def test_truncation_at_step_limit(tube_env):
    env, reset, step = tube_env
    state = reset(jax.random.PRNGKey(1))
    for k in range(env.config.max_steps):
        state = step(state, jnp.array([0.0, 0.5]))  # rotate in place: never arrives
        if state.done:
            break
    assert k + 1 == env.config.max_steps
    assert float(state.info["truncation"]) == 1.0 and float(state.metrics["success"]) == 0.0


def test_retraction_stops_at_the_initial_insertion(tube_env):
    """A short push then full retraction: the frame's travel is cut at initial_insertion_mm (a guard that only
    zeroed v once the wire was at the limit let this frame retract ~3 mm past it)."""
    env, reset, step = tube_env
    state = step(reset(jax.random.PRNGKey(4)), jnp.array([0.3, 0.0]))
    pushed = float(state.metrics["inserted_mm"])
    assert pushed > env.config.initial_insertion_mm + 0.5
    for _ in range(2):
        state = step(state, jnp.array([-1.0, 0.0]))
        assert float(state.metrics["inserted_mm"]) == pytest.approx(env.config.initial_insertion_mm, abs=0.05)


def test_injected_nan_ends_only_that_episode(arch_env):
    env, reset, step = arch_env
    state = reset(jax.random.split(jax.random.PRNGKey(2), ARCH_BATCH))
    action = jnp.broadcast_to(jnp.array([1.0, 0.2]), (ARCH_BATCH, 2))
    clean = step(state, action)
    ps = state.pipeline_state
    bad = state.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[1].set(jnp.nan)))
    out = step(bad, action)
    poisoned = np.arange(ARCH_BATCH) == 1
    assert clean.done.tolist() == [0.0] * ARCH_BATCH
    assert out.done.tolist() == poisoned.astype(float).tolist()
    assert out.metrics["failure"].tolist() == poisoned.astype(float).tolist()
    assert bool(jnp.all(jnp.isfinite(out.obs))) and bool(jnp.all(jnp.isfinite(out.reward)))
    # every other episode is bit-identical to the clean step
    ok = ~poisoned
    np.testing.assert_array_equal(np.asarray(clean.obs)[ok], np.asarray(out.obs)[ok])
    np.testing.assert_array_equal(np.asarray(clean.reward)[ok], np.asarray(out.reward)[ok])
    np.testing.assert_array_equal(np.asarray(clean.pipeline_state.qpos)[ok], np.asarray(out.pipeline_state.qpos)[ok])


def test_random_actions_keep_outputs_finite_and_failures_rarer_than_measured(arch_env):
    """16 environments x 100 control steps of forward-biased random actions, reset on done.

    A failure is a non-finite state or a capsule more than `max_penetration_mm` past the wall; the issue asks
    for none, which this wire does not meet yet. Measured on CPU (docs/physics.md, "Stability"), 64 x 100 steps
    at the default 5 ms: 4 failures (0.06%, all J-tip snaps in the LCCA, none non-finite); 22 (0.34%) with one
    contact slot per body segment, 17 (0.27%) with the earlier contacts, and 29 in the first 64 x 50 (0.9%) at
    10 ms. This test guards what holds: no
    non-finite value ever leaves the env or the physics, failures end their episode, and they stay below 0.3%
    of steps. Reuses the fixture's compiled step (no second MJX compile).

    Sample size: 1600 env steps (was 32 x 100; the run time is linear in the batch). All 100 steps are kept,
    since the failures happen deep in the arch (LCCA), which the wire reaches only late in the run. The bound
    is the same 0.3%, i.e. at most 4 failures in 1600: at the measured 0.06% about 1 is expected (2 with this
    seed), while the earlier contact models (0.27%, 0.34%: 4.3 and 5.4 expected) would fail it about as often
    as they failed the 3200-step version (Poisson: 43% and 63% here, 37% and 65% there), and the 10 ms one
    (0.9%, 14 expected) always.
    """
    env, reset, step = arch_env
    batch, steps = ARCH_BATCH, 100
    select = jax.jit(lambda d, f, n: jax.tree_util.tree_map(
        lambda a, b: jnp.where(d.reshape((-1,) + (1,) * (b.ndim - 1)), a, b), f, n))
    key = jax.random.PRNGKey(3)
    state = reset(jax.random.split(key, batch))
    failures, nonfinite, finite, deepest = 0.0, 0.0, True, -np.inf
    for t in range(steps):
        key, ka, kr = jax.random.split(key, 3)
        a = jax.random.uniform(ka, (batch, 2), minval=-1.0, maxval=1.0)
        a = a.at[:, 0].set(jnp.abs(a[:, 0]))  # push forward: the hard case for the wall
        state = step(state, a)
        failed = state.metrics["failure"]
        failures += float(failed.sum())
        nonfinite += float(state.metrics["failure_nonfinite"].sum())
        assert bool(jnp.all(state.done >= failed))  # a failure always ends its episode
        deepest = max(deepest, float(state.metrics["penetration_max_mm"].max()))
        finite &= bool(jnp.all(jnp.isfinite(state.obs)) & jnp.all(jnp.isfinite(state.reward)))
        finite &= all(bool(jnp.all(jnp.isfinite(v))) for v in state.metrics.values())
        if bool(jnp.any(state.done)):  # (a reset is several physics steps: only when an episode ended)
            state = select(state.done.astype(bool), reset(jax.random.split(kr, batch)), state)
    assert finite and nonfinite == 0
    assert failures / (batch * steps) < 0.003, failures
    # the penetration metric only counts steps that did not fail: never past the failure threshold
    assert deepest <= env.config.max_penetration_mm, deepest


def test_brax_training_wrappers_run(tube_env):
    from brax.envs.wrappers import training

    env, _, _ = tube_env
    wrapped = training.wrap(env, episode_length=20)
    reset = jax.jit(wrapped.reset)
    step = jax.jit(wrapped.step)
    state = reset(jax.random.split(jax.random.PRNGKey(4), 3))
    for _ in range(3):
        state = step(state, jnp.ones((3, 2)) * jnp.array([1.0, 0.0]))
    assert state.obs.shape == (3, env.observation_size)
    assert bool(jnp.all(jnp.isfinite(state.obs)))


def test_bad_target_and_short_wire_refused():
    with pytest.raises(ValueError, match="unknown \\['nope'\\]"):
        make_env(default_arch(), targets=("nope",), **WIRE)
    with pytest.raises(ValueError, match="shorter than the longest target path"):
        make_env(default_arch(), n_body=6, n_tip=4, length_mm=60.0)
    # The start randomisation's extra insertion starts the tip further along: it needs no more wire (it
    # was counted, and refused compare_anatomies' held-out arches under the experiments' --env-set) ...
    reach = float(np.max(np.asarray(default_arch().target_path_len_mm))) + NavigationConfig().initial_insertion_mm
    env = make_env(default_arch(), n_body=6, n_tip=4, length_mm=reach + 1.0, initial_insertion_extra_mm=10.0)
    assert env.wire.length_mm == pytest.approx(reach + 1.0)
    # ... but a start past the wire's end is refused
    with pytest.raises(ValueError, match="is not shorter than the wire"):
        make_env(default_arch(), n_body=6, n_tip=4, length_mm=reach + 1.0, initial_insertion_extra_mm=reach)


def test_start_randomisation_varies_the_pose_only_when_asked(tube_env):
    """Start randomisation draws the rotation and extra insertion per reset key, within the ranges, and the
    drives' references start there; the defaults keep the old reset (the pose key is folded out of the reset key,
    not split from it)."""
    env = tube_env[0]
    keys = jax.random.split(jax.random.PRNGKey(3), 32)
    plain = jax.jit(jax.vmap(env.reset))(keys)
    wide = make_env(tube_tree(), targets=("goal",), max_steps=30, j_tip=False, initial_insertion_mm=5.0,
                    initial_rotation_range_rad=(-1.0, 2.0), initial_insertion_extra_mm=4.0, **TUBE_WIRE)
    varied = jax.jit(jax.vmap(wide.reset))(keys)
    q = np.asarray(varied.pipeline_state.qpos)
    ins, rot = q[:, 0], q[:, 1]  # the slide then the hinge of the proximal body (sim/physics.py)
    assert np.all((rot >= -1.0) & (rot <= 2.0)) and np.ptp(rot) > 2.0  # 32 draws cover most of the range
    assert np.all((ins >= 5.0) & (ins <= 9.0)) and np.ptp(ins) > 2.5
    np.testing.assert_allclose(np.asarray(varied.metrics["inserted_mm"]), ins, atol=1e-4)
    assert wide.wire.drive == "hold"  # the position servos' references (activations) are the start pose
    np.testing.assert_allclose(np.asarray(varied.pipeline_state.act), q[:, :2], atol=1e-6)
    q0 = np.asarray(plain.pipeline_state.qpos)
    assert np.all(q0[:, 0] == 5.0) and np.all(q0[:, 1] == 0.0)
    # the rest of the reset (targets, randomisation keys) is the plain env's
    for k in ("target", "stiffness_scale", "friction"):
        np.testing.assert_array_equal(np.asarray(varied.info[k]), np.asarray(plain.info[k]))
    np.testing.assert_array_equal(np.asarray(varied.info["rng"]), np.asarray(plain.info["rng"]))
    with pytest.raises(ValueError, match="start randomisation"):
        make_env(tube_tree(), targets=("goal",), initial_rotation_range_rad=(1.0, 0.0), **TUBE_WIRE)
