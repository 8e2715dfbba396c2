"""VesselTree: SDF values and gradients, centreline queries, geodesics, banks, bad input."""

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from endojax.anatomy import arch as arch_mod
from endojax.anatomy.vessel import (
    Branch,
    Target,
    VesselError,
    VesselTree,
    closest_centreline,
    index_tree,
    remaining_path,
    sdf,
    sdf_normal,
    stack_trees,
    with_sdf_grid,
)


def straight_tube(radius=5.0, length=100.0, n=21, r_end=None):
    y = np.linspace(0.0, length, n)
    pts = np.stack([0 * y, y, 0 * y], axis=1)
    r = np.full(n, radius) if r_end is None else np.linspace(radius, r_end, n)
    return VesselTree.from_branches([Branch("tube", pts, r)], [Target("end", "tube")])


def bend(radius=4.0, bend_radius=30.0, n=181):
    """A quarter-torus: centreline on a circle of bend_radius in the x-y plane."""
    a = np.linspace(0.0, np.pi / 2, n)
    pts = np.stack([bend_radius * (1 - np.cos(a)), bend_radius * np.sin(a), 0 * a], axis=1)
    return VesselTree.from_branches([Branch("bend", pts, np.full(n, radius))], [Target("end", "bend")])


def y_tree():
    """A trunk with one side branch leaving at a right angle."""
    y = np.linspace(0, 100, 26)
    trunk = Branch("trunk", np.stack([0 * y, y, 0 * y], 1), np.full(26, 8.0))
    x = np.linspace(0, 60, 16)
    side = Branch("side", np.stack([x, 52 + 0 * x, 0 * x], 1), np.full(16, 3.0), parent="trunk", parent_index=13)
    return VesselTree.from_branches([trunk, side], [Target("side_end", "side"), Target("top", "trunk")])


def test_straight_tube_sign_and_magnitude():
    tree = straight_tube()
    p = jnp.array([[0, 50, 0], [5, 50, 0], [0, 50, -8], [3, 20, 4], [0, 50, 2]], jnp.float32)
    np.testing.assert_allclose(sdf(tree, p), [-5.0, 0.0, 3.0, 0.0, -3.0], atol=1e-5)


def test_tapered_tube_exact_on_axis_and_wall():
    tree = straight_tube(radius=6.0, r_end=3.0, n=2)
    ys = np.linspace(1.0, 99.0, 9)
    axis = jnp.asarray(np.stack([0 * ys, ys, 0 * ys], 1), jnp.float32)
    r_lin = 6.0 + (3.0 - 6.0) * ys / 100.0
    np.testing.assert_allclose(sdf(tree, axis), -r_lin, atol=1e-5)
    # Wall point: axis point + r(y) along the side normal (cos phi, sin phi) in (radial, axial).
    sin_phi = (6.0 - 3.0) / 100.0
    cos_phi = np.sqrt(1 - sin_phi**2)
    wall = np.stack([r_lin * cos_phi, ys + r_lin * sin_phi, 0 * ys], 1)
    # float32 rounding of coordinates of magnitude ~100 mm is ~1e-5 mm.
    np.testing.assert_allclose(sdf(tree, jnp.asarray(wall, jnp.float32)), 0.0, atol=5e-5)


def test_bend_matches_torus_distance():
    tree = bend()
    key = jax.random.PRNGKey(0)
    k1, k2, k3 = jax.random.split(key, 3)
    ang = jax.random.uniform(k1, (200,), minval=0.1, maxval=np.pi / 2 - 0.1)
    rho = jax.random.uniform(k2, (200,), minval=22.0, maxval=38.0)  # distance from the bend centre
    zz = jax.random.uniform(k3, (200,), minval=-6.0, maxval=6.0)
    p = jnp.stack([30.0 - rho * jnp.cos(ang), rho * jnp.sin(ang), zz], axis=1)
    exact = jnp.sqrt((rho - 30.0) ** 2 + zz**2) - 4.0
    # A 181-point polyline deviates from the circle by its sagitta, ~1e-3 mm here.
    np.testing.assert_allclose(sdf(tree, p), exact, atol=5e-3)


def test_bifurcation_is_continuous_and_inside():
    tree = y_tree()
    # A dense line through the junction region: neighbouring values differ by at most the
    # step (SDFs are 1-Lipschitz), so there is no jump where the union switches tube.
    t = jnp.linspace(-10.0, 30.0, 4001)
    for z in (0.0, 2.0):
        line = jnp.stack([t, jnp.full_like(t, 52.5), jnp.full_like(t, z)], axis=1)
        d = sdf(tree, line)
        step = float(t[1] - t[0])
        assert float(jnp.max(jnp.abs(jnp.diff(d)))) <= step * (1 + 1e-3) + 1e-5
    assert float(sdf(tree, jnp.array([20.0, 52.0, 0.0]))) == pytest.approx(-3.0, abs=1e-5)
    assert float(sdf(tree, jnp.array([0.0, 52.0, 0.0]))) == pytest.approx(-8.0, abs=1e-5)


def test_gradient_unit_norm_off_medial_axis():
    tree = arch_mod.default_arch()
    key = jax.random.PRNGKey(1)
    idx = jax.random.randint(key, (300,), 0, tree.node_pos_mm.shape[0])
    offs = jax.random.normal(jax.random.PRNGKey(2), (300, 3)) * 6.0
    p = tree.node_pos_mm[idx] + offs
    d, n = sdf_normal(tree, p)
    g = jax.vmap(jax.grad(lambda q: sdf(tree, q)))(p)
    norm = jnp.linalg.norm(g, axis=1)
    away = jnp.abs(d) > -10.0  # all points
    hit = closest_centreline(tree, p)
    off_axis = hit.dist_mm > 0.5
    assert int(off_axis.sum()) > 200
    np.testing.assert_allclose(norm[off_axis & away], 1.0, atol=1e-3)
    np.testing.assert_allclose(jnp.linalg.norm(n[off_axis], axis=1), 1.0, atol=1e-3)


def test_jit_and_vmap_identical():
    tree = arch_mod.default_arch()
    p = tree.node_pos_mm[::3] + 1.7
    # The tree is an argument in both, so XLA cannot constant-fold it differently.
    jitted = jax.jit(sdf)(tree, p)
    vmapped = jax.jit(lambda t, q: jax.vmap(lambda x: sdf(t, x))(q))(tree, p)
    np.testing.assert_array_equal(np.asarray(jitted), np.asarray(vmapped))
    # Eager dispatch fuses differently; it may differ in the last bit only.
    np.testing.assert_allclose(sdf(tree, p), jitted, rtol=3e-7, atol=1e-6)


def test_grid_sdf_agrees_near_wall():
    tree = arch_mod.default_arch()
    gtree = with_sdf_grid(tree, spacing_mm=1.0)
    key = jax.random.PRNGKey(3)
    idx = jax.random.randint(key, (400,), 0, tree.node_pos_mm.shape[0])
    dirs = jax.random.normal(jax.random.PRNGKey(4), (400, 3))
    dirs = dirs / jnp.linalg.norm(dirs, axis=1, keepdims=True)
    p = tree.node_pos_mm[idx] + dirs * tree.node_radius_mm[idx][:, None]
    exact = sdf(tree, p)
    near = jnp.abs(exact) < 2.0
    assert int(near.sum()) > 100
    err = np.asarray(jnp.abs(sdf(gtree, p) - exact)[near])
    # Measured at 1 mm spacing: p95 ~0.05 mm, max ~0.2 mm, the max in the creases where tubes
    # meet (the union's SDF has a kink there that trilinear interpolation rounds off).
    assert np.percentile(err, 95) < 0.08, np.percentile(err, 95)
    assert err.max() < 0.3, err.max()
    # Far outside the grid box the value still grows with distance.
    far = jnp.array([500.0, 0.0, 0.0])
    assert float(sdf(gtree, far)) > 400.0
    # The gradient is the contact normal: finite inside the box (it was NaN there, and the wire passed
    # through the walls) and outside it, and along the analytic one near the wall.
    grad = jax.vmap(jax.grad(lambda q, t: sdf(t, q)), in_axes=(0, None))
    g_grid, g_exact = np.asarray(grad(p, gtree)), np.asarray(grad(p, tree))
    assert np.all(np.isfinite(g_grid))
    cos = np.sum(g_grid * g_exact, 1) / (np.linalg.norm(g_grid, axis=1) * np.linalg.norm(g_exact, axis=1))
    angle_deg = np.degrees(np.arccos(np.clip(cos[np.asarray(near)], -1, 1)))
    # (measured at 1 mm spacing: median 2.3, p90 7.6 degrees; up to ~75 at the creases' kinks)
    assert np.median(angle_deg) < 4.0 and np.percentile(angle_deg, 90) < 12.0
    g_far = np.asarray(jax.grad(lambda q: sdf(gtree, q))(far))
    assert np.all(np.isfinite(g_far)) and g_far[0] > 0.9


def _trilinear_np(values, origin, spacing, p):
    """Reference for `sdf_grid`: trilinear interpolation corner by corner, in float64, plus the distance to the
    box outside it."""
    shape = np.array(values.shape)
    g = (p - origin) / spacing
    gc = np.clip(g, 0.0, shape - 1)
    i0 = np.clip(np.floor(gc).astype(int), 0, shape - 2)
    f = gc - i0
    out = np.zeros(len(p))
    for c in np.ndindex(2, 2, 2):
        w = np.prod([f[:, k] if c[k] else 1 - f[:, k] for k in range(3)], axis=0)
        out += w * values[i0[:, 0] + c[0], i0[:, 1] + c[1], i0[:, 2] + c[2]]
    return out + np.linalg.norm(g - gc, axis=1) * spacing


def test_grid_sdf_is_trilinear_interpolation_also_from_a_shared_bank_grid():
    from endojax.anatomy.vessel import index_tree_shared_grid

    bank = with_sdf_grid(arch_mod.make_bank(arch_mod.random_configs(3, seed=1)), spacing_mm=2.0)
    lo, hi = bank.grid.origin_mm[0], bank.grid.origin_mm[0] + 2.0 * (np.array(bank.grid.values_mm.shape[1:]) - 1)
    p = np.random.default_rng(0).uniform(np.asarray(lo) - 8.0, np.asarray(hi) + 8.0, size=(500, 3))  # some outside
    for a in range(3):
        want = _trilinear_np(np.asarray(bank.grid.values_mm[a], np.float64), np.asarray(bank.grid.origin_mm[a]),
                             float(bank.grid.spacing_mm[a]), p)
        shared = jax.jit(lambda q, a=a: sdf(index_tree_shared_grid(bank, a), q))(jnp.asarray(p, jnp.float32))
        copied = jax.jit(lambda q, a=a: sdf(index_tree(bank, a), q))(jnp.asarray(p, jnp.float32))
        np.testing.assert_allclose(np.asarray(shared), want, rtol=1e-5, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(shared), np.asarray(copied))


def test_filleted_grid_samples_the_filleted_lumen():
    """`with_sdf_grid(fillet_mm=...)` keeps the environment's rounded ostia (`sdf_filleted`), not the plain union."""
    from endojax.anatomy.vessel import sdf_filleted

    tree = arch_mod.default_arch()
    gtree = with_sdf_grid(tree, spacing_mm=1.0, fillet_mm=6.0)
    n_branches = int(np.max(np.asarray(tree.seg_branch))) + 1
    idx = jax.random.randint(jax.random.PRNGKey(3), (3000,), 0, tree.node_pos_mm.shape[0])
    dirs = jax.random.normal(jax.random.PRNGKey(4), (3000, 3))
    scale = jax.random.uniform(jax.random.PRNGKey(5), (3000, 1), minval=0.7, maxval=1.3)
    p = tree.node_pos_mm[idx] + dirs / jnp.linalg.norm(dirs, axis=1, keepdims=True) * tree.node_radius_mm[idx][:, None] * scale
    filleted = np.asarray(sdf_filleted(tree, p, 6.0, n_branches))
    near = np.abs(filleted) < 2.0
    err = np.abs(np.asarray(sdf(gtree, p)) - filleted)[near]
    assert np.percentile(err, 95) < 0.08, np.percentile(err, 95)  # (measured 0.06 mm, as the plain grid's)
    blended = near & (np.abs(filleted - np.asarray(sdf(tree, p))) > 0.3)  # where the fillet matters
    assert blended.sum() > 20
    err_b = np.abs(np.asarray(sdf(gtree, p)) - filleted)[blended]
    assert np.median(err_b) < 0.1


def test_closest_centreline():
    tree = y_tree()
    side = tree.branch_names.index("side")
    trunk = tree.branch_names.index("trunk")
    hit = closest_centreline(tree, jnp.array([[12.0, 53.0, 1.0], [0.5, 30.0, 0.0]]))
    np.testing.assert_array_equal(np.asarray(hit.branch), [side, trunk])
    np.testing.assert_allclose(hit.dist_mm, [np.sqrt(2.0), 0.5], atol=1e-5)
    np.testing.assert_allclose(hit.point_mm[1], [0.0, 30.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(hit.arc_mm[1], 30.0, atol=1e-4)


def test_geodesics_match_networkx():
    cfg = arch_mod.ArchConfig(arch_type="IV", seed=5)
    branches, targets = arch_mod.arch_branches(cfg)
    tree = arch_mod.make_arch(cfg)
    # Independent graph built from the generator's branches, nodes keyed by (branch, index).
    g = nx.Graph()
    for b in branches:
        for k in range(len(b.points_mm) - 1):
            g.add_edge((b.name, k), (b.name, k + 1), w=float(np.linalg.norm(b.points_mm[k + 1] - b.points_mm[k])))
        if b.parent is not None:
            pp = next(x for x in branches if x.name == b.parent).points_mm[b.parent_index]
            g.add_edge((b.parent, b.parent_index), (b.name, 0), w=float(np.linalg.norm(b.points_mm[0] - pp)))
    offset = 3  # the generated introducer's nodes come first
    index = {}
    for b in branches:
        for k in range(len(b.points_mm)):
            index[(b.name, k)] = offset + k
        offset += len(b.points_mm)
    for ti, name in enumerate(tree.target_names):
        tnode = int(np.argmin(np.linalg.norm(np.asarray(tree.node_pos_mm) - np.asarray(tree.target_pos_mm[ti]), axis=1)))
        tkey = next(k for k, v in index.items() if v == tnode)
        ref = nx.single_source_dijkstra_path_length(g, tkey, weight="w")
        ours = np.asarray(tree.geo_mm[ti])
        for key, dist in ref.items():
            assert ours[index[key]] == pytest.approx(dist, abs=1e-3), (name, key)


def test_remaining_path_along_target_path():
    tree = arch_mod.default_arch()
    ti = tree.target_index("lcca")
    path = tree.target_path_mm[ti]
    rem = remaining_path(tree, path, ti)
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(jnp.linalg.norm(jnp.diff(path, axis=0), axis=1))])
    expected = tree.target_path_len_mm[ti] - arc
    np.testing.assert_allclose(rem, expected, atol=0.5)
    assert float(rem[-1]) < 0.5
    assert float(remaining_path(tree, tree.insertion_point_mm, ti)) == pytest.approx(float(tree.target_path_len_mm[ti]), abs=1e-3)


def test_introducer_is_lumen_before_insertion():
    tree = arch_mod.default_arch()
    behind = tree.insertion_point_mm - 20.0 * tree.insertion_dir
    assert float(sdf(tree, behind)) == pytest.approx(-1.0, abs=1e-4)


def test_bank_stacking_and_vmap_indexing():
    trees = [arch_mod.make_arch(arch_mod.ArchConfig(arch_type=t, seed=i)) for i, t in enumerate(arch_mod.ARCH_TYPES)]
    bank = stack_trees(trees)
    p = jnp.stack([t.target_pos_mm[3] + 0.5 for t in trees])
    batched = jax.jit(jax.vmap(lambda i, q: sdf(index_tree(bank, i), q)))(jnp.arange(3), p)
    single = jnp.stack([sdf(t, q) for t, q in zip(trees, p)])
    np.testing.assert_allclose(batched, single, atol=1e-6)
    rem = jax.vmap(lambda i, q: remaining_path(index_tree(bank, i), q, 3))(jnp.arange(3), p)
    rem_single = jnp.stack([remaining_path(t, q, 3) for t, q in zip(trees, p)])
    np.testing.assert_allclose(rem, rem_single, atol=1e-4)


@pytest.mark.parametrize(
    "branches, targets, message",
    [
        ([Branch("a", np.array([[0, 0, 0], [0, np.nan, 0], [0, 2, 0]]), np.ones(3))], [Target("t", "a")],
         "branch 'a': non-finite value at point index 1"),
        ([Branch("a", np.array([[0, 0, 0], [0, 1, 0]]), np.array([1.0, -1.0]))], [Target("t", "a")],
         "radius <= 0 at point index 1"),
        ([Branch("a", np.array([[0, 0, 0], [0, 1, 0]]), np.ones(2)),
          Branch("b", np.array([[0, 0, 0], [1, 0, 0]]), np.ones(2), parent="zz", parent_index=0)],
         [Target("t", "a")], "branch 'b': unknown parent 'zz'"),
        ([Branch("a", np.array([[0, 0, 0], [0, 1, 0]]), np.ones(2))], [Target("t", "a", arc_mm=5.0)],
         "target 't': arc 5.0 mm is off branch 'a'"),
        ([Branch("a", np.array([[0, 0, 0], [0, 1, 0]]), np.ones(2))], [Target("t", "q")],
         "target 't': unknown branch 'q'"),
        ([Branch("a", np.array([[0, 0, 0], [0, 1, 0]]), np.ones(2))], [], "at least one target"),
    ],
)
def test_bad_input_is_refused_with_a_message(branches, targets, message):
    with pytest.raises(VesselError, match=message.replace("(", r"\(").replace(")", r"\)")):
        VesselTree.from_branches(branches, targets)



def test_filleted_sdf_rounds_the_ostium_lip_and_is_exact_elsewhere():
    """`sdf_filleted`: the exact union away from junctions, a lumen that only grows, the side branch's lip rounded."""
    from endojax.anatomy.vessel import sdf_filleted

    tree = y_tree()  # trunk radius 8 along y, side branch radius 3 along +x at y = 52
    n_branches = int(np.max(np.asarray(tree.seg_branch))) + 1
    k = 6.0
    rng = np.random.default_rng(0)
    p = rng.uniform([-12.0, -5.0, -12.0], [70.0, 105.0, 12.0], (4000, 3))
    exact = np.asarray(sdf(tree, jnp.asarray(p, jnp.float32)))
    blended = np.asarray(sdf_filleted(tree, jnp.asarray(p, jnp.float32), k, n_branches))
    assert np.all(blended <= exact + 1e-5)  # the lumen only grows...
    assert np.all(exact - blended <= 0.25 * k + 1e-4)  # ...by at most k / 4 (one junction)
    # inside or near a wall, away from the junction (far outside both lumens the values may drop: no contact there)
    far = ((np.abs(p[:, 1] - 52.0) > 3.0 + 8.0 + k) | (p[:, 0] > 8.0 + 2 * k)) & (exact < 2.0)
    np.testing.assert_allclose(blended[far], exact[far], atol=1e-5)
    # the lip: 0.5 mm outside both walls at the corner where the side branch leaves the trunk
    lip = jnp.asarray([8.5, 55.5, 0.0], jnp.float32)
    assert float(sdf(tree, lip)) == pytest.approx(0.5, abs=1e-4)
    assert float(sdf_filleted(tree, lip, k, n_branches)) < 0.0
