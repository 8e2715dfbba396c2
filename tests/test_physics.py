"""The MJX physics step: chain kinematics, agreement with MuJoCo, readouts, actuation limits, batched stability."""

import dataclasses
import importlib.util
import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from endojax.sim import guidewire as gw, physics


def _segment_sdf(p, a, b, r):
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def bent_tube_sdf(p, prm):
    """Closed tube along +x from -back to d1 (the introducer is its part behind the origin), a torus section of
    centreline radius bend_radius turning towards +y by bend_angle, then a closed leg of length d2 [mm]."""
    x, y = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0])
    start = prm["d1"] * x
    leg1 = _segment_sdf(p, -prm["back"] * x, start, prm["radius"])
    centre = start + prm["bend_radius"] * y
    rel = p - centre
    ang = jnp.clip(jnp.arctan2(jnp.sum(rel * x, -1), -jnp.sum(rel * y, -1)), 0.0, prm["bend_angle"])
    arc = centre + prm["bend_radius"] * (jnp.sin(ang)[..., None] * x - jnp.cos(ang)[..., None] * y)
    torus = jnp.linalg.norm(p - arc, axis=-1) - prm["radius"]
    phi = prm["bend_angle"]
    end = centre + prm["bend_radius"] * (jnp.sin(phi) * x - jnp.cos(phi) * y)
    leg2 = _segment_sdf(p, end, end + prm["d2"] * (jnp.cos(phi) * x + jnp.sin(phi) * y), prm["radius"])
    return jnp.minimum(jnp.minimum(leg1, torus), leg2)


def lumen(back=75.0, d1=30.0, bend_radius=15.0, bend_angle=0.0, d2=0.0, radius=2.0):
    return {k: jnp.float32(v) for k, v in dict(back=back, d1=d1, bend_radius=bend_radius, bend_angle=bend_angle,
                                                 d2=d2, radius=radius).items()}


FREE = lumen(back=200.0, d1=200.0, radius=500.0)  # so wide that the wall never engages: free space
BEND = lumen(d1=20.0, bend_angle=math.pi / 2, d2=20.0)

CFG = gw.GuidewireConfig(length_mm=60.0, n_body=4, n_tip=6, body_growth=1.0)
PHYS = physics.make_physics(CFG)
FLEXIBLE = physics.make_physics(dataclasses.replace(CFG, body_stiffness_scale=0.05, tip_stiffness_scale=0.02)).model
CHUNK = 50


@jax.jit
def _chunk(m, d, ctrl, prm):
    return PHYS.substeps(m, d, ctrl, CHUNK, sdf_fn=lambda p: bent_tube_sdf(p, prm))


@jax.jit
def _readout(m, d, prm):
    return PHYS.readout(m, d, sdf_fn=lambda p: bent_tube_sdf(p, prm))


# vmapped over environments (data and ctrl), one model and lumen for all
_batch_chunk = jax.jit(jax.vmap(lambda m, d, u, prm: PHYS.substeps(m, d, u, CHUNK, sdf_fn=lambda p: bent_tube_sdf(p, prm)),
                                in_axes=(None, 0, 0, None)))


@pytest.mark.parametrize("joint", ["ball", "hinge"])
def test_chain_kinematics_matches_mjx(joint):
    c = gw.GuidewireConfig(length_mm=40.0, n_body=2, n_tip=3, tip_length_mm=9.0, j_angle_rad=0.5, joint=joint)
    mj_model, model = physics.load_model(c, (1.0, 2.0, 3.0), (0.3, -0.5, 0.8))
    d = mjx.make_data(model)
    q = jnp.asarray(mj_model.qpos0) + jnp.asarray(np.random.default_rng(1).normal(size=mj_model.nq) * 0.3,
                                                  jnp.float32)
    d = d.replace(qpos=q)  # includes unnormalised ball quaternions, which both must normalise
    a = jax.jit(mjx.kinematics)(model, d)
    b = jax.jit(lambda m, d: physics.chain_kinematics(m, d, joint))(model, d)
    for f in ("qpos", "xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat",
              "site_xpos", "site_xmat"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), atol=2e-5, err_msg=f)


def test_mjx_step_matches_mujoco_in_free_space():
    """Our composed step (scan kinematics, implicit-consistent solve) against MuJoCo's own implicitfast step."""
    m = PHYS.model
    d = PHYS.init(m, inserted_mm=30.0)  # part of the J-tip is relaxed, part straight: it moves
    ctrl = jnp.array([10.0, 1.0])
    d, st = _chunk(m, d, ctrl, FREE)
    assert bool(st.ok) and float(st.wall_force_max_un) == 0.0

    mj = PHYS.mj_model
    ref = mujoco.MjData(mj)
    start = PHYS.init(m, inserted_mm=30.0)
    ref.qpos[:] = np.asarray(start.qpos)
    ref.act[:] = np.asarray(start.act)  # the hold drive's reference positions
    ref.ctrl[:] = np.tile(np.asarray(ctrl), mj.nu // 2)  # the hold drive's position servos get the same command
    for _ in range(CHUNK):
        mujoco.mj_step(mj, ref)
    assert ref.ncon == 0
    w = _readout(m, d, FREE)
    tip = ref.site_xpos[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE)]
    # float32 against MuJoCo's float64: the stiff joints amplify rounding to ~0.03 mm over these 50 steps (in
    # float64 the two agree to 1e-8)
    np.testing.assert_allclose(np.asarray(w.tip_mm), tip, atol=0.05)
    np.testing.assert_allclose(np.asarray(d.qpos[:2]), ref.qpos[:2], atol=1e-3)
    np.testing.assert_allclose(np.asarray(d.qvel[:2]), ref.qvel[:2], rtol=1e-3, atol=1e-2)


def test_init_and_readout():
    m = PHYS.model
    rest = _readout(m, PHYS.init(m, inserted_mm=CFG.length_mm), FREE)  # fully inserted: the J at rest
    mj = PHYS.mj_model
    ref = mujoco.MjData(mj)
    ref.qpos[0] = ref.act[0] = CFG.length_mm
    mujoco.mj_forward(mj, ref)
    np.testing.assert_allclose(rest.tip_mm, ref.site_xpos[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, "tip")],
                               atol=1e-4)
    straight = _readout(m, PHYS.init(m, inserted_mm=0.0, rotation_rad=0.3), FREE)
    np.testing.assert_allclose(straight.tip_mm[0], 0.0, atol=0.05)  # the tip at the insertion point...
    assert float(jnp.linalg.norm(straight.tip_mm[1:])) < 0.2  # ...straight in the introducer (1% of the bend)
    assert float(straight.rotation_rad) == pytest.approx(0.3)
    for w, s in ((rest, CFG.length_mm), (straight, 0.0)):
        assert w.tracking_mm.shape == (3, 3) and w.points_mm.shape == (CFG.n_segments + 1, 3)
        np.testing.assert_allclose(w.tracking_mm[0], w.tip_mm, atol=1e-5)
        np.testing.assert_allclose(w.points_mm[-1], w.tip_mm, atol=1e-5)
        # tracking points 2 mm apart along the wire (a chord across a bent joint is up to 0.5% shorter)
        np.testing.assert_allclose(jnp.linalg.norm(jnp.diff(w.tracking_mm, axis=0), axis=1), 2.0, atol=0.02)
        assert float(w.inserted_mm) == pytest.approx(s, abs=1e-5)
        assert float(w.wire_length_mm) == pytest.approx(CFG.length_mm, rel=1e-5)
        assert bool(w.finite) and float(w.penetration_max_mm) < -100.0
        assert float(jnp.linalg.norm(w.tip_dir)) == pytest.approx(1.0, abs=1e-5)


def test_insertion_is_clamped_and_rotation_turns_the_j():
    m = PHYS.model
    d = PHYS.init(m, inserted_mm=1.0)
    for _ in range(2):
        d, _ = _chunk(m, d, jnp.array([-35.0, 0.0]), FREE)
    assert -0.01 < float(_readout(m, d, FREE).inserted_mm) < 0.01  # stops at zero
    d = PHYS.init(m, inserted_mm=CFG.length_mm - 1.0)
    for _ in range(2):
        d, _ = _chunk(m, d, jnp.array([35.0, 0.0]), FREE)
    assert CFG.length_mm - 0.01 < float(_readout(m, d, FREE).inserted_mm) < CFG.length_mm + 0.05  # stops at L
    # beyond the limit the command saturates: 100 mm/s acts as 35 mm/s
    d = PHYS.init(m, inserted_mm=10.0)
    d, _ = _chunk(m, d, jnp.array([100.0, 0.0]), FREE)
    moved = float(_readout(m, d, FREE).inserted_mm) - 10.0
    assert moved == pytest.approx(35.0 * CHUNK * CFG.timestep_s, rel=0.05)
    # rotation: the drive turns the whole J about the insertion axis (+x)
    d = PHYS.init(m, inserted_mm=CFG.length_mm)
    w0 = _readout(m, d, FREE)
    n = int(round(0.5 / (CHUNK * CFG.timestep_s)))
    for _ in range(n):
        d, _ = _chunk(m, d, jnp.array([0.0, 3.14]), FREE)
    w1 = _readout(m, d, FREE)
    angle = float(w1.rotation_rad)
    assert angle == pytest.approx(3.14 * n * CHUNK * CFG.timestep_s, rel=0.02)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    np.testing.assert_allclose(np.asarray(w1.tip_mm), rot @ np.asarray(w0.tip_mm), atol=0.05)


@pytest.mark.parametrize("model", [PHYS.model, FLEXIBLE], ids=["solid-nitinol", "flexible"])
def test_random_actuation_in_a_batch_is_stable_and_inside(model):
    """16 environments x 300 steps of random piecewise-constant [v, omega] in the bent 2 mm tube."""
    n_env, n_chunks = 16, 6
    key = jax.random.PRNGKey(0)
    # all start in the introducer part of the tube (a relaxed J, 8 mm wide, would not fit a 2 mm tube), with
    # the J turned to random planes
    d = jax.vmap(lambda a: PHYS.init(model, inserted_mm=0.0, rotation_rad=a))(
        jax.random.uniform(key, (n_env,), minval=-math.pi, maxval=math.pi))
    limits = jnp.array([CFG.v_insert_max_mm_s, CFG.omega_max_rad_s])
    worst = -np.inf
    for i in range(n_chunks):
        u = jax.random.uniform(jax.random.fold_in(key, i), (n_env, 2), minval=-1.0, maxval=1.0) * limits
        u = u.at[:, 0].add(15.0)  # drift forward, so the wires reach the bend
        d, st = _batch_chunk(model, d, u, BEND)
        assert np.all(np.asarray(st.finite)), f"non-finite state in chunk {i}"
        assert not np.any(np.asarray(st.outside)), f"a wire left the lumen in chunk {i}"
        worst = max(worst, float(jnp.max(st.penetration_max_mm)))
    assert worst <= 0.25 * 0.5 * CFG.tip_diameter_mm
    assert np.all(np.isfinite(np.asarray(d.qpos)))


def test_wire_levered_over_the_introducer_mouth_stays_inside():
    """The GPU stress run's failures (issue 3; benchmarks/raw/env_failure_diagnosis_cpu_2026-12-13.txt).

    experiments/bench_env.py's stress protocol (default arch, 10-segment wire, forward-biased random actions from
    reset), its seed 105 and 16 of its 64 environments, the first 7 of which failed within 24 control steps with
    the earlier contact slots (one per half of each body segment): the 37 mm body segment behind the J levered
    over the introducer's mouth, its slot lost the rim for a step, and the drive pushed it 1 mm into the
    introducer's wall (docs/physics.md, "The stress run's 0.17%"). With the slots at the segment's two deepest
    local maxima, kept from step to step, none fails.
    """
    from endojax.anatomy.arch import default_arch
    from endojax.env.navigation import make_env

    # the environment, batch and jitted functions of tests/test_navigation_env.py's arch_env: one compile for both
    env = make_env(default_arch(), targets=("lcca",), max_steps=1000, n_body=6, n_tip=4, length_mm=250.0)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    envs, steps = np.array([14, 60, 36, 40, 58, 42, 32, 0, 1, 2, 3, 4, 5, 6, 7, 8]), 24
    rng = jax.random.PRNGKey(105)
    k0, rng = jax.random.split(rng)
    state = reset(jax.random.split(k0, len(envs)))
    worst = -np.inf
    for t in range(steps):  # bench_env.make_rollout's actions for its batch of 64
        rng, ka, _ = jax.random.split(rng, 3)
        a = jax.random.uniform(ka, (64, 2), minval=-1.0, maxval=1.0)
        state = step(state, a.at[:, 0].set(jnp.abs(a[:, 0]) * 0.8 + 0.2)[envs])
        failed = np.asarray(state.metrics["failure"])
        assert not np.any(failed), f"step {t}: environments {envs[failed > 0].tolist()} failed"
        worst = max(worst, float(jnp.max(state.metrics["penetration_max_mm"])))
    assert worst < 0.75


def test_nan_in_one_environment_stays_there():
    n_env, bad = 16, 5  # the random-actuation test's batch: one compiled chunk for both
    d0 = jax.vmap(lambda a: PHYS.init(PHYS.model, rotation_rad=a))(jnp.linspace(0.0, 3.0, n_env))
    u = jnp.tile(jnp.array([20.0, 1.0]), (n_env, 1))
    clean, st_clean = _batch_chunk(PHYS.model, d0, u, BEND)
    poisoned = d0.replace(qpos=d0.qpos.at[bad, 3].set(jnp.nan))
    dirty, st_dirty = _batch_chunk(PHYS.model, poisoned, u, BEND)
    ok = np.arange(n_env) != bad
    np.testing.assert_array_equal(np.asarray(dirty.qpos)[ok], np.asarray(clean.qpos)[ok])
    np.testing.assert_array_equal(np.asarray(dirty.qvel)[ok], np.asarray(clean.qvel)[ok])
    finite = np.asarray(st_dirty.finite)
    assert not finite[bad] and np.all(finite[ok]) and np.all(np.asarray(st_clean.finite))
    assert not bool(st_dirty.ok[bad]) and np.all(np.asarray(st_dirty.ok)[ok])


def test_model_helpers():
    m = PHYS.model
    p0, d0 = jnp.array([5.0, -3.0, 2.0]), jnp.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    moved = physics.set_insertion(m, CFG, p0, d0)
    _, direct = physics.load_model(CFG, np.asarray(p0), np.asarray(d0))
    data = PHYS.init(m, inserted_mm=20.0)
    np.testing.assert_allclose(_readout(moved, data, FREE).points_mm, _readout(direct, data, FREE).points_mm,
                               atol=1e-4)
    s = physics.scale_stiffness(m, 2.0)
    np.testing.assert_allclose(s.jnt_stiffness[2:], 2 * m.jnt_stiffness[2:], rtol=1e-6)
    np.testing.assert_allclose(s.dof_armature[2:], 2 * m.dof_armature[2:], rtol=1e-6)
    np.testing.assert_allclose(s.dof_damping[2:], 2 * m.dof_damping[2:], rtol=1e-6)
    np.testing.assert_allclose(s.dof_armature[:2], m.dof_armature[:2])  # the drive is not a bending joint
    np.testing.assert_allclose(physics.set_friction(m, 0.3).pair_friction[:, :2], 0.3, rtol=1e-6)
    np.testing.assert_allclose(physics.set_friction(m, 0.0).pair_friction[:, :2], gw.MIN_FRICTION, rtol=1e-6)
    with pytest.raises(ValueError, match="sdf_fn"):
        PHYS.step(m, data, jnp.zeros(2))  # a wire with wall contact needs a lumen
    with pytest.raises(ValueError, match="kinematics"):
        physics.make_physics(CFG, kinematics="fast")


def test_importing_the_env_and_the_trainer_prints_no_warp_noise():
    """MJX prints "Failed to import warp" on import without the optional Warp backend; endojax.sim imports
    MJX first with that print captured, also where brax (which imports MJX) comes in through endojax.env or
    endojax.agents. Only MJX's own import is captured, and only its stdout (stderr's warnings still show)."""
    if importlib.util.find_spec("warp") is not None:
        pytest.skip("Warp is installed: MJX has nothing to complain about, and nothing is captured")
    raw = subprocess.run([sys.executable, "-c", "import mujoco.mjx"], capture_output=True, text=True, timeout=120)
    if "Failed to import warp" not in raw.stdout:
        pytest.skip("this MJX prints nothing without Warp: nothing to capture")
    # MJX must already be loaded (quietly) by the endojax import, and stdout must work again after it
    probe = "import sys; print('mjx loaded', 'mujoco.mjx' in sys.modules)"
    for first in ("endojax.env.navigation", "endojax.agents"):  # the two ways in that bring brax
        out = subprocess.run([sys.executable, "-c", f"import {first}; {probe}"], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 0, out.stderr
        assert "warp" not in out.stdout.lower() and out.stdout.strip() == "mjx loaded True", (first, out.stdout)
