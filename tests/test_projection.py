"""C-arm projection: orthonormal rotation, round trip, known views."""

import jax.numpy as jnp
import numpy as np

from endojax.anatomy.projection import CArm, depth, heading, heading_gain, project, rotation, unproject


def test_default_view_is_xy_plane():
    p = jnp.array([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(project(p, CArm().rotation()), [[1.0, 2.0]])
    np.testing.assert_allclose(depth(p, CArm().rotation()), [3.0])


def test_lao_90_turns_depth_into_image_x():
    rot = rotation(np.pi / 2, 0.0)
    np.testing.assert_allclose(project(jnp.array([0.0, 0.0, 1.0]), rot), [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(depth(jnp.array([1.0, 0.0, 0.0]), rot), 1.0, atol=1e-6)


def test_rotation_orthonormal_and_round_trip():
    rot = rotation(0.4, -0.3)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)
    p = jnp.array([[10.0, -5.0, 7.0], [0.0, 1.0, 2.0]])
    back = unproject(project(p, rot), depth(p, rot), rot)
    np.testing.assert_allclose(back, p, atol=1e-5)


def test_heading():
    np.testing.assert_allclose(heading(jnp.array([0.0, 1.0, 5.0]), rotation(0.0, 0.0)), np.pi / 2, atol=1e-6)


def test_heading_gain_matches_a_finite_rotation():
    # d heading / d phi of a direction rotated about an axis (Rodrigues), for random vectors and views.
    rng = np.random.default_rng(0)
    for _ in range(20):
        rot = rotation(*rng.uniform(-0.6, 0.6, 2))
        p2 = np.asarray(rot, np.float64)[:2]
        d, a = rng.normal(size=3), rng.normal(size=3)
        a_hat = a / np.linalg.norm(a)
        eps = 1e-6

        def turned(phi):  # float64 numpy heading of the rotated direction
            r = d * np.cos(phi) + np.cross(a_hat, d) * np.sin(phi) + a_hat * (a_hat @ d) * (1 - np.cos(phi))
            u, v = p2 @ r
            return np.arctan2(v, u)

        fd = (turned(eps) - turned(-eps) + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(float(heading_gain(jnp.asarray(d), jnp.asarray(a), rot)), fd / (2 * eps),
                                   rtol=1e-3, atol=1e-4)
    # the method's model (g = 1): rotation about the beam axis turns the heading one for one
    assert float(heading_gain(jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0]), rotation(0.0, 0.0))) == 1.0
