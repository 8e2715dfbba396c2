"""The vessel tree: centrelines with radii, their lumen as a signed-distance field, and geodesics.

A `VesselTree` is a pytree of arrays (mm throughout), so it can be closed over, passed into
`jit`, stacked into a bank and indexed under `vmap`. Host-side construction (`from_branches`)
validates the input and precomputes everything that is a gather on the hot path:

* the lumen as a union of round-cone segments (a sphere swept along each centreline segment
  with a linearly varying radius), whose exact signed distance is evaluated per segment;
* an optional trilinear signed-distance grid (`with_sdf_grid`), behind the same `sdf` call;
* geodesic (along-centreline) distances from every centreline node to every target (Dijkstra
  on the branch graph), so `remaining_path` is a closest-segment lookup plus two gathers;
* for each target, the centreline path from the insertion point resampled to a fixed number
  of points (for reference trajectories and plots).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

PAD_FAR_MM = 1.0e6  # padded segments/nodes sit this far away, so min() never picks them
PATH_POINTS = 128  # points per resampled target path


class VesselError(ValueError):
    """Raised for an anatomy that cannot be built; the message says what and where."""


@dataclasses.dataclass(frozen=True)
class Branch:
    """One vessel branch, host-side input to `VesselTree.from_branches`.

    Attributes:
      name: unique branch name (e.g. "aorta", "bct").
      points_mm: (n, 3) centreline points, ordered away from the insertion site.
      radii_mm: (n,) lumen radius at each point.
      parent: name of the branch it leaves from (None for the root branch).
      parent_index: index of the parent's centreline point where it leaves.
    """

    name: str
    points_mm: np.ndarray
    radii_mm: np.ndarray
    parent: str | None = None
    parent_index: int | None = None


@dataclasses.dataclass(frozen=True)
class Target:
    """A named target: a point on a branch centreline and a reach radius.

    Attributes:
      name: target name (e.g. "lcca").
      branch: branch the target lies on.
      arc_mm: arc length along that branch from its first point; None means its last point.
      reach_radius_mm: the tip counts as arrived within this 3D distance.
    """

    name: str
    branch: str
    arc_mm: float | None = None
    reach_radius_mm: float = 5.0


@struct.dataclass
class SdfGrid:
    """A signed-distance grid sampled at `origin_mm + spacing_mm * (i, j, k)`.

    Attributes:
      values_mm: (Gx, Gy, Gz) signed distance at the grid nodes.
      origin_mm: (3,) position of node (0, 0, 0).
      spacing_mm: () node spacing.
      bank_index: None, or () int32: ``values_mm`` is a bank's (A, Gx, Gy, Gz) and this grid is anatomy
        ``bank_index`` of it (`index_tree_shared_grid`: gathers from the bank instead of copying a grid).
    """

    values_mm: jax.Array
    origin_mm: jax.Array
    spacing_mm: jax.Array
    bank_index: jax.Array | None = None


@struct.dataclass
class VesselTree:
    """A vessel anatomy as arrays. S segments, N nodes, T targets, P = PATH_POINTS.

    Attributes:
      node_pos_mm: (N, 3) centreline nodes.
      node_radius_mm: (N,) lumen radius at each node.
      node_branch: (N,) int32 branch index of each node.
      node_arc_mm: (N,) arc length of each node along its branch.
      seg_nodes: (S, 2) int32 node indices of each segment's ends (a, b).
      seg_a_mm, seg_b_mm: (S, 3) segment ends.
      seg_ra_mm, seg_rb_mm: (S,) radii at the ends.
      seg_branch: (S,) int32 branch index of each segment.
      geo_mm: (T, N) geodesic distance from each node to each target.
      target_pos_mm: (T, 3) target points (on a centreline node).
      target_radius_mm: (T,) reach radii.
      target_path_mm: (T, P, 3) centreline path insertion -> target, resampled uniformly.
      target_path_len_mm: (T,) geodesic length of that path.
      insertion_point_mm: (3,) where the wire enters the vessel (introducer's distal end).
      insertion_dir: (3,) unit insertion direction.
      grid: optional `SdfGrid`; when present `sdf` samples it instead of the segments.
      branch_names, branch_parents, target_names, name: static metadata.
    """

    node_pos_mm: jax.Array
    node_radius_mm: jax.Array
    node_branch: jax.Array
    node_arc_mm: jax.Array
    seg_nodes: jax.Array
    seg_a_mm: jax.Array
    seg_b_mm: jax.Array
    seg_ra_mm: jax.Array
    seg_rb_mm: jax.Array
    seg_branch: jax.Array
    geo_mm: jax.Array
    target_pos_mm: jax.Array
    target_radius_mm: jax.Array
    target_path_mm: jax.Array
    target_path_len_mm: jax.Array
    insertion_point_mm: jax.Array
    insertion_dir: jax.Array
    grid: SdfGrid | None = None
    branch_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    branch_parents: tuple[int, ...] = struct.field(pytree_node=False, default=())
    target_names: tuple[str, ...] = struct.field(pytree_node=False, default=())
    name: str = struct.field(pytree_node=False, default="vessel")

    # ----------------------------------------------------------------- construction
    @staticmethod
    def from_branches(
        branches: Sequence[Branch],
        targets: Sequence[Target],
        insertion_dir: Sequence[float] | None = None,
        introducer_length_mm: float = 30.0,
        introducer_radius_mm: float = 1.0,
        name: str = "vessel",
    ) -> "VesselTree":
        """Builds a tree from host-side branches; the first branch is the root.

        The root's first point is the insertion point. A straight introducer branch
        (named "introducer") of `introducer_length_mm` is added before it along
        `insertion_dir` (default: the root's initial direction), so the part of the wire not
        yet inserted lies in a lumen too.

        Raises:
          VesselError: on NaN/inf, bad shapes, non-positive radii, duplicate or unknown names,
            a parent index out of range, or a target that is off its branch.
        """
        if not branches:
            raise VesselError("no branches given")
        names = [b.name for b in branches]
        if len(set(names)) != len(names):
            raise VesselError(f"duplicate branch names in {names}")
        if "introducer" in names:
            raise VesselError("'introducer' is reserved for the generated introducer branch")
        pts_list, rad_list = [], []
        for b in branches:
            p = np.asarray(b.points_mm, dtype=np.float64)
            r = np.asarray(b.radii_mm, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
                raise VesselError(f"branch '{b.name}': points must have shape (n>=2, 3), got {p.shape}")
            if r.shape != (p.shape[0],):
                raise VesselError(f"branch '{b.name}': radii must have shape ({p.shape[0]},), got {r.shape}")
            bad = ~np.isfinite(p).all(axis=1) | ~np.isfinite(r)
            if bad.any():
                raise VesselError(f"branch '{b.name}': non-finite value at point index {int(np.argmax(bad))}")
            if (r <= 0).any():
                raise VesselError(f"branch '{b.name}': radius <= 0 at point index {int(np.argmax(r <= 0))}")
            step = np.linalg.norm(np.diff(p, axis=0), axis=1)
            if (step < 1e-6).any():
                raise VesselError(f"branch '{b.name}': repeated point at index {int(np.argmax(step < 1e-6)) + 1}")
            pts_list.append(p)
            rad_list.append(r)
        if branches[0].parent is not None:
            raise VesselError(f"the first branch '{branches[0].name}' is the root and must have no parent")

        d0 = pts_list[0][1] - pts_list[0][0]
        ins_dir = np.asarray(insertion_dir if insertion_dir is not None else d0, dtype=np.float64)
        if not np.isfinite(ins_dir).all() or np.linalg.norm(ins_dir) < 1e-9:
            raise VesselError(f"insertion_dir must be a finite non-zero vector, got {ins_dir}")
        ins_dir = ins_dir / np.linalg.norm(ins_dir)
        ins_pt = pts_list[0][0]
        intro_pts = ins_pt[None] - ins_dir[None] * np.linspace(introducer_length_mm, 0.0, 4)[:-1, None]
        intro = Branch("introducer", intro_pts, np.full(len(intro_pts), introducer_radius_mm))

        # Node table: introducer first, then the branches in order.
        all_b = [intro] + list(branches)
        all_p = [intro.points_mm] + pts_list
        all_r = [intro.radii_mm] + rad_list
        offsets = np.cumsum([0] + [len(p) for p in all_p])
        idx = {b.name: i for i, b in enumerate(all_b)}
        node_pos = np.concatenate(all_p)
        node_rad = np.concatenate(all_r)
        node_branch = np.concatenate([np.full(len(p), i) for i, p in enumerate(all_p)])
        node_arc = np.concatenate(
            [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]) for p in all_p]
        )
        seg_nodes, seg_ra, seg_rb, seg_branch = [], [], [], []
        parents = []
        for i, b in enumerate(all_b):
            o = offsets[i]
            n = len(all_p[i])
            for k in range(n - 1):
                seg_nodes.append((o + k, o + k + 1))
                seg_ra.append(all_r[i][k])
                seg_rb.append(all_r[i][k + 1])
                seg_branch.append(i)
            if b.name == "introducer":
                parents.append(-1)
                # The introducer's last point joins the root's first point.
                seg_nodes.append((o + n - 1, offsets[1]))
                seg_ra.append(all_r[i][-1])
                seg_rb.append(all_r[i][-1])
                seg_branch.append(i)
            elif i == 1:
                parents.append(0)
            else:
                if b.parent not in idx or b.parent == "introducer":
                    raise VesselError(f"branch '{b.name}': unknown parent '{b.parent}'")
                pi = idx[b.parent]
                if pi >= i:
                    raise VesselError(f"branch '{b.name}': parent '{b.parent}' must come before it")
                if b.parent_index is None or not 0 <= b.parent_index < len(all_p[pi]):
                    raise VesselError(
                        f"branch '{b.name}': parent_index {b.parent_index} out of range for "
                        f"'{b.parent}' with {len(all_p[pi])} points"
                    )
                parents.append(pi)
                # Connector from the parent's centreline to the branch's first point, with
                # the branch's own radius so it does not bulge the parent.
                seg_nodes.append((offsets[pi] + b.parent_index, o))
                seg_ra.append(all_r[i][0])
                seg_rb.append(all_r[i][0])
                seg_branch.append(i)
        seg_nodes = np.asarray(seg_nodes, dtype=np.int64)
        seg_len = np.linalg.norm(node_pos[seg_nodes[:, 1]] - node_pos[seg_nodes[:, 0]], axis=1)
        keep = seg_len > 1e-6  # a branch that starts exactly on its parent's node needs no connector
        seg_nodes = seg_nodes[keep]
        seg_ra = np.asarray(seg_ra)[keep]
        seg_rb = np.asarray(seg_rb)[keep]
        seg_branch = np.asarray(seg_branch)[keep]
        seg_len = seg_len[keep]

        n_nodes = len(node_pos)
        graph = csr_matrix(
            (np.concatenate([seg_len, seg_len]), (np.concatenate([seg_nodes[:, 0], seg_nodes[:, 1]]),
                                                  np.concatenate([seg_nodes[:, 1], seg_nodes[:, 0]]))),
            shape=(n_nodes, n_nodes),
        )
        # Zero-length joins (a branch starting on its parent's node) become explicit edges.
        join_rows, join_cols = [], []
        for i, b in enumerate(all_b[2:], start=2):
            pn = offsets[idx[b.parent]] + b.parent_index
            if np.linalg.norm(node_pos[pn] - node_pos[offsets[i]]) <= 1e-6:
                join_rows += [pn, offsets[i]]
                join_cols += [offsets[i], pn]
        if join_rows:
            graph = graph + csr_matrix((np.full(len(join_rows), 1e-9), (join_rows, join_cols)), shape=graph.shape)

        t_names, t_nodes, t_rad = [], [], []
        for t in targets:
            if t.branch not in idx or t.branch == "introducer":
                raise VesselError(f"target '{t.name}': unknown branch '{t.branch}' (branches: {names})")
            if t.name in t_names:
                raise VesselError(f"duplicate target name '{t.name}'")
            bi = idx[t.branch]
            arcs = node_arc[offsets[bi]:offsets[bi + 1]]
            arc = arcs[-1] if t.arc_mm is None else float(t.arc_mm)
            if not np.isfinite(arc) or arc < 0 or arc > arcs[-1] + 1e-6:
                raise VesselError(
                    f"target '{t.name}': arc {arc} mm is off branch '{t.branch}' (length {arcs[-1]:.1f} mm)"
                )
            if not t.reach_radius_mm > 0:
                raise VesselError(f"target '{t.name}': reach radius must be > 0, got {t.reach_radius_mm}")
            t_names.append(t.name)
            t_nodes.append(offsets[bi] + int(np.argmin(np.abs(arcs - arc))))
            t_rad.append(t.reach_radius_mm)
        if not t_names:
            raise VesselError("at least one target is required")

        dist, pred = dijkstra(graph, directed=False, indices=np.asarray(t_nodes), return_predecessors=True)
        if not np.isfinite(dist).all():
            raise VesselError("the branch graph is not connected")
        root = offsets[1]
        paths, path_len = [], []
        for ti, tn in enumerate(t_nodes):
            chain = [root]
            while chain[-1] != tn:
                chain.append(pred[ti, chain[-1]])
            paths.append(_resample_polyline(node_pos[chain], PATH_POINTS))
            path_len.append(dist[ti, root])

        f32 = lambda a: jnp.asarray(np.asarray(a), dtype=jnp.float32)
        i32 = lambda a: jnp.asarray(np.asarray(a), dtype=jnp.int32)
        return VesselTree(
            node_pos_mm=f32(node_pos),
            node_radius_mm=f32(node_rad),
            node_branch=i32(node_branch),
            node_arc_mm=f32(node_arc),
            seg_nodes=i32(seg_nodes),
            seg_a_mm=f32(node_pos[seg_nodes[:, 0]]),
            seg_b_mm=f32(node_pos[seg_nodes[:, 1]]),
            seg_ra_mm=f32(seg_ra),
            seg_rb_mm=f32(seg_rb),
            seg_branch=i32(seg_branch),
            geo_mm=f32(dist),
            target_pos_mm=f32(node_pos[t_nodes]),
            target_radius_mm=f32(t_rad),
            target_path_mm=f32(np.stack(paths)),
            target_path_len_mm=f32(path_len),
            insertion_point_mm=f32(ins_pt),
            insertion_dir=f32(ins_dir),
            grid=None,
            branch_names=tuple(b.name for b in all_b),
            branch_parents=tuple(parents),
            target_names=tuple(t_names),
            name=name,
        )

    # ------------------------------------------------------------------- accessors
    def target_index(self, name: str) -> int:
        """Index of a named target; raises KeyError listing the known names."""
        if name not in self.target_names:
            raise KeyError(f"unknown target '{name}' in '{self.name}'; known: {list(self.target_names)}")
        return self.target_names.index(name)

    def branch_points(self, name: str) -> np.ndarray:
        """(n, 3) host copy of one branch's centreline nodes, for plots and export."""
        bi = self.branch_names.index(name)
        return np.asarray(self.node_pos_mm)[np.asarray(self.node_branch) == bi]

    def branch_radii(self, name: str) -> np.ndarray:
        """(n,) host copy of one branch's radii."""
        bi = self.branch_names.index(name)
        return np.asarray(self.node_radius_mm)[np.asarray(self.node_branch) == bi]

    @property
    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned box (lo, hi) containing the whole lumen."""
        a = np.concatenate([np.asarray(self.seg_a_mm), np.asarray(self.seg_b_mm)])
        r = np.concatenate([np.asarray(self.seg_ra_mm), np.asarray(self.seg_rb_mm)])
        real = np.abs(a).max(axis=1) < PAD_FAR_MM / 2
        return (a[real] - r[real, None]).min(0), (a[real] + r[real, None]).max(0)


def _resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """(m, 3) polyline -> (n, 3) points uniformly spaced in arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, points[:, k]) for k in range(3)], axis=1)


# ----------------------------------------------------------------------- the SDF
def _round_cone_sdf(p, a, b, ra, rb):
    """Exact signed distance from p (3,) to round cones a->b with end radii ra, rb.

    Derivation, in the (radial x, axial y) half-plane with sphere centres at y=0 and y=L:
    the cone's side is tangent to both spheres with normal (cos phi, sin phi), where
    sin phi = (ra - rb) / L. With q = -x sin phi + y cos phi the coordinate along the side,
    the nearest feature is sphere a (q < 0), sphere b (q > L cos phi), or the side.
    On the axis this gives exactly minus the linearly interpolated radius.

    Args:
      p: (3,); a, b: (S, 3); ra, rb: (S,).
    Returns:
      (S,) signed distances, and (S,) axial fraction t in [0, 1] of the nearest axis point.
    """
    ba = b - a
    length = jnp.linalg.norm(ba, axis=-1)
    u = ba / jnp.maximum(length, 1e-9)[:, None]
    pa = p[None, :] - a
    y = jnp.sum(pa * u, axis=-1)
    x = jnp.sqrt(jnp.maximum(jnp.sum(pa * pa, axis=-1) - y * y, 0.0) + 1e-12)
    sin_phi = jnp.clip((ra - rb) / jnp.maximum(length, 1e-9), -0.999, 0.999)
    cos_phi = jnp.sqrt(1.0 - sin_phi * sin_phi)
    q = -x * sin_phi + y * cos_phi
    d_a = jnp.sqrt(jnp.sum(pa * pa, axis=-1) + 1e-12) - ra
    pb = p[None, :] - b
    d_b = jnp.sqrt(jnp.sum(pb * pb, axis=-1) + 1e-12) - rb
    d_side = x * cos_phi + y * sin_phi - ra
    d = jnp.where(q < 0.0, d_a, jnp.where(q > length * cos_phi, d_b, d_side))
    t = jnp.clip(y / jnp.maximum(length, 1e-9), 0.0, 1.0)
    return d, t


def sdf_segments(tree: VesselTree, p: jax.Array) -> jax.Array:
    """Analytic signed distance (mm, negative inside) of p (..., 3) to the union of tubes."""
    flat = p.reshape(-1, 3)
    d = jax.vmap(lambda q: _round_cone_sdf(q, tree.seg_a_mm, tree.seg_b_mm, tree.seg_ra_mm, tree.seg_rb_mm)[0].min())(flat)
    return d.reshape(p.shape[:-1])


def smooth_min(a: jax.Array, b: jax.Array, k: float) -> jax.Array:
    """Quadratic smooth minimum: min(a, b) - k/4 h^2, h = max(k - |a - b|, 0) / k; exactly min where |a - b| >= k."""
    h = jnp.maximum(k - jnp.abs(a - b), 0.0) / k
    return jnp.minimum(a, b) - 0.25 * k * h * h


def sdf_filleted(tree: VesselTree, p: jax.Array, fillet_mm: float, n_branches: int) -> jax.Array:
    """The round-cone union with the edges where branches meet rounded off (mm, negative inside), p (..., 3).

    The plain union (`sdf_segments`) is exact, but where a branch leaves its parent the wall has a knife edge
    (the ostium's lip, and the crotch where two branches part): the union of two tubes keeps both walls up to
    their intersection curve. Real ostia are rounded. Here each branch's own union is taken first (exact along
    the branch), then branches 1, 2, ... (branch 0, the introducer, is joined with a plain min) are combined in
    index order by `smooth_min` with radius ``fillet_mm``: wherever the branches' values differ by more than
    fillet_mm (inside and near the walls away from the junctions) it is the exact union; at an edge the lumen
    grows by at most fillet_mm / 4 per junction, rounding the lip over about fillet_mm. Far outside every lumen
    the values may drop too (no contact looks there). It is not an exact distance inside the blend (the
    gradient's norm drops below 1 there).
    ``n_branches`` (static): 1 + the largest ``seg_branch``; padded segments (branch -1) never count.
    """
    flat = p.reshape(-1, 3)
    member = tree.seg_branch[None, :] == jnp.arange(n_branches)[:, None]  # (B, S)

    def one(q):
        d = _round_cone_sdf(q, tree.seg_a_mm, tree.seg_b_mm, tree.seg_ra_mm, tree.seg_rb_mm)[0]
        per_branch = jnp.min(jnp.where(member, d[None, :], PAD_FAR_MM), axis=1)  # (B,)
        out = per_branch[1] if n_branches > 1 else per_branch[0]
        for i in range(2, n_branches):
            out = smooth_min(out, per_branch[i], fillet_mm)
        return jnp.minimum(out, per_branch[0])

    return jax.vmap(one)(flat).reshape(p.shape[:-1])


def sdf_grid(grid: SdfGrid, p: jax.Array) -> jax.Array:
    """Trilinear sample of a signed-distance grid at p (..., 3); outside the box the value at
    the nearest box point plus the distance to the box, so it stays positive and grows."""
    shape = jnp.asarray(grid.values_mm.shape[-3:])
    g = (p - grid.origin_mm) / grid.spacing_mm
    gc = jnp.clip(g, 0.0, (shape - 1).astype(g.dtype))
    d2 = jnp.sum((g - gc) ** 2, axis=-1)
    # (not jnp.linalg.norm: inside the box g - gc = 0, where sqrt's derivative is infinite and the chain
    # rule's 0 * inf made the whole SDF gradient, the contact normal, NaN)
    outside = jnp.where(d2 > 0.0, jnp.sqrt(jnp.where(d2 > 0.0, d2, 1.0)), 0.0) * grid.spacing_mm
    i0 = jnp.clip(jnp.floor(gc).astype(jnp.int32), 0, shape - 2)
    f = gc - i0
    # The 8 corners of each query's cell as one (2, 2, 2) slice: one gather instead of eight (on the CPU the
    # eight were a fifth of an env step; on a GPU each is a kernel launch per query round).
    v = grid.values_mm
    lead = p.shape[:-1]
    idx = i0.reshape(-1, 3)
    if grid.bank_index is None:
        cube = jax.vmap(lambda i: jax.lax.dynamic_slice(v, (i[0], i[1], i[2]), (2, 2, 2)))(idx)
    else:
        b = grid.bank_index
        cube = jax.vmap(lambda i: jax.lax.dynamic_slice(v, (b, i[0], i[1], i[2]), (1, 2, 2, 2))[0])(idx)
    cube = cube.reshape(lead + (2, 2, 2))
    acc = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = (
                    (f[..., 0] if dx else 1 - f[..., 0])
                    * (f[..., 1] if dy else 1 - f[..., 1])
                    * (f[..., 2] if dz else 1 - f[..., 2])
                )
                acc = acc + w * cube[..., dx, dy, dz]
    return acc + outside


def sdf(tree: VesselTree, p: jax.Array) -> jax.Array:
    """Signed distance (mm) from p (..., 3) to the lumen wall; negative inside.

    Uses the tree's signed-distance grid when it has one (`with_sdf_grid`, or an imported
    mesh), else the exact union of round-cone segments. Differentiable; its gradient is the
    outward wall normal (unit norm away from the medial axis).
    """
    if tree.grid is not None:
        return sdf_grid(tree.grid, p)
    return sdf_segments(tree, p)


def sdf_normal(tree: VesselTree, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Signed distance (...,) and unit outward normal (..., 3) at p (..., 3)."""
    flat = p.reshape(-1, 3)
    d, g = jax.vmap(jax.value_and_grad(lambda q: sdf(tree, q)))(flat)
    n = g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-9)
    return d.reshape(p.shape[:-1]), n.reshape(p.shape)


def _round_cone_sdf_np(p: np.ndarray, a, b, ra, rb) -> np.ndarray:
    """`_round_cone_sdf` for one segment in float64 numpy: p (..., 3) -> (...) mm (same derivation)."""
    ba = b - a
    length = max(float(np.linalg.norm(ba)), 1e-9)
    u = ba / length
    pa = p - a
    y = pa @ u
    pa2 = np.einsum("...k,...k->...", pa, pa)
    x = np.sqrt(np.maximum(pa2 - y * y, 0.0) + 1e-12)
    sin_phi = float(np.clip((ra - rb) / length, -0.999, 0.999))
    cos_phi = np.sqrt(1.0 - sin_phi * sin_phi)
    q = -x * sin_phi + y * cos_phi
    pb = p - b
    d_a = np.sqrt(pa2 + 1e-12) - ra
    d_b = np.sqrt(np.einsum("...k,...k->...", pb, pb) + 1e-12) - rb
    d_side = x * cos_phi + y * sin_phi - ra
    return np.where(q < 0.0, d_a, np.where(q > length * cos_phi, d_b, d_side))


def grid_values(tree: VesselTree, origin_mm: np.ndarray, shape: tuple[int, int, int], spacing_mm: float,
                band_mm: float, fillet_mm: float = 0.0) -> np.ndarray:
    """(Gx, Gy, Gz) float32 SDF of the round-cone union at the nodes ``origin + spacing * (i, j, k)``.

    Each segment is evaluated only on the nodes of its bounding box grown by ``band_mm`` and min-reduced into
    the grid, so the values are the analytic union's (to float32) wherever any wall lies within ``band_mm``;
    nodes farther than that from every segment are set to ``band_mm`` (they lie outside the lumen, beyond
    any wire that has not already failed). Why not the jitted union at every node: that evaluates every segment
    at every node (131 x 3.1M for the default arch, 2 minutes on a 2-core CPU); this takes a few seconds.
    ``fillet_mm`` > 0: the values of `sdf_filleted` instead (each branch's union, then the branches joined by
    the same smooth minimum), so a grid keeps the environment's rounded ostia.
    """
    origin = np.asarray(origin_mm, dtype=np.float64)
    shape = tuple(int(v) for v in shape)
    sa, sb = np.asarray(tree.seg_a_mm, np.float64), np.asarray(tree.seg_b_mm, np.float64)
    ra, rb = np.asarray(tree.seg_ra_mm, np.float64), np.asarray(tree.seg_rb_mm, np.float64)
    real = np.nonzero(np.abs(sa).max(axis=1) < PAD_FAR_MM / 2)[0]
    hi_idx = np.asarray(shape) - 1
    # (finite "no segment near" value: the smooth minimum of two infinities would be NaN)
    empty = 1e4

    def union(segments) -> np.ndarray:
        vals = np.full(shape, empty)
        for k in segments:
            r = max(ra[k], rb[k]) + band_mm
            lo = np.clip(np.floor((np.minimum(sa[k], sb[k]) - r - origin) / spacing_mm), 0, hi_idx).astype(int)
            hi = np.clip(np.ceil((np.maximum(sa[k], sb[k]) + r - origin) / spacing_mm), 0, hi_idx).astype(int)
            axes = [origin[j] + spacing_mm * np.arange(lo[j], hi[j] + 1) for j in range(3)]
            pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
            box = tuple(slice(lo[j], hi[j] + 1) for j in range(3))
            vals[box] = np.minimum(vals[box], _round_cone_sdf_np(pts, sa[k], sb[k], ra[k], rb[k]))
        return vals

    if fillet_mm <= 0.0:
        vals = union(real)
    else:  # the order of `sdf_filleted`: branches 1, 2, ... smoothly, then the introducer (0) plainly
        branch = np.asarray(tree.seg_branch)[real]
        n_branches = int(branch.max()) + 1

        def per(i):
            return union(real[branch == i])

        vals = per(1) if n_branches > 1 else per(0)
        for i in range(2, n_branches):
            vals = np.asarray(smooth_min(vals, per(i), fillet_mm), np.float64)
        vals = np.minimum(vals, per(0))
    return np.minimum(vals, band_mm).astype(np.float32)


def with_sdf_grid(tree: VesselTree, spacing_mm: float = 1.0, margin_mm: float = 4.0,
                  bounds_mm: tuple[np.ndarray, np.ndarray] | None = None, fillet_mm: float = 0.0) -> VesselTree:
    """Returns the tree with a signed-distance grid sampled from its analytic SDF (`grid_values`).

    The box is the lumen's bounds grown by ``margin_mm`` (or ``bounds_mm`` = (lo, hi), e.g. one box shared by
    a bank so the grids stack); values are exact within ``margin_mm`` of any wall. A stacked bank
    (`stack_trees`) gets one grid per anatomy in the union of their boxes. Memory is (extent / spacing)^3
    float32 values: an arch at 1 mm is about 10 MB. ``fillet_mm`` > 0 samples `sdf_filleted` (`grid_values`).
    """
    if tree.insertion_point_mm.ndim == 2:  # a bank
        trees = [index_tree(tree, i) for i in range(tree.insertion_point_mm.shape[0])]
        if bounds_mm is None:
            boxes = [t.bounds_mm for t in trees]
            bounds_mm = (np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0))
        grids = [with_sdf_grid(t, spacing_mm, margin_mm, bounds_mm, fillet_mm).grid for t in trees]
        return tree.replace(grid=jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *grids))
    lo, hi = tree.bounds_mm if bounds_mm is None else (np.asarray(bounds_mm[0]), np.asarray(bounds_mm[1]))
    lo, hi = lo - margin_mm, hi + margin_mm
    n = np.ceil((hi - lo) / spacing_mm).astype(int) + 1
    vals = grid_values(tree, lo, tuple(n), spacing_mm, max(margin_mm, 2.0 * spacing_mm), fillet_mm)
    grid = SdfGrid(
        values_mm=jnp.asarray(vals, dtype=jnp.float32),
        origin_mm=jnp.asarray(lo, dtype=jnp.float32),
        spacing_mm=jnp.asarray(spacing_mm, dtype=jnp.float32),
    )
    return tree.replace(grid=grid)


# -------------------------------------------------------------- centreline queries
@struct.dataclass
class CentrelineHit:
    """Result of `closest_centreline` for points of shape (...,).

    Attributes:
      point_mm: (..., 3) the centreline point.
      segment: (...,) int32 segment index.
      branch: (...,) int32 branch index.
      t: (...,) fraction along the segment.
      arc_mm: (...,) arc position along the branch.
      dist_mm: (...,) distance d_C from the query point to that centreline point.
    """

    point_mm: jax.Array
    segment: jax.Array
    branch: jax.Array
    t: jax.Array
    arc_mm: jax.Array
    dist_mm: jax.Array


def closest_centreline(tree: VesselTree, p: jax.Array) -> CentrelineHit:
    """The nearest centreline point (over all segment axes) for p (..., 3).

    Plain nearest-axis distance keeps `remaining_path` exact and monotone along a centreline
    path, including the first millimetres of a branch that still run inside its parent.
    """
    flat = p.reshape(-1, 3)
    ab = tree.seg_b_mm - tree.seg_a_mm
    ab2 = jnp.maximum(jnp.sum(ab * ab, axis=-1), 1e-12)

    def one(q):
        t = jnp.clip(jnp.sum((q[None] - tree.seg_a_mm) * ab, axis=-1) / ab2, 0.0, 1.0)
        c_all = tree.seg_a_mm + t[:, None] * ab
        s = jnp.argmin(jnp.sum((q[None] - c_all) ** 2, axis=-1))
        c = c_all[s]
        na, nb = tree.seg_nodes[s, 0], tree.seg_nodes[s, 1]
        arc_a, arc_b = tree.node_arc_mm[na], tree.node_arc_mm[nb]
        same = tree.node_branch[na] == tree.node_branch[nb]
        # Connector segments start on the parent; their arc runs from 0 at the branch start.
        arc = jnp.where(same, arc_a + t[s] * (arc_b - arc_a), 0.0)
        return CentrelineHit(c, s.astype(jnp.int32), tree.seg_branch[s], t[s], arc, jnp.linalg.norm(q - c))

    hit = jax.vmap(one)(flat)
    return jax.tree_util.tree_map(lambda x: x.reshape(p.shape[:-1] + x.shape[1:]), hit)


def remaining_path(tree: VesselTree, p: jax.Array, target: jax.Array | int) -> jax.Array:
    """Geodesic distance (mm) along the centreline from p (..., 3) to target index `target`.

    p is first mapped to its centreline point (`closest_centreline`), then the remaining
    length is the shorter way out of that segment: t*L + geo(a) or (1-t)*L + geo(b).
    """
    hit = closest_centreline(tree, p)
    na = tree.seg_nodes[hit.segment, 0]
    nb = tree.seg_nodes[hit.segment, 1]
    length = jnp.linalg.norm(tree.seg_b_mm[hit.segment] - tree.seg_a_mm[hit.segment], axis=-1)
    geo = tree.geo_mm[target]
    return jnp.minimum(hit.t * length + geo[na], (1.0 - hit.t) * length + geo[nb])


def path_ratio(remaining_mm: jax.Array, initial_mm: jax.Array) -> jax.Array:
    """1 - remaining / initial geodesic path length (1 at the target, 0 at the start)."""
    return 1.0 - remaining_mm / jnp.maximum(initial_mm, 1e-6)


# --------------------------------------------------------------------- banks
def stack_trees(trees: Sequence[VesselTree]) -> VesselTree:
    """Stacks trees with the same branch and target names into one batched tree (leading axis).

    Segment and node tables are padded to the largest tree (padding sits PAD_FAR_MM away and
    never wins a min). Grids must have equal shapes (build them with the same box) or be absent.
    Index one anatomy with `jax.tree_util.tree_map(lambda x: x[i], bank)` under `vmap`.
    """
    if not trees:
        raise VesselError("no trees to stack")
    t0 = trees[0]
    for t in trees[1:]:
        if t.target_names != t0.target_names:
            raise VesselError(f"target names differ: {t.target_names} vs {t0.target_names}")
    n_seg = max(t.seg_a_mm.shape[0] for t in trees)
    n_node = max(t.node_pos_mm.shape[0] for t in trees)

    def pad(t: VesselTree) -> VesselTree:
        ds = n_seg - t.seg_a_mm.shape[0]
        dn = n_node - t.node_pos_mm.shape[0]
        far = jnp.full((ds, 3), PAD_FAR_MM, jnp.float32)
        farn = jnp.full((dn, 3), PAD_FAR_MM, jnp.float32)
        last = t.node_pos_mm.shape[0] - 1
        return t.replace(
            node_pos_mm=jnp.concatenate([t.node_pos_mm, farn]),
            node_radius_mm=jnp.concatenate([t.node_radius_mm, jnp.ones(dn, jnp.float32)]),
            node_branch=jnp.concatenate([t.node_branch, jnp.full(dn, -1, jnp.int32)]),
            node_arc_mm=jnp.concatenate([t.node_arc_mm, jnp.zeros(dn, jnp.float32)]),
            seg_nodes=jnp.concatenate([t.seg_nodes, jnp.full((ds, 2), last, jnp.int32)]),
            seg_a_mm=jnp.concatenate([t.seg_a_mm, far]),
            seg_b_mm=jnp.concatenate([t.seg_b_mm, far + 1.0]),
            seg_ra_mm=jnp.concatenate([t.seg_ra_mm, jnp.ones(ds, jnp.float32)]),
            seg_rb_mm=jnp.concatenate([t.seg_rb_mm, jnp.ones(ds, jnp.float32)]),
            seg_branch=jnp.concatenate([t.seg_branch, jnp.full(ds, -1, jnp.int32)]),
            geo_mm=jnp.concatenate([t.geo_mm, jnp.full((t.geo_mm.shape[0], dn), PAD_FAR_MM, jnp.float32)], axis=1),
        )

    padded = [pad(t).replace(branch_names=(), branch_parents=(), name="bank") for t in trees]
    if len({p.grid is None for p in padded}) != 1:
        raise VesselError("either all trees or none must have an SDF grid")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)


def index_tree(bank: VesselTree, i: jax.Array | int) -> VesselTree:
    """One anatomy of a stacked bank (works under jit/vmap with a traced index)."""
    return jax.tree_util.tree_map(lambda x: x[i], bank)


def index_tree_shared_grid(bank: VesselTree, i: jax.Array | int) -> VesselTree:
    """`index_tree`, except that the SDF grid stays the bank's and is gathered from by index in `sdf`.

    Why: under `vmap` with a traced index, `index_tree` copies each environment's whole grid (10 MB per
    arch at 1 mm: 40 GB for 4,096 environments) unless XLA fuses the copy away; this gathers only the 8
    corners of each query.
    """
    if bank.grid is None:
        return index_tree(bank, i)
    one = index_tree(bank.replace(grid=None), i)
    g = bank.grid
    return one.replace(grid=SdfGrid(values_mm=g.values_mm, origin_mm=g.origin_mm[i], spacing_mm=g.spacing_mm[i],
                                    bank_index=jnp.asarray(i, jnp.int32)))
