"""Matplotlib figures: anatomies in 3D and in the fluoroscopy projection, learning curves (host-side only)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # figures are written to files; no display needed

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from endojax.anatomy import projection  # noqa: E402
from endojax.anatomy.vessel import VesselTree  # noqa: E402

BRANCH_COLOURS = {
    "introducer": "#7f7f7f", "aorta": "#d62728", "bct": "#ff7f0e", "rcca": "#2ca02c",
    "rsa": "#9467bd", "lcca": "#1f77b4", "lsa": "#8c564b",
}


def _colour(name: str, i: int) -> str:
    return BRANCH_COLOURS.get(name, plt.cm.tab10(i % 10))


def _tube_surface(points: np.ndarray, radii: np.ndarray, n_ring: int = 16):
    """Ring vertices (n, n_ring, 3) of a tube along a polyline, for plot_surface."""
    t = np.gradient(points, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True) + 1e-9
    ref = np.where(np.abs(t[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    n1 = np.cross(t, ref)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True) + 1e-9
    n2 = np.cross(t, n1)
    a = np.linspace(0, 2 * np.pi, n_ring)
    ring = np.cos(a)[None, :, None] * n1[:, None] + np.sin(a)[None, :, None] * n2[:, None]
    return points[:, None] + radii[:, None, None] * ring


def draw_vessel_3d(ax, tree: VesselTree, alpha: float = 0.18, labels: bool = True):
    """Draws the lumen as translucent tubes, the centrelines and the targets on a 3D axis."""
    for i, name in enumerate(tree.branch_names):
        pts, r = tree.branch_points(name), tree.branch_radii(name)
        c = _colour(name, i)
        s = _tube_surface(pts, r)
        # Plot z (depth) on the axis that points into the page so y (cranial) stays up.
        ax.plot_surface(s[..., 0], s[..., 2], s[..., 1], color=c, alpha=alpha, linewidth=0, shade=True)
        ax.plot(pts[:, 0], pts[:, 2], pts[:, 1], color=c, lw=1.2)
    if labels:
        tp = np.asarray(tree.target_pos_mm)
        for name, p in zip(tree.target_names, tp):
            ax.scatter(p[0], p[2], p[1], color="k", s=18, depthshade=False)
            ax.text(p[0], p[2], p[1] + 4, name.upper(), fontsize=8, weight="bold")
    ip = np.asarray(tree.insertion_point_mm)
    ax.scatter(ip[0], ip[2], ip[1], marker="^", color="g", s=30, depthshade=False)
    ax.set_xlabel("x (mm, left)")
    ax.set_ylabel("z (mm, posterior)")
    ax.set_zlabel("y (mm, cranial)")
    lo, hi = tree.bounds_mm
    c, h = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - h, c[0] + h)
    ax.set_ylim(c[2] - h, c[2] + h)
    ax.set_zlim(c[1] - h, c[1] + h)


def draw_vessel_2d(ax, tree: VesselTree, rot: np.ndarray, labels: bool = True, fluoro: bool = True):
    """Draws the projected lumen (each segment's silhouette) and labelled targets on a 2D axis.

    With fluoro=True it looks like a contrast-filled angiogram: dark lumen on a light field.
    """
    rot = np.asarray(rot)
    lumen = "#303030" if fluoro else None
    for i, name in enumerate(tree.branch_names):
        pts, r = tree.branch_points(name), tree.branch_radii(name)
        uv = np.asarray(projection.project(pts, rot))
        c = lumen or _colour(name, i)
        a = 1.0 if fluoro else 0.55  # opaque contrast: overlaps must not darken
        for k in range(len(uv) - 1):
            d = uv[k + 1] - uv[k]
            nrm = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-9)
            quad = [uv[k] + nrm * r[k], uv[k + 1] + nrm * r[k + 1], uv[k + 1] - nrm * r[k + 1], uv[k] - nrm * r[k]]
            ax.add_patch(Polygon(quad, closed=True, color=c, alpha=a, lw=0))
        for k in range(len(uv)):
            ax.add_patch(Circle(uv[k], r[k], color=c, alpha=a, lw=0))
        ax.plot(uv[:, 0], uv[:, 1], color=_colour(name, i), lw=0.8)
    if fluoro:
        ax.set_facecolor("#d9d9d9")
    if labels:
        tp = np.asarray(projection.project(np.asarray(tree.target_pos_mm), rot))
        rr = np.asarray(tree.target_radius_mm)
        for name, p, r in zip(tree.target_names, tp, rr):
            ax.add_patch(Circle(p, r, fill=False, color="yellow", lw=1.5))
            ax.text(p[0] + r + 1, p[1], name.upper(), color="k", fontsize=8, weight="bold",
                    bbox=dict(facecolor="white", alpha=0.7, lw=0, pad=1))
    ip = np.asarray(projection.project(np.asarray(tree.insertion_point_mm), rot))
    ax.plot(*ip, marker="^", color="g", ms=7)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("u (mm)")
    ax.set_ylabel("v (mm)")


def vessel_figure(tree: VesselTree, carm: projection.CArm = projection.CArm()):
    """A two-panel figure: 3D anatomy and its fluoroscopy projection."""
    fig = plt.figure(figsize=(12, 6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    draw_vessel_3d(ax3, tree)
    ax3.set_title(f"{tree.name}: 3D")
    ax2 = fig.add_subplot(1, 2, 2)
    draw_vessel_2d(ax2, tree, carm.rotation())
    ax2.set_title(f"projection (LAO {np.degrees(carm.lao_rad):.0f} deg, CRAN {np.degrees(carm.cran_rad):.0f} deg)")
    fig.tight_layout()
    return fig


def training_curve_figure(curve: list[dict], title: str = "", random_success: float | None = None):
    """Deterministic evaluation success against wall clock and against environment steps.

    curve: the evaluations in order, each a dict with `wall_clock_s` [s, compilation included],
    `env_steps` (summed over environments) and `success_rate` in [0, 1] (bench_train's JSON `curve`).
    random_success: a uniform random policy's success on the same seeds, drawn as a dashed line.
    """
    if not curve:
        raise ValueError("training_curve_figure: the curve has no evaluation points")
    wall = np.array([p["wall_clock_s"] for p in curve], dtype=float)
    steps = np.array([p["env_steps"] for p in curve], dtype=float)
    success = 100.0 * np.array([p["success_rate"] for p in curve], dtype=float)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, x, label in ((axes[0], wall / 60.0, "wall clock (min, compilation included)"),
                         (axes[1], steps / 1e6, "environment steps (millions)")):
        ax.plot(x, success, "o-", color="#1f77b4", label="trained (deterministic)")
        if random_success is not None:
            ax.axhline(100.0 * random_success, color="#7f7f7f", ls="--", label="uniform random")
        ax.set_xlabel(label)
        ax.set_xlim(left=0.0)
        ax.set_ylim(-3.0, 103.0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success (%)")
    axes[1].legend(loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def seed_curves_figure(curves: dict, title: str = "", random: dict | None = None,
                       metrics: tuple[str, ...] = ("success_rate", "path_ratio_mean")):
    """Evaluation curves of a seed population against environment steps: each seed thin, their mean bold.

    curves: {seed: [evaluation records in order, each with `env_steps` and the `metrics`]} (the seeds'
    `kind == "eval"` records of metrics.jsonl). random: a uniform random policy's values on the same
    episodes ({metric: value}), drawn dashed. One panel per metric the records carry.
    """
    metrics = tuple(m for m in metrics if all(m in r for c in curves.values() for r in c))
    if not curves or not metrics or not all(curves.values()):
        raise ValueError("seed_curves_figure: need at least one evaluation point per seed")
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 3.6), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        by_step = []  # per seed {env_steps: value}; a resumed run's repeated step keeps its last record
        for i, (seed, c) in enumerate(sorted(curves.items())):
            by_step.append({int(r["env_steps"]): float(r[m]) for r in c})
            steps = sorted(by_step[-1])
            ax.plot(np.array(steps) / 1e6, [by_step[-1][k] for k in steps], "-", lw=1, alpha=0.5,
                    color=plt.cm.tab10(i % 10), label=f"seed {seed}")
        common = sorted(set.intersection(*(set(d) for d in by_step)))
        ax.plot(np.array(common) / 1e6, [np.mean([d[k] for d in by_step]) for k in common], "o-", lw=2.2,
                color="black", label=f"mean of {len(curves)}")
        if random and m in random:
            ax.axhline(random[m], color="#7f7f7f", ls="--", label="uniform random")
        ax.set_xlabel("environment steps per seed (millions)")
        ax.set_ylabel(m.replace("_mean", "").replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0][-1].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig
