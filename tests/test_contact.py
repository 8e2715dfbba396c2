"""SDF wall contact: deepest points, contact frames, and a wire pushed into closed tubes and a bend."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.sim import contact, guidewire as gw, physics

# Test lumens -----------------------------------------------------------------------------------------------
# One parametrised SDF serves every case (a straight closed tube is the bend with angle 0 and no second leg),
# so the physics compiles once: a closed tube along +x from x = -back (the introducer behind the insertion point
# at the origin) to x = d1, a torus section of centreline radius bend_radius turning towards +y by bend_angle,
# and a closed straight leg of length d2; lumen radius `radius`. All lengths mm.


def _segment_sdf(p, a, b, r):
    ab = b - a
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def bent_tube_sdf(p, prm):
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


STRAIGHT = lumen()  # closed 2 mm-radius tube, far end at x = 30 + 2 mm
BEND = lumen(d1=20.0, bend_angle=math.pi / 2, d2=20.0)  # 90 degrees, bend radius 15 mm, leg 2 along +y to y = 35

# Test wire ---------------------------------------------------------------------------------------------------
CFG = gw.GuidewireConfig(length_mm=60.0, n_body=4, n_tip=6, body_growth=1.0)
PHYS = physics.make_physics(CFG)
TIP_RADIUS = 0.5 * CFG.tip_diameter_mm
CHUNK = 50  # physics steps per compiled call
FULL_SPEED = jnp.array([CFG.v_insert_max_mm_s, 0.0])


@jax.jit
def _chunk(m, d, ctrl, prm):
    return PHYS.substeps(m, d, ctrl, CHUNK, sdf_fn=lambda p: bent_tube_sdf(p, prm))


@jax.jit
def _readout(m, d, prm):
    return PHYS.readout(m, d, sdf_fn=lambda p: bent_tube_sdf(p, prm))


def push(model, data, ctrl, prm, n_steps):
    """Run n_steps with constant ctrl; returns the data, the worst penetration and whether every step was ok."""
    worst, ok, fsum = -np.inf, True, []
    for _ in range(n_steps // CHUNK):
        data, st = _chunk(model, data, ctrl, prm)
        worst = max(worst, float(st.penetration_max_mm))
        ok &= bool(st.ok)
        fsum.append(float(st.wall_force_sum_un))
    return data, worst, ok, fsum


# The same wire with a realistic (softer than solid nitinol) bending stiffness: only model values differ, so it
# runs on the same compiled program.
FLEXIBLE = physics.make_physics(dataclasses.replace(CFG, body_stiffness_scale=0.05, tip_stiffness_scale=0.02)).model


# Unit tests of the contact geometry ---------------------------------------------------------------------------


def test_deepest_point_of_capsules_in_a_tube():
    tube = lambda p: _segment_sdf(p, jnp.array([-100.0, 0, 0]), jnp.array([100.0, 0, 0]), 2.0)
    # parallel capsule 1.8 mm off axis; a capsule tilted so one end is 1.9 mm off axis; one crossing the axis
    a = jnp.array([[0.0, 1.8, 0.0], [0.0, 0.0, 0.5], [0.0, -1.0, 0.0]])
    b = jnp.array([[5.0, 1.8, 0.0], [5.0, 0.0, 1.9], [4.0, 1.0, 0.0]])
    r = jnp.array([0.3, 0.3, 0.3])
    deep = contact.deepest_points(tube, a, b, r, 5)
    np.testing.assert_allclose(deep.penetration, [1.8 - 2 + 0.3, 1.9 - 2 + 0.3, 1.0 - 2 + 0.3], atol=1e-5)
    np.testing.assert_allclose(deep.normal[0], [0, -1, 0], atol=1e-5)  # into the lumen, away from the wall
    np.testing.assert_allclose(deep.normal[1], [0, 0, -1], atol=1e-5)
    np.testing.assert_allclose(deep.axis_point[1], [5.0, 0.0, 1.9], atol=1e-5)  # the deep end


def rim_sdf(p):
    """An introducer (radius 1 mm, along x up to x = 0) opening into a sphere of radius 10 mm centred at x = 9.5:
    the rim, where the narrow tube meets the sphere, is the kind of edge the wire levers over at the mouth."""
    intro = _segment_sdf(p, jnp.array([-100.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 0.0]), 1.0)
    return jnp.minimum(intro, jnp.linalg.norm(p - jnp.array([9.5, 0.0, 0.0]), axis=-1) - 10.0)


def test_deepest_point_at_a_rim_and_its_normal():
    # a 40 mm capsule tilted in the introducer, its distal part past the rim: the SDF along its axis peaks at a
    # kink at the rim (x ~ -0.45), far from any of 5 samples
    a, b = jnp.array([[-38.0, 0.0, 0.0]]), jnp.array([[2.0, 1.6, 0.0]])
    t = jnp.linspace(0.0, 1.0, 4001)
    dense = rim_sdf(a[0] + t[:, None] * (b - a)[0])
    exact, t_star = float(dense.max()), float(t[jnp.argmax(dense)])
    golden = contact.deepest_points(rim_sdf, a, b, jnp.array([0.4]), 5)
    parabola = contact.deepest_points(rim_sdf, a, b, jnp.array([0.4]), 5, refine=0)
    assert float(golden.sdf[0]) == pytest.approx(exact, abs=0.01)
    assert exact - float(parabola.sdf[0]) > 0.05  # what the golden-section search is for
    np.testing.assert_allclose(golden.axis_point[0], a[0] + t_star * (b - a)[0], atol=0.1)
    # the normal is perpendicular to the capsule (towards the introducer axis), not the sphere's nearly axial one
    u = (b - a)[0] / jnp.linalg.norm((b - a)[0])
    assert abs(float(jnp.dot(golden.normal[0], u))) < 1e-5
    assert float(golden.normal[0, 1]) < -0.99


def test_two_slots_of_a_lever_hold_both_its_contacts():
    """A 31 mm body segment levered over the introducer's rim touches the wall twice: at the rim (t = 0.59) and,
    on the opposite side, at its proximal end (t = 1), both in the same half of its axis. Two slots at the two
    deepest local maxima of the axis ("maxima", the default) hold both; the deepest point of each half ("parts",
    the earlier design) holds one of them (and the far half's deepest point, in the wide sphere), so a contact came
    and went and the wire sank 1 mm past the wall at the mouth (docs/physics.md, "Stability")."""
    rim, end = jnp.array([-0.45, 0.75, 0.0]), jnp.array([-13.0, -0.7, 0.0])  # rim contact, proximal end
    u = (end - rim) / jnp.linalg.norm(end - rim)
    a = rim - 18.0 * u  # the distal end, in the sphere
    a, b = a[None], end[None]
    t = jnp.linspace(0.0, 1.0, 8001)
    dense = np.asarray(rim_sdf(a[0] + t[:, None] * (b - a)[0]))
    t_rim = float(t[np.argmax(np.where(np.asarray(t) < 0.9, dense, -np.inf))])
    assert 0.55 < t_rim < 0.65 and dense[-1] > -0.35 and dense.max() > -0.35  # both within 0.1 mm of touching
    two = lambda rank, t0, t1: contact.SlotLayout(np.array([1, 1]), np.array(t0), np.array(t1), np.array([-1, -1]),
                                                  np.array([-1, -1]), np.array(rank))
    maxima = np.sort(np.asarray(contact.slot_parameters(rim_sdf, jnp.tile(a, (2, 1)), jnp.tile(b, (2, 1)),
                                                        two([0, 1], [0.0, 0.0], [1.0, 1.0]), 5, 10)))
    parts = np.sort(np.asarray(contact.slot_parameters(rim_sdf, jnp.tile(a, (2, 1)), jnp.tile(b, (2, 1)),
                                                       two([-1, -1], [0.0, 0.5], [0.5, 1.0]), 5, 10)))
    assert abs(maxima[0] - t_rim) < 0.005 and maxima[1] == pytest.approx(1.0, abs=1e-6)
    # the halves: one of the two contacts has no slot (here the rim, the deeper one: the proximal half's samples
    # bracket its end; the distal half's deepest point is its end at t = 0, in the sphere)
    assert np.min(np.abs(parts - t_rim)) > 0.05 or np.min(np.abs(parts - 1.0)) > 0.05
    # the local maxima are the largest first, and k slots never share a sample bracket
    f = jnp.array([[0.0, 3.0, 1.0, 2.5, 2.4, 0.5, 0.7, 0.1, 0.0]])
    np.testing.assert_array_equal(contact.top_local_maxima(f, 3), [[1, 3, 6]])


def test_a_peak_between_samples_is_kept_by_the_previous_point():
    """The rim is a sharp peak of the SDF along the axis: 4.6 mm samples can straddle it with both below a slowly
    rising wall contact elsewhere on the segment, and then it is no sampled local maximum at all (seen in the
    stress replays: the slot lost the rim for one step and the wire sank 1 mm there). The last step's point,
    an extra sample, keeps it once found."""
    x_r, length = 25.075, 36.6  # the peak 2.2 mm past the sample at 22.875 mm (k = 2: 9 samples, 4.575 mm apart)

    def profile(p):  # the rim's peak; the wall near the proximal end (rising); the wide sphere at the distal end
        x = p[..., 0]
        rim = -0.3 - 0.2 * jnp.abs(x - x_r)
        wall = -0.6 + 0.01 * (x - x_r) - jnp.maximum(x_r - 3.0 - x, 0.0)
        return jnp.maximum(jnp.maximum(rim, wall), -3.0 - 0.5 * x)

    a, b = jnp.array([[0.0, 0.0, 0.0]]), jnp.array([[length, 0.0, 0.0]])
    t_r = x_r / length
    blind = np.asarray(contact.local_maxima_parameters(profile, a, b, 2, 5, 10))[0]
    # the samples' local maxima are the two ends: the peak, the deepest point of the segment, has no slot
    np.testing.assert_allclose(np.sort(blind), [0.0, 1.0], atol=1e-6)
    # the peak found one step earlier, 0.2 mm away (it moves as the wire slides)
    kept = np.asarray(contact.local_maxima_parameters(profile, a, b, 2, 5, 10, jnp.array([[t_r + 0.2 / length,
                                                                                          1.0]])))[0]
    assert np.min(np.abs(kept - t_r)) < 0.01 / length and np.max(kept) == pytest.approx(1.0)  # the peak and the end


def test_parabolic_refinement_finds_an_interior_maximum():
    # inside a sphere lumen centred above the capsule's middle, the axis is deepest... at its ends; outside a
    # sphere (an obstacle), it is deepest at the foot of the perpendicular: the interior maximum
    obstacle = lambda p: 3.0 - jnp.linalg.norm(p - jnp.array([1.3, 3.5, 0.0]), axis=-1)
    a, b = jnp.array([[0.0, 0.0, 0.0]]), jnp.array([[4.0, 0.0, 0.0]])
    for refine in (0, 10):  # parabola and golden-section
        deep = contact.deepest_points(obstacle, a, b, jnp.array([0.2]), 5, refine=refine)
        assert abs(float(deep.axis_point[0, 0]) - 1.3) < 0.1  # samples at 0, 1, 2, ...: refined between them
        assert float(deep.sdf[0]) == pytest.approx(3.0 - 3.5, abs=5e-3)


def test_contact_frames_are_orthonormal():
    n = jax.random.normal(jax.random.PRNGKey(0), (64, 3))
    n = n / jnp.linalg.norm(n, axis=1, keepdims=True)
    f = contact.contact_frames(jnp.concatenate([n, jnp.eye(3), -jnp.eye(3)]))
    np.testing.assert_allclose(jnp.einsum("cij,ckj->cik", f, f), jnp.broadcast_to(jnp.eye(3), f.shape), atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.det(f), 1.0, atol=1e-5)
    np.testing.assert_allclose(f[:64, 0], n, atol=1e-6)


def test_introducer_sdf():
    p0, d0 = jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 0.0, 2.0])  # direction normalised inside
    pts = jnp.array([[1.0, 2.0, 3.0], [1.0, 2.0, -47.0], [2.0, 2.0, -20.0], [1.0, 2.0, -60.0], [1.0, 2.0, 5.0]])
    np.testing.assert_allclose(contact.introducer_sdf(pts, p0, d0, 50.0, 1.5),
                               [-1.5, -1.5, -0.5, 13.0 - 1.5, 2.0 - 1.5], atol=1e-5)


# The wire against walls ----------------------------------------------------------------------------------------


def test_full_speed_into_a_closed_straight_tube_stays_inside_and_balances_the_drive():
    m = PHYS.model
    d = PHYS.init(m, inserted_mm=0.0)
    d, worst, ok, _ = push(m, d, FULL_SPEED, STRAIGHT, 2000)
    w = _readout(m, d, STRAIGHT)
    assert ok and bool(w.finite)
    assert worst <= 0.25 * TIP_RADIUS
    # no tunnelling: the wire jammed at the closed end (x = 32 mm) and the tip is still inside
    assert float(w.tip_mm[0]) < 32.0 and float(bent_tube_sdf(w.tip_mm, STRAIGHT)) < 0.0
    assert 25.0 < float(w.inserted_mm) < CFG.length_mm
    # quasi-static force balance: the jammed drive pushes at its limit, and the wall's normal forces must carry
    # it: sum(f_n) >= |F_drive| / sqrt(1 + mu^2) since each contact's friction is at most mu f_n
    d2, st = _chunk(m, d, FULL_SPEED, STRAIGHT)
    drive = abs(float(d2.qfrc_actuator[0]))  # the drive's servos together, limited at the joint
    # (the velocity servo's force is kv (v_cmd - v), plus the hold drive's kp (reference - q) once it lags: 2% below
    # the limit means the jammed wire still creeps at
    # < 2% of full speed while its buckled shape settles against the 2 x 4 + 6 contact slots)
    assert drive == pytest.approx(CFG.insert_force_max_un, rel=0.02)
    assert float(st.wall_force_sum_un) >= 0.95 * drive / math.sqrt(1 + CFG.friction ** 2)
    assert float(w.wire_length_mm) == pytest.approx(CFG.length_mm, rel=1e-3)


def test_full_speed_around_a_bend_stays_inside():
    m = FLEXIBLE
    d = PHYS.init(m, inserted_mm=0.0)
    d, worst, ok, _ = push(m, d, FULL_SPEED, BEND, 2000)
    w = _readout(m, d, BEND)
    assert ok and bool(w.finite)
    assert worst <= 0.25 * TIP_RADIUS
    assert float(w.tip_mm[1]) > 25.0  # went round the bend into the second leg (which ends at y = 35 mm)
    assert float(bent_tube_sdf(w.tip_mm, BEND)) < 0.0
    assert float(w.inserted_mm) == pytest.approx(CFG.length_mm, abs=0.5)  # fully inserted, drive stopped
    pts = np.asarray(w.points_mm)
    assert np.all(np.asarray(bent_tube_sdf(jnp.asarray(pts), BEND)) < 0.0)


# The same wire and model with endojax.sim.newton's fixed-work solver (8 Newton steps, exact line searches).
FIXED = physics.make_physics(dataclasses.replace(CFG, solver="NewtonFixed", solver_iterations=8))


@jax.jit
def _chunk_fixed(m, d, ctrl, prm):
    return FIXED.substeps(m, d, ctrl, CHUNK, sdf_fn=lambda p: bent_tube_sdf(p, prm))


def test_fixed_newton_solver_follows_mujocos_solver_round_a_bend():
    """Pushed and turned into the bend, the wire under the fixed-work solver stays on MuJoCo's trajectory.

    Measured on the 2-core AMD EPYC (session 34), 400 steps from 5 mm inserted: qpos within 7.6e-6 of MJX's Newton
    solver run to convergence (100 iterations, tolerance 0), as close as MJX's default 8 iterations got; with 4
    fixed steps 0.03. The bound 1e-3 leaves room for float32 drift over the run, not for a wrong solve.
    """
    m = FLEXIBLE
    ctrl = jnp.array([CFG.v_insert_max_mm_s, 1.0])
    d_mjx = d_fix = PHYS.init(m, inserted_mm=5.0)
    assert FIXED.model.opt.iterations == PHYS.model.opt.iterations  # the same MJCF (solver="Newton" in both)
    contacts = 0
    for _ in range(8):
        d_mjx, st_mjx = _chunk(m, d_mjx, ctrl, BEND)
        d_fix, st_fix = _chunk_fixed(m, d_fix, ctrl, BEND)
        assert bool(st_fix.ok) and bool(st_mjx.ok)
        np.testing.assert_allclose(np.asarray(d_fix.qpos), np.asarray(d_mjx.qpos), atol=1e-3)
        contacts += int(jnp.sum(d_fix._impl.efc_force > 0))
        # contact rows push, never pull
        assert float(jnp.min(d_fix._impl.efc_force)) >= 0.0
    assert contacts > 0  # the wall was in play
    assert float(st_fix.penetration_max_mm) == pytest.approx(float(st_mjx.penetration_max_mm), abs=1e-3)


def test_fixed_newton_solver_refuses_what_it_does_not_solve():
    import mujoco
    from mujoco import mjx

    from endojax.sim import newton

    with pytest.raises(ValueError, match="NewtonFixed"):
        dataclasses.replace(CFG, solver="newton").validate()
    with pytest.raises(ValueError, match="newton_kernel"):
        dataclasses.replace(CFG, solver="NewtonFixed", newton_kernel="triton").validate()
    xml = ('<mujoco><option cone="{}"/><worldbody><geom type="plane" size="1 1 1"/><body pos="0 0 0.05">'
           '<geom type="sphere" size="0.1"/><joint name="h" type="hinge" frictionloss="{}"/></body></worldbody>'
           '</mujoco>')
    for cone, floss, what in (("elliptic", 0, "cone"), ("pyramidal", 1, "1 friction-loss rows")):
        mm = mjx.put_model(mujoco.MjModel.from_xml_string(xml.format(cone, floss)))
        dd = mjx.make_data(mm)  # (nf and the cone are static: no forward pass needed)
        with pytest.raises(ValueError, match=what):
            newton.solve(mm, dd, 2)


@pytest.mark.parametrize("direction", [+1.0, -1.0])
def test_friction_slows_sliding_against_the_drive(direction):
    """The J-tip pressed straight in a 2 mm tube loads the wall; a force-limited drive slides the wire.

    Friction opposes the sliding in either direction: with mu = 0.3 the wire moves less than with the lowest
    supported friction (guidewire.MIN_FRICTION), and never against the drive.
    """
    travel = {}
    for mu in (gw.MIN_FRICTION, 0.3):
        m = physics.set_friction(PHYS.model, mu)
        m = m.replace(actuator_forcerange=m.actuator_forcerange.at[0].set(jnp.array([-1e6, 1e6])))  # 1 N drive
        d = PHYS.init(m, inserted_mm=0.0)
        s0 = 10.0 if direction > 0 else 25.0  # J-tip well inside the tube (act: where the hold drive holds it)
        d = d.replace(qpos=d.qpos.at[0].set(s0), act=d.act.at[0].set(s0))
        d, _, _, _ = push(m, d, jnp.zeros(2), STRAIGHT, 100)  # settle against the walls
        start = float(_readout(m, d, STRAIGHT).inserted_mm)
        d, worst, ok, fsum = push(m, d, direction * FULL_SPEED, STRAIGHT, 100)
        assert ok and worst <= 0.25 * TIP_RADIUS
        assert min(fsum) > 1e5  # the wall is loaded (uN)
        travel[mu] = direction * (float(_readout(m, d, STRAIGHT).inserted_mm) - start)
    low = travel[gw.MIN_FRICTION]
    assert low > 5.0  # nearly frictionless: the drive slides the wire (~10 mm at full speed)
    assert -1e-3 < travel[0.3] < 0.5 * low
