"""Exact projection onto {box} ∩ {|omega| <= kappa (|v| + eps)} (union of two convex polygons)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from endojax.control.projection import box_violation, curvature_violation
from endojax.control.projection import project as _project

# One compiled function per argument structure instead of op-by-op dispatch (keeps the test fast).
project = jax.jit(_project)

LO = np.array([-35.0, -3.14])
HI = np.array([35.0, 3.14])
KAPPA, EPS = 0.2, 1.0


@pytest.fixture(autouse=True, scope="module")
def _x64():
    with jax.enable_x64(True):
        yield


def _points(rng, n=600):
    """Points in every region: inside, outside the box, in the curvature wedges, near the pinch."""
    parts = [
        rng.uniform([-50, -5], [50, 5], (n // 3, 2)),  # everywhere, incl. beyond the box
        np.stack([rng.uniform(-3, 3, n // 3), rng.uniform(-3.5, 3.5, n // 3)], -1),  # around the pinch
        np.stack([rng.uniform(-20, 20, n // 3), rng.choice([-1, 1], n // 3) * rng.uniform(1, 4, n // 3)], -1),
    ]
    return np.concatenate(parts)


def _feasible_grid(step_v=0.05, step_w=0.005):
    v = np.arange(LO[0], HI[0] + 1e-9, step_v)
    w = np.arange(LO[1], HI[1] + 1e-9, step_w)
    V, W = np.meshgrid(v, w)
    ok = np.abs(W) <= KAPPA * (np.abs(V) + EPS)
    return np.stack([V[ok], W[ok]], -1)


def test_projection_is_feasible_and_idempotent():
    p = _points(np.random.default_rng(0))
    q = project(jnp.asarray(p), LO, HI, KAPPA, EPS)
    assert float(jnp.max(jax.jit(box_violation)(q, LO, HI))) == 0.0
    assert float(jnp.max(jax.jit(curvature_violation)(q, KAPPA, EPS))) <= 1e-12
    np.testing.assert_allclose(np.asarray(project(q, LO, HI, KAPPA, EPS)), np.asarray(q), atol=1e-12)
    inside = (np.abs(p[:, 1]) <= KAPPA * (np.abs(p[:, 0]) + EPS)) & np.all((p >= LO) & (p <= HI), 1)
    assert inside.any() and (~inside).any()
    np.testing.assert_array_equal(np.asarray(q)[inside], p[inside])  # feasible points do not move


def test_projection_is_the_nearest_point_against_a_dense_grid():
    p = _points(np.random.default_rng(1), 300)
    grid = _feasible_grid()
    d_grid, _ = cKDTree(grid).query(p)
    d_ours = np.linalg.norm(np.asarray(project(jnp.asarray(p), LO, HI, KAPPA, EPS)) - p, axis=1)
    # Ours is a feasible point, so never farther than the true projection; the grid (feasible
    # points at 0.05 x 0.005 spacing) bounds the true distance from above within its resolution.
    assert np.all(d_ours <= d_grid + 1e-9)
    assert np.all(d_ours >= d_grid - 0.03)


def test_weighted_projection_against_a_grid():
    metric = np.array([1.0 / 35.0**2, 1.0 / 3.14**2])  # the NMPC's R-norm
    p = _points(np.random.default_rng(2), 150)
    grid = _feasible_grid(0.1, 0.01)
    s = np.sqrt(metric)
    d_grid, _ = cKDTree(grid * s).query(p * s)
    q = np.asarray(project(jnp.asarray(p), LO, HI, KAPPA, EPS, jnp.asarray(metric)))
    d_ours = np.linalg.norm((q - p) * s, axis=1)
    assert np.all(d_ours <= d_grid + 1e-9)
    assert np.all(d_ours >= d_grid - 3e-3)


def test_not_the_same_as_clipping_v_then_omega():
    # Slow and turning hard: clipping keeps v and cuts omega; the projection moves both.
    u = jnp.array([2.0, 3.0])
    q = np.asarray(project(u, LO, HI, KAPPA, EPS))
    clipped = np.array([2.0, KAPPA * (2.0 + EPS)])
    assert np.linalg.norm(q - np.asarray(u)) < np.linalg.norm(clipped - np.asarray(u)) - 1e-3
    assert q[0] > 2.0 + 1e-3


def test_far_side_of_the_pinch_and_the_nearer_polygon():
    # A point with v slightly negative but large omega projects onto the nearer half; by symmetry
    # the result mirrors that of its mirror image.
    for u in ([-0.3, 2.0], [0.3, 2.0], [-10.0, -3.0], [40.0, 5.0], [-40.0, -5.0]):
        q = np.asarray(project(jnp.asarray(u), LO, HI, KAPPA, EPS))
        qm = np.asarray(project(jnp.asarray([-u[0], u[1]]), LO, HI, KAPPA, EPS))
        np.testing.assert_allclose(q, [-qm[0], qm[1]], atol=1e-12)
    np.testing.assert_allclose(np.asarray(project(jnp.array([40.0, 5.0]), LO, HI, KAPPA, EPS)), HI, atol=1e-12)


def test_degenerate_sets():
    # omega fixed to 0 (box [0, 0]) and insertion-only v >= 0.
    u = jnp.array([[-3.0, 1.0], [5.0, -2.0]])
    q = np.asarray(project(u, np.array([0.0, 0.0]), np.array([35.0, 0.0]), KAPPA, EPS))
    np.testing.assert_allclose(q, [[0.0, 0.0], [5.0, 0.0]], atol=1e-12)
    q = np.asarray(project(u, np.array([-35.0, -3.0]), np.array([35.0, 3.0]), 0.0, EPS))  # kappa 0
    np.testing.assert_allclose(q, [[-3.0, 0.0], [5.0, 0.0]], atol=1e-12)


def test_jit_vmap_and_grad_are_finite():
    p = jnp.asarray(_points(np.random.default_rng(3), 60))
    f = jax.jit(jax.vmap(lambda x: project(x, LO, HI, KAPPA, EPS, jnp.array([2.0, 0.5]))))
    assert f(p).shape == p.shape
    g = jax.jit(jax.grad(lambda x: jnp.sum(project(x, LO, HI, KAPPA, EPS) ** 2)))(p)
    assert np.all(np.isfinite(np.asarray(g)))
    # Inside the set the projection is the identity, so its Jacobian is too.
    jac = jax.jit(jax.jacfwd(lambda x: project(x, LO, HI, KAPPA, EPS)))(jnp.array([10.0, 0.5]))
    np.testing.assert_allclose(np.asarray(jac), np.eye(2), atol=1e-12)


def test_fused_projection_equals_the_reference_form():
    # project_fused (edge by edge, few XLA kernels; what the solver uses) gives the same points, with
    # and without a metric, for the true, an opened and an almost closed pinch, and the same gradient.
    from endojax.control.projection import project_fused

    fused = jax.jit(project_fused)
    rng = np.random.default_rng(7)
    u = jnp.asarray(_points(rng))
    metric = jnp.asarray(rng.uniform(0.01, 10.0, u.shape))
    for eps in (EPS, 15.7, 1e-3):
        for m in (None, metric):
            np.testing.assert_allclose(np.asarray(fused(u, LO, HI, KAPPA, eps, m)),
                                       np.asarray(project(u, LO, HI, KAPPA, eps, m)), rtol=0, atol=1e-12)
    loss = lambda f: lambda x: jnp.sum(f(x, LO, HI, KAPPA, EPS, metric[:7]) ** 2)  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.grad(loss(project_fused))(u[:7])),
                               np.asarray(jax.grad(loss(_project))(u[:7])), rtol=1e-10, atol=1e-12)
