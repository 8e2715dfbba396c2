"""The wire's start rotation per anatomy (`endojax.env.start_pose`).

Before it, every episode on 16 of 80 generated arches failed at its first step (the J-tip's rest shape
reached through the descending aorta's wall), e.g. on the quick generalisation bank's first arch, for
every method alike.
"""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from endojax import evaluation as E
from endojax.anatomy.arch import default_arch, make_arch
from endojax.anatomy.vessel import Branch, Target, VesselTree
from endojax.env import start_pose
from endojax.env.navigation import make_env


def test_candidates_start_at_zero_and_widen_both_ways():
    c = start_pose.candidate_rotations()
    assert c.shape == (start_pose.N_CANDIDATES,) and c[0] == 0.0
    assert len(np.unique(np.round(np.mod(c, 2 * np.pi), 9))) == len(c)  # every direction once
    assert np.all(np.diff(np.abs(c)) >= -1e-12) and np.isclose(np.abs(c).max(), np.pi)


@pytest.fixture(scope="module")
def held_out_env(quick_preset_exact_lumen):
    """The quick preset's env on its held-out bank, with the analytic lumen the full experiments use."""
    preset = quick_preset_exact_lumen
    bank, _ = E.held_out_bank(preset)
    return E.experiment_env(preset, bank)


def test_a_start_through_the_wall_is_turned_and_clears_it(held_out_env):
    env = held_out_env
    tree = env.anatomy(0)
    qpos = start_pose.start_qpos(env.physics, env.config.initial_insertion_mm)
    pen = lambda r: start_pose.start_penetration_mm(env.physics, env.sdf_fn(tree), tree.insertion_point_mm,
                                                    tree.insertion_dir, qpos, [r])[0]
    assert pen(0.0) > 1.0  # rotation 0: the J-tip's surface over 1 mm past the wall (the failure threshold)
    turn = float(env.start_rotation_rad[0])
    assert turn != 0.0 and pen(turn) <= -start_pose.START_CLEARANCE_MM
    # the nearest clear candidate: every candidate tried before it is closer to the wall than the margin
    cand = start_pose.candidate_rotations()
    k = int(np.argmin(np.abs(cand - turn)))
    assert all(pen(r) > -start_pose.START_CLEARANCE_MM for r in cand[:k])
    # the default arch keeps its start (rotation 0 is inside there)
    assert make_env(default_arch(), n_body=4, n_tip=3).start_rotation_rad.tolist() == [0.0]


def test_no_episode_on_the_held_out_bank_fails_at_its_first_step(held_out_env):
    """The physics' own verdict: reset and one zero-action step on both held-out arches (before the start
    rotation, all of arch 0's episodes failed here with 2.0 mm penetration)."""
    env = held_out_env
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    state = jax.jit(jax.vmap(env.reset))(keys)
    anatomy = np.asarray(state.info["anatomy"])
    assert set(anatomy.tolist()) == {0, 1}
    np.testing.assert_allclose(np.asarray(state.pipeline_state.qpos)[:, _rotate_q(env)],
                               np.asarray(env.start_rotation_rad)[anatomy], atol=1e-6)
    state = jax.jit(jax.vmap(env.step))(state, jnp.zeros((8, 2)))
    assert not np.asarray(state.metrics["failure"]).any(), np.asarray(state.metrics["penetration_max_mm"])


def _rotate_q(env):
    import mujoco

    from endojax.sim import guidewire as gw

    mj = env.physics.mj_model
    return int(mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, gw.ROTATE_JOINT)])


def test_an_anatomy_no_rotation_can_start_in_is_refused():
    y = np.linspace(0.0, 120.0, 25)
    narrow = VesselTree.from_branches([Branch("tube", np.stack([0 * y, y, 0 * y], 1), np.full(25, 2.0))],
                                      [Target("goal", "tube", 40.0)])
    with pytest.raises(ValueError, match="at every rotation"):  # a J of 12 mm radius in a 2 mm tube
        make_env(narrow, targets=("goal",), n_body=3, n_tip=2, length_mm=150.0)


def test_train_random_arch_preset_wire_reaches_its_whole_bank(train_bank):
    """train.py's gpu-random-arch preset was refused at construction (its 64-arch bank has a 231 mm target
    path, past the 250 mm default wire's reach). Its env kwargs, with the bank's longest-path arch alone
    (building all 64 arches and their starts takes ~30 s on CPU)."""
    configs, kw = train_bank
    assert len(configs) == 64
    longest = max(configs, key=lambda c: float(np.max(np.asarray(make_arch(c).target_path_len_mm))))
    with pytest.raises(ValueError, match="shorter than the longest target path"):
        make_env(make_arch(longest), **{**kw, "length_mm": 250.0})
    env = make_env(make_arch(longest), **kw)
    assert env.wire.length_mm == 260.0 and float(np.max(np.asarray(env.tree.target_path_len_mm))) > 230.0
