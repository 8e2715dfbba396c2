"""The guidewire MJCF: structure, Euler-Bernoulli stiffness, J-tip rest shape, tendon length.

The mechanics are checked on the compiled model with MuJoCo's C engine (fast, no JAX compile); that the MJX step
of endojax.sim.physics reproduces MuJoCo's dynamics is checked in test_physics.py.
"""

import math

import mujoco
import numpy as np
import pytest
from mujoco import mjx

from endojax.sim import guidewire as gw

# A short wire: 4 body segments of 11.2 mm and 6 tip segments over the J arc (15.2 mm).
SHORT = dict(length_mm=60.0, n_body=4, n_tip=6, body_growth=1.0)


def compile_model(config, **pose):
    return mujoco.MjModel.from_xml_string(gw.build_mjcf(config, **pose))


def straighten(model, config, data):
    """Set every bending joint to undo its J rest bend (a straight wire)."""
    theta = gw.rest_angles(config)
    for i in range(1, config.n_segments):
        adr = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, gw.joint_name(i))]
        data.qpos[adr:adr + 4] = (math.cos(-theta[i - 1] / 2), 0.0, 0.0, math.sin(-theta[i - 1] / 2))


def settle(model, data, n):
    for _ in range(n):
        mujoco.mj_step(model, data)


@pytest.mark.parametrize("joint", ["ball", "hinge"])
def test_mjcf_compiles_and_puts_on_device(joint):
    c = gw.GuidewireConfig(**SHORT, joint=joint)
    m = compile_model(c)
    n = c.n_segments
    assert m.nbody == n + 1 and m.ngeom == n + 1  # world + segments; capsules + wall proxy
    assert m.nv == 2 + (3 if joint == "ball" else 2) * (n - 1)
    # contact slots: none for segment 0 (on the drive axis), body_contact_slots per other body segment,
    # tip_contact_slots per tip segment
    assert m.npair == (c.n_body - 1) * c.body_contact_slots + c.n_tip * c.tip_contact_slots
    assert m.nu == 4 and m.na == 2 and m.ntendon == 1  # hold drive: velocity + position servo per joint
    assert m.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    assert np.all(m.geom_contype == 0) and np.all(m.geom_conaffinity == 0)  # only the explicit pairs collide
    np.testing.assert_allclose(m.pair_friction[:, 0], c.friction)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-35.0, 35.0], [-3.14, 3.14]] * 2)
    np.testing.assert_allclose(m.jnt_actfrcrange[:2], [[-2e6, 2e6], [-1e6, 1e6]])  # the drives' limits
    np.testing.assert_allclose(m.jnt_range[0], [0.0, c.length_mm])  # insertion travel
    mx = mjx.put_model(m)
    assert mx.nv == m.nv


def test_default_wire_shape():
    c = gw.GuidewireConfig()
    l = gw.segment_lengths(c)
    assert l.shape == (c.n_segments,) and math.isclose(l.sum(), c.length_mm, rel_tol=1e-12)
    assert np.all(np.diff(l[:c.n_body]) < 0)  # body segments shrink towards the tip
    np.testing.assert_allclose(l[c.n_body:], c.tip_length_mm / c.n_tip)
    assert l[c.n_body - 1] > l[c.n_body]  # the tip is finer than the body
    d = gw.segment_diameters(c)
    np.testing.assert_allclose(d[:c.n_body], 0.89)
    np.testing.assert_allclose(d[c.n_body:], 0.7)


def test_stiffness_is_euler_bernoulli():
    c = gw.GuidewireConfig(**SHORT)
    k = gw.joint_stiffness(c)
    l = gw.segment_lengths(c)
    e = c.youngs_modulus_pa
    i_body, i_tip = math.pi * 0.89 ** 4 / 64, math.pi * 0.7 ** 4 / 64
    np.testing.assert_allclose(k[0], e * i_body / l[0], rtol=1e-12)  # equal body segments: E I / l
    np.testing.assert_allclose(k[-1], e * i_tip / l[-1], rtol=1e-12)  # equal tip segments
    j = c.n_body  # joint between the last body and the first tip segment: half segments in series
    np.testing.assert_allclose(k[j - 1], 1 / (0.5 * l[j - 1] / (e * i_body) + 0.5 * l[j] / (e * i_tip)), rtol=1e-12)
    m = compile_model(c)
    np.testing.assert_allclose(m.jnt_stiffness[2:], k, rtol=1e-6)
    np.testing.assert_allclose(m.jnt_stiffness[:2], 0.0)  # the drive joints carry no spring
    # armature and damping follow the stiffness (docs/physics.md)
    np.testing.assert_allclose(m.dof_armature[2::3], c.armature_factor * k * c.timestep_s ** 2, rtol=1e-6)
    np.testing.assert_allclose(m.dof_damping[2::3], k * c.relax_time_s, rtol=1e-6)


def test_rest_angles_make_the_j():
    c = gw.GuidewireConfig(**SHORT)
    theta = gw.rest_angles(c)
    assert math.isclose(theta.sum(), 0.4 * math.pi, rel_tol=1e-9)
    np.testing.assert_allclose(theta[:c.n_body - 1], 0.0)  # the body is straight at rest
    np.testing.assert_allclose(theta[c.n_body - 1:], gw.segment_lengths(c)[-1] / 12.1, rtol=1e-9)
    assert np.all(gw.rest_angles(gw.GuidewireConfig(**SHORT, j_tip=False)) == 0.0)


def test_insertion_pose_convention():
    p0, d0 = np.array([10.0, -20.0, 30.0]), np.array([0.0, 0.6, 0.8])
    c = gw.GuidewireConfig(**SHORT, j_tip=False)
    m = compile_model(c, insertion_point=p0, insertion_dir=d0)
    d = mujoco.MjData(m)
    for s in (0.0, 25.0, 60.0):
        d.qpos[0] = s
        mujoco.mj_forward(m, d)
        tip = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE)]
        base = d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.site_name(0))]
        np.testing.assert_allclose(tip, p0 + s * d0, atol=1e-9)
        np.testing.assert_allclose(base, p0 - (c.length_mm - s) * d0, atol=1e-9)
    assert d.ncon == 0  # the wall proxy is out of reach of plain MuJoCo


def test_cantilever_deflection_matches_beam_theory():
    """Straight wire clamped at the drive, small transverse tip force: delta = F * int x^2 / EI(x) dx.

    The chain lumps each half segment's flexibility into the adjacent joint, so the clamp of the equivalent
    beam sits in the middle of the clamped first segment; the beam has the tip's E I over the tip length.
    """
    c = gw.GuidewireConfig(**SHORT, j_tip=False, gravity_mm_s2=(0.0, 0.0, 0.0))
    m = compile_model(c)
    d = mujoco.MjData(m)
    d.qpos[0] = d.act[0] = 30.0  # mid-travel: the insertion limit is inactive (act: the drive holds it)
    l = gw.segment_lengths(c)
    ei_b = c.youngs_modulus_pa * math.pi * 0.89 ** 4 / 64
    ei_t = c.youngs_modulus_pa * math.pi * 0.7 ** 4 / 64
    beam = c.length_mm - 0.5 * l[0]
    tip_len = c.tip_length_mm
    compliance = tip_len ** 3 / (3 * ei_t) + (beam ** 3 - tip_len ** 3) / (3 * ei_b)  # mm / uN
    force = 0.01 * beam / compliance  # ~1% deflection: linear regime
    expected = force * compliance

    tip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE)
    last = m.nbody - 1
    mujoco.mj_forward(m, d)
    tip0 = d.site_xpos[tip_site].copy()
    for _ in range(400):  # ~1.7 s, over 80 relaxation times
        f = np.array([0.0, force, 0.0])
        d.xfrc_applied[last, :3] = f
        d.xfrc_applied[last, 3:] = np.cross(d.site_xpos[tip_site] - d.xipos[last], f)  # force acts at the tip
        mujoco.mj_step(m, d)
    deflection = d.site_xpos[tip_site, 1] - tip0[1]
    assert deflection == pytest.approx(expected, rel=0.10)
    assert abs(d.site_xpos[tip_site, 2] - tip0[2]) < 1e-6 * beam  # in the plane of the load


def test_j_tip_relaxes_to_its_rest_curvature_within_one_control_step():
    c = gw.GuidewireConfig(**SHORT)
    m = compile_model(c)
    d = mujoco.MjData(m)
    d.qpos[0] = d.act[0] = c.length_mm  # act: the hold drive's reference
    mujoco.mj_forward(m, d)
    tip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE)
    rest_tip = d.site_xpos[tip_site].copy()
    straighten(m, c, d)
    mujoco.mj_forward(m, d)
    start = np.linalg.norm(d.site_xpos[tip_site] - rest_tip)
    assert start > 5.0  # the straight tip is far from the J
    frame_steps = int(round((1 / 7.5) / c.timestep_s))  # one fluoroscopy frame
    settle(m, d, frame_steps)
    # quasi-static: the 8 mm release has settled to within 2% by the end of the frame (relax_time_s = 30 ms)
    assert np.linalg.norm(d.site_xpos[tip_site] - rest_tip) < 0.02 * start
    settle(m, d, 4 * frame_steps)
    # circle through the joints of the J arc and the tip (they lie in the wire's x-y plane)
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.site_name(i)) for i in range(c.n_body, c.n_segments)]
    pts = np.vstack([d.site_xpos[sites], d.site_xpos[tip_site]])[:, :2]
    a = np.c_[2 * pts, np.ones(len(pts))]
    sol = np.linalg.lstsq(a, (pts ** 2).sum(1), rcond=None)[0]
    radius = math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2)
    assert radius == pytest.approx(12.1, rel=0.10)


def test_tendon_sensor_equals_arc_length():
    c = gw.GuidewireConfig(**SHORT)
    m = compile_model(c)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    sensor = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, gw.TENDON_SENSOR)]
    sites = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.site_name(i)) for i in range(c.n_segments)]
    sites.append(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE))
    for _ in range(5):
        d.qpos[:] = m.qpos0
        d.qpos[0] = rng.uniform(0, c.length_mm)
        for i in range(c.n_segments - 1):  # random bends up to ~0.5 rad per joint
            q = np.r_[1.0, rng.normal(scale=0.25, size=3)]
            d.qpos[2 + 4 * i:6 + 4 * i] = q / np.linalg.norm(q)
        mujoco.mj_forward(m, d)
        polyline = np.linalg.norm(np.diff(d.site_xpos[sites], axis=0), axis=1).sum()
        assert d.sensordata[sensor] == pytest.approx(c.length_mm, rel=0.01)
        assert d.sensordata[sensor] == pytest.approx(polyline, rel=1e-6)


@pytest.mark.parametrize("field, value, needle", [
    ("joint", "free", "ball"),
    ("n_body", 0, "n_body"),
    ("tip_length_mm", 80.0, "tip_length_mm"),
    ("condim", 2, "condim"),
    ("armature_factor", 0.0, "unstable"),
    ("solver", "PGS", "solver"),
    ("solver_tolerance", -1.0, "solver_tolerance"),
])
def test_bad_config_is_refused_with_the_field_named(field, value, needle):
    kw = dict(SHORT, **{field: value})
    if field == "armature_factor":
        kw["relax_time_s"] = 0.0
    with pytest.raises(ValueError, match=needle):
        gw.build_mjcf(gw.GuidewireConfig(**kw))


def test_solver_settings_reach_the_compiled_model():
    c = gw.GuidewireConfig(**SHORT, solver="CG", solver_iterations=5, ls_iterations=3, solver_tolerance=1e-6)
    m = compile_model(c)
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert (m.opt.iterations, m.opt.ls_iterations) == (5, 3)
    assert m.opt.tolerance == pytest.approx(1e-6)
    default = compile_model(gw.GuidewireConfig(**SHORT))
    assert default.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    refsafe_bit = mujoco.mjtDisableBit.mjDSBL_REFSAFE
    assert not default.opt.disableflags & refsafe_bit and m.opt.disableflags == default.opt.disableflags
    assert compile_model(gw.GuidewireConfig(**SHORT, refsafe=False)).opt.disableflags & refsafe_bit
