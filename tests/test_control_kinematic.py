"""Tip model, closed-form rollout, polyline distance and the reference trajectory."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from endojax.control import kinematic as K

DT = 1.0 / 7.5
A = 0.5

# Compiled once per shape rather than dispatched op by op (keeps the tests fast).
reference = jax.jit(K.reference_trajectory, static_argnums=(2, 3, 4))


def test_step_matches_hand_computed_values():
    x = jnp.array([1.0, 2.0, 3.0, -4.0, np.pi / 2])
    u = jnp.array([10.0, 0.6])
    got = np.asarray(K.step(x, u, DT, A))
    # x + vx dt, y + vy dt, a v cos(theta) + (1 - a) vx, a v sin(theta) + (1 - a) vy, theta + omega dt
    want = [1.0 + 3.0 / 7.5, 2.0 - 4.0 / 7.5, 0.0 + 1.5, 5.0 - 2.0, np.pi / 2 + 0.08]
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_rollout_scan_and_closed_form_agree():
    rng = np.random.default_rng(0)
    h = 20
    mats = K.rollout_matrices(h, DT, A)
    for _ in range(5):
        x0 = jnp.asarray(rng.normal(size=5) * [10, 10, 10, 10, 2], jnp.float32)
        us = jnp.asarray(rng.uniform([-35, -3.14], [35, 3.14], (h, 2)), jnp.float32)
        a = np.asarray(jax.jit(K.rollout, static_argnums=(2, 3))(x0, us, DT, A))
        b = np.asarray(jax.jit(lambda x, u: K.rollout_closed_form(x, u, mats))(x0, us))
        assert a.shape == b.shape == (h + 1, 5)
        np.testing.assert_allclose(a, b, atol=2e-3, rtol=1e-5)


def test_heading_gain_scales_the_turn_in_every_rollout_form():
    # theta+ = theta + g omega dt: the same as the method's model (g = 1) driven by g omega.
    rng = np.random.default_rng(1)
    h, g = 12, -0.3
    mats = K.rollout_matrices(h, DT, A)
    x0 = jnp.asarray(rng.normal(size=5) * [10, 10, 10, 10, 2])
    us = jnp.asarray(rng.uniform([-35, -3.14], [35, 3.14], (h, 2)))
    scaled = us.at[:, 1].multiply(g)
    want = np.asarray(K.rollout(x0, scaled, DT, A))
    np.testing.assert_allclose(np.asarray(K.rollout(x0, us, DT, A, g)), want, atol=1e-4)
    np.testing.assert_allclose(np.asarray(K.rollout_closed_form(x0, us, mats, g)), want, atol=2e-3, rtol=1e-5)
    np.testing.assert_allclose(float(K.step(x0, us[0], DT, A, g)[4]), float(x0[4] + g * us[0, 1] * DT), atol=1e-6)


def test_position_lags_control_by_one_step():
    # x_1 depends only on x_0 (integrates the previous velocity); x_2 on v_0 but not omega_0.
    mats = K.rollout_matrices(5, DT, A)
    x0 = jnp.array([0.0, 0.0, 5.0, 1.0, 0.3])
    jac = jax.jit(jax.jacfwd(lambda u: K.rollout_closed_form(x0, u, mats)))(jnp.ones((5, 2)))
    assert np.all(np.asarray(jac[1, :2]) == 0.0)
    assert np.all(np.asarray(jac[2, :2, 0, 1]) == 0.0) and np.any(np.asarray(jac[2, :2, 0, 0]) != 0.0)


def test_distance_to_polyline_cases():
    path = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 10.0], [10.0, 10.0]])  # padded
    pts = jnp.array([[5.0, 3.0], [-4.0, 3.0], [13.0, 5.0], [12.0, 14.0], [10.0, 0.0]])
    want = [3.0, 5.0, 3.0, np.hypot(2.0, 4.0), 0.0]
    np.testing.assert_allclose(np.asarray(jax.jit(K.distance_to_polyline)(pts, path)), want, atol=1e-5)
    seg = K.polyline_segments(path)
    got = jax.jit(K.sq_distance_to_segments)(pts[:, 0], pts[:, 1], seg)
    np.testing.assert_allclose(np.asarray(got), np.square(want), atol=1e-4)


def test_bad_path_shape_is_a_clear_error():
    with pytest.raises(ValueError, match=r"path_xy must have shape \(M, 2\)"):
        K.distance_to_polyline(jnp.zeros((2,)), jnp.zeros((4, 3)))


def test_reference_moves_along_path_and_stops_at_target():
    path = jnp.stack([jnp.linspace(0.0, 30.0, 7), jnp.zeros(7)], -1)  # 30 mm straight along +x
    x0 = jnp.array([4.0, 1.0, 0.0, 0.0, 0.2])
    h, v_ref = 20, 15.0
    ref = np.asarray(reference(x0, path, h, DT, v_ref))
    assert ref.shape == (h + 1, 5)
    s = np.minimum(4.0 + v_ref * DT * np.arange(h + 1), 30.0)
    np.testing.assert_allclose(ref[:, 0], s, atol=1e-4)
    np.testing.assert_allclose(ref[:, 1], 0.0, atol=1e-6)
    moving = 4.0 + v_ref * DT * np.arange(h + 1) < 30.0
    np.testing.assert_allclose(ref[:, 2], np.where(moving, v_ref, 0.0), atol=1e-5)
    np.testing.assert_allclose(ref[:, 4], 0.0, atol=1e-6)


def test_reference_heading_is_unwrapped_near_the_tip_heading():
    # Path heading pi (towards -x); tip heading -pi + 0.1: the reference must stay near -pi,
    # not jump to +pi (the cost uses plain angle differences).
    path = jnp.stack([jnp.linspace(0.0, -30.0, 7), jnp.zeros(7)], -1)
    x0 = jnp.array([-2.0, 0.0, 0.0, 0.0, -np.pi + 0.1])
    ref = np.asarray(reference(x0, path, 10, DT, 15.0))
    np.testing.assert_allclose(ref[:, 4], -np.pi, atol=1e-5)


def test_reference_follows_a_turning_path_continuously():
    th = np.linspace(0.0, 1.5 * np.pi, 40)  # 270 degree arc of radius 10 mm
    path = jnp.asarray(np.stack([10 * np.sin(th), 10 * (1 - np.cos(th))], -1), jnp.float32)
    ref = np.asarray(reference(jnp.zeros(5), path, 20, DT, 15.0))  # 40 of 47 mm
    heading_steps = np.diff(ref[:, 4])
    assert np.all(heading_steps > 0) and ref[-1, 4] > np.pi  # keeps turning past pi, no wrap jump
    np.testing.assert_allclose(np.hypot(ref[:, 0], ref[:, 1] - 10.0), 10.0, atol=0.05)


def test_lumen_aligned_state_takes_the_centreline_heading_at_the_tip():
    straight = jnp.stack([jnp.linspace(0.0, 100.0, 11), jnp.zeros(11)], -1)
    x = jnp.array([20.0, 10.9, 3.0, 4.0, 1.33])  # pointing 76 degrees off the axis, moving up and along
    np.testing.assert_allclose(K.lumen_aligned_state(x, straight), [20.0, 10.9, 3.0, 0.0, 0.0], atol=1e-6)
    # The path run the other way: heading pi (the branch within pi of 1.33), same velocity component.
    np.testing.assert_allclose(K.lumen_aligned_state(x, straight[::-1]), [20.0, 10.9, 3.0, 0.0, np.pi], atol=1e-6)
    # An L-shaped path: the tip nearest the second leg takes that leg's heading (+y), and its
    # velocity's component along it; a heading near 2 pi stays on that branch.
    ell = jnp.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    np.testing.assert_allclose(K.lumen_aligned_state(jnp.array([52.0, 30.0, 3.0, 4.0, 2 * np.pi]), ell),
                               [52.0, 30.0, 0.0, 4.0, 2 * np.pi + np.pi / 2], atol=1e-6)


def test_jit_vmap_of_reference_and_distance():
    paths = jnp.stack([jnp.stack([jnp.linspace(0, 20, 5) + i, jnp.zeros(5)], -1) for i in range(3)])
    x0 = jnp.zeros((3, 5))
    ref = jax.jit(jax.vmap(lambda x, p: K.reference_trajectory(x, p, 10, DT, 10.0)))(x0, paths)
    assert ref.shape == (3, 11, 5)
    d = jax.jit(jax.vmap(K.distance_to_polyline))(x0[:, :2], paths)
    np.testing.assert_allclose(np.asarray(d), [0.0, 1.0, 2.0], atol=1e-6)


def test_rollout_jacobian_matches_jacfwd():
    rng = np.random.default_rng(4)
    h = 12
    mats = K.rollout_matrices(h, DT, A)
    with jax.enable_x64(True):
        x0 = jnp.asarray(rng.normal(size=5))
        v, w = jnp.asarray(rng.normal(size=h) * 10), jnp.asarray(rng.normal(size=h))
        comps, d_v, d_w = K.rollout_jacobian(x0, v, w, mats)
        ref = K.rollout_closed_form(x0, jnp.stack([v, w], -1), mats)
        np.testing.assert_allclose(np.stack(comps, -1), np.asarray(ref), atol=1e-12)
        jv = jax.jacfwd(lambda vv: jnp.stack(K.rollout_components(x0, vv, w, mats)))(v)
        jw = jax.jacfwd(lambda ww: jnp.stack(K.rollout_components(x0, v, ww, mats)))(w)
        np.testing.assert_allclose(np.stack(d_v), np.asarray(jv), atol=1e-12)
        np.testing.assert_allclose(np.stack(d_w), np.asarray(jw), atol=1e-12)


def test_windowed_distance_is_exact_around_the_nearest_segment_and_never_smaller():
    rng = np.random.default_rng(6)
    t = np.linspace(0.0, 3.0, 30)
    path = jnp.asarray(np.stack([30.0 * np.cos(t), 30.0 * np.sin(t)], -1))
    p = path[3:25] + jnp.asarray(rng.normal(size=(22, 2)))
    seg = K.polyline_segments(path)
    full = K.sq_distance_to_segments(p[:, 0], p[:, 1], seg)
    j = K.nearest_segment(p[:, 0], p[:, 1], seg)
    around = jnp.clip(j[:, None] - 2 + jnp.arange(5), 0, 28)
    shifted = jnp.clip(j[:, None] + 3 + jnp.arange(5), 0, 28)  # misses the nearest segment
    win = lambda idx: K.sq_distance_to_window(p[:, 0], p[:, 1], K.Segments(*(jnp.take(a, idx) for a in seg)))  # noqa: E731
    np.testing.assert_allclose(np.asarray(win(around)), np.asarray(full), rtol=1e-6)
    assert np.all(np.asarray(win(shifted)) >= np.asarray(full) - 1e-9)
    assert np.any(np.asarray(win(shifted)) > np.asarray(full) + 1e-3)
