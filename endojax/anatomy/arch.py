"""Procedural aortic arches: branching-pattern variants from a seed, and banks for vmap.

Arch types name the branching pattern of the great vessels, as in published arch-variant
models (e.g. the arch generator of the stEVE framework, Karstensen et al. 2023):

* ``"I"``: the normal three-vessel arch: brachiocephalic trunk (BCT, which divides into the
  right common carotid RCCA and right subclavian RSA), left common carotid (LCCA) and left
  subclavian (LSA) leave the arch separately. About 80% of people (meta-analysis of 23,882
  arches: Popieluszko et al., J Vasc Surg 2018, 68(1):298-306).
* ``"II"``: common origin of the BCT and the LCCA (the LCCA leaves the very root of the BCT):
  about 13% (Layton et al., AJNR 2006, 27(7):1541-1542, "bovine arch" misnomer).
* ``"IV"``: the LCCA leaves the BCT itself, 15-25 mm above the BCT origin: about 9% (Layton 2006).

Geometry (anatomy frame of `projection`: x to the patient's left, y cranial, z posterior; mm).
Aortic radii follow normal adult diameters: ascending ~30-34 mm, arch ~27-29 mm, descending
~24-26 mm (Hager et al., Z Kardiol 2002, 91(8):675-683; Wolak et al., JACC Cardiovasc Imaging
2008, 1(2):200-209). Branch radii follow typical diameters: BCT ~11-13 mm, subclavians ~9-10 mm,
common carotids ~6.5-7.5 mm (carotids: Krejza et al., Stroke 2006, 37(4):1103-1105; the BCT and
subclavian values are typical CT angiography figures, not from one cited study). Arch width
and height are set so that the ascending-descending separation is ~65 mm in the oblique
plane and the arch height ~38 mm, inside the ranges of normal adult arch geometry reported by
Redheuil et al., J Am Coll Cardiol 2011, 58(12):1262-1270.

`scale_xy` scales the image-plane extent (x, y), `scale_z` the depth, `scale_diameter` all
radii, and `jitter_mm` perturbs spline control points and ostium positions. Everything is
fully determined by (arch_type, seed, scales, jitter). Generation is host-side numpy (about
20 ms per arch on a 2-core CPU, most of it the septum check below); `make_bank` stacks N arches into
arrays that `vmap` can index.

Neighbouring great vessels keep separate lumens: if the jittered LSA ostium lands so close to the next
vessel along the arch that their lumens come within `MIN_SEPTUM_MM` (two arterial walls) of each other
outside the aorta, the LSA is moved down the aorta a centreline node (5 mm) at a time (`septum_mm`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from scipy.interpolate import CubicSpline

from endojax.anatomy.vessel import Branch, Target, VesselError, VesselTree, _round_cone_sdf_np, stack_trees

ARCH_TYPES = ("I", "II", "IV")
TARGET_NAMES = ("bct", "rcca", "rsa", "lcca", "lsa")


@dataclasses.dataclass(frozen=True)
class ArchConfig:
    """Parameters of one generated arch.

    Attributes:
      arch_type: one of ARCH_TYPES.
      seed: seed of the jitter; the same config always gives the same arrays.
      scale_xy: scale of the image-plane extent (x, y), dimensionless.
      scale_z: scale of the depth extent (z), dimensionless.
      scale_diameter: scale of all lumen radii, dimensionless.
      jitter_mm: standard deviation of the control-point and ostium jitter, mm.
      spacing_mm: centreline resampling step, mm (sets the SDF segment count).
      reach_radius_mm: target reach radius, mm.
    """

    arch_type: str = "I"
    seed: int = 0
    scale_xy: float = 1.0
    scale_z: float = 1.0
    scale_diameter: float = 1.0
    jitter_mm: float = 2.0
    spacing_mm: float = 5.0
    reach_radius_mm: float = 5.0


# Aorta from the insertion point (descending aorta, ~7 cm below the arch top) to the aortic root.
_AORTA_CTRL = np.array([
    [25.0, -10.0, 25.0], [25.0, 5.0, 25.0], [24.0, 25.0, 22.0], [15.0, 52.0, 12.0],
    [0.0, 66.0, 0.0], [-17.0, 56.0, -10.0], [-24.0, 30.0, -15.0], [-16.0, 0.0, -18.0],
])
_AORTA_RADIUS = np.array([11.0, 11.5, 12.0, 13.0, 13.5, 14.5, 15.5, 16.0])

# Branch shapes as control-point offsets from their origin, with radii at those points.
_BCT = (np.array([[0, 0, 0], [-2, 16, -1], [-7, 34, -2], [-11, 50, -3]], float), np.array([6.2, 6.0, 5.8, 5.5]))
_RCCA = (np.array([[0, 0, 0], [-1, 20, 0], [-2, 45, 1], [-3, 85, 2]], float), np.array([3.6, 3.5, 3.4, 3.2]))
_RSA = (np.array([[0, 0, 0], [-12, 6, 0], [-28, 4, 2], [-50, -6, 4]], float), np.array([4.6, 4.5, 4.3, 4.0]))
_LCCA = (np.array([[0, 0, 0], [1, 18, 0], [4, 50, 1], [6, 95, 2]], float), np.array([3.7, 3.6, 3.4, 3.2]))
_LCCA_FROM_BCT = (np.array([[0, 0, 0], [6, 14, 0], [9, 45, 1], [11, 85, 2]], float), np.array([3.7, 3.6, 3.4, 3.2]))
_LSA = (np.array([[0, 0, 0], [3, 16, 1], [12, 32, 2], [28, 38, 3], [50, 30, 4]], float),
        np.array([4.9, 4.8, 4.6, 4.4, 4.2]))

# Ostium arc offsets (mm) from the arch apex, along the aorta from the insertion side.
_OSTIUM_OFFSET = {"lsa": -24.0, "lcca": -8.0, "bct": 12.0}
# Target positions: arc along the named branch from its origin (mm); None = 70% of the BCT.
_TARGET_ARC = {"bct": None, "rcca": 40.0, "rsa": 30.0, "lcca": 45.0, "lsa": 35.0}
# Least wall-to-wall distance (mm) between the lumens of two neighbouring great vessels outside the aorta: their
# two arterial walls. The LSA and LCCA rise side by side for their first ~20 mm, and the jittered ostia can land
# closer than that (default arch before this check: the lumens overlapped by 0.8 mm up to 5 mm above the aortic
# roof, a figure-8 double lumen whose knife-edge septum hooked every pushed wire; docs/training.md).
MIN_SEPTUM_MM = 2.0


def _spline(ctrl: np.ndarray, radii: np.ndarray, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Chord-length cubic spline through ctrl (k, 3), resampled every ~spacing_mm."""
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ctrl, axis=0), axis=1))])
    cs = CubicSpline(chord, ctrl, bc_type="natural")
    dense_s = np.linspace(0.0, chord[-1], 2000)
    dense = cs(dense_s)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    n = max(int(round(arc[-1] / spacing_mm)), 2) + 1
    q = np.linspace(0.0, arc[-1], n)
    s_of_q = np.interp(q, arc, dense_s)
    return cs(s_of_q), np.interp(s_of_q, chord, radii)


def make_arch(config: ArchConfig = ArchConfig()) -> VesselTree:
    """Generates one aortic arch with the five targets of TARGET_NAMES."""
    branches, targets = arch_branches(config)
    tag = f"arch-{config.arch_type}-seed{config.seed}"
    return VesselTree.from_branches(branches, targets, insertion_dir=(0.0, 1.0, 0.0), name=tag)


def arch_branches(config: ArchConfig = ArchConfig()) -> tuple[list[Branch], list[Target]]:
    """The host-side branches and targets of one arch (the input of `make_arch`)."""
    if config.arch_type not in ARCH_TYPES:
        raise VesselError(f"unknown arch type '{config.arch_type}'; choose one of {ARCH_TYPES}")
    for f in ("scale_xy", "scale_z", "scale_diameter", "spacing_mm", "reach_radius_mm"):
        if not getattr(config, f) > 0:
            raise VesselError(f"ArchConfig.{f} must be > 0, got {getattr(config, f)}")
    rng = np.random.default_rng(config.seed)
    scale = np.array([config.scale_xy, config.scale_xy, config.scale_z])

    def jitter(ctrl: np.ndarray, keep_first: bool = True) -> np.ndarray:
        j = rng.normal(0.0, config.jitter_mm, ctrl.shape)
        if keep_first:
            j[0] = 0.0
        return ctrl + j

    aorta_ctrl = jitter(_AORTA_CTRL) * scale
    aorta_pts, aorta_r = _spline(aorta_ctrl, _AORTA_RADIUS * config.scale_diameter, config.spacing_mm)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(aorta_pts, axis=0), axis=1))])
    apex = int(np.argmax(aorta_pts[:, 1]))
    ostium = {}
    for name, off in _OSTIUM_OFFSET.items():
        s = arc[apex] + off * config.scale_xy + rng.normal(0.0, config.jitter_mm)
        ostium[name] = int(np.argmin(np.abs(arc - s)))

    def branch(name, shape, origin, parent, parent_index):
        ctrl, radii = shape
        pts, r = _spline(origin + jitter(ctrl) * scale, radii * config.scale_diameter, config.spacing_mm * 0.8)
        return Branch(name, pts, r, parent=parent, parent_index=parent_index)

    branches = [Branch("aorta", aorta_pts, aorta_r)]
    bct = branch("bct", _BCT, aorta_pts[ostium["bct"]], "aorta", ostium["bct"])
    branches.append(bct)
    bif = len(bct.points_mm) - 1
    branches.append(branch("rcca", _RCCA, bct.points_mm[bif], "bct", bif))
    branches.append(branch("rsa", _RSA, bct.points_mm[bif], "bct", bif))
    if config.arch_type == "I":
        branches.append(branch("lcca", _LCCA, aorta_pts[ostium["lcca"]], "aorta", ostium["lcca"]))
    else:
        bct_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(bct.points_mm, axis=0), axis=1))])
        along = 0.0 if config.arch_type == "II" else rng.uniform(15.0, 25.0) * config.scale_xy
        k = int(np.argmin(np.abs(bct_arc - along)))
        branches.append(branch("lcca", _LCCA_FROM_BCT, bct.points_mm[k], "bct", k))
    branches.append(branch("lsa", _LSA, aorta_pts[ostium["lsa"]], "aorta", ostium["lsa"]))
    branches = _separate_ostia(branches)

    bct_len = float(np.sum(np.linalg.norm(np.diff(bct.points_mm, axis=0), axis=1)))
    targets = []
    for name in TARGET_NAMES:
        a = _TARGET_ARC[name]
        a = 0.7 * bct_len if a is None else a * config.scale_xy
        targets.append(Target(name, name, a, config.reach_radius_mm))
    return branches, targets


def septum_mm(a: Branch, b: Branch, parent: Branch) -> float:
    """Least wall-to-wall distance (mm) between the lumens of branches a and b outside `parent`'s lumen.

    Sampled along a's centreline (6 points per segment): b's lumen SDF there minus a's radius, over the points
    that lie outside the parent's lumen. Negative: the two lumens overlap (one double lumen).
    """
    def union_sdf(p, br):
        pts, r = br.points_mm, br.radii_mm
        return np.min([_round_cone_sdf_np(p, pts[k], pts[k + 1], r[k], r[k + 1]) for k in range(len(pts) - 1)], axis=0)

    t = np.linspace(0.0, 1.0, 6)[:-1]
    pa, ra = a.points_mm, a.radii_mm
    p = (pa[:-1, None] + t[None, :, None] * (pa[1:] - pa[:-1])[:, None]).reshape(-1, 3)
    r = (ra[:-1, None] + t[None, :] * (ra[1:] - ra[:-1])[:, None]).reshape(-1)
    outside = union_sdf(p, parent) > 0.0
    if not outside.any():
        return np.inf
    return float(np.min(union_sdf(p[outside], b) - r[outside]))


def _separate_ostia(branches: list[Branch]) -> list[Branch]:
    """Moves the LSA's ostium down the aorta, a node at a time, until it is MIN_SEPTUM_MM clear of its neighbour.

    The neighbour is the next vessel along the arch (the LCCA in type I, the BCT otherwise). The LSA keeps its
    (jittered) shape and is translated with its origin, so no random draw changes and arches that already
    satisfy the septum are unchanged.
    """
    by = {b.name: i for i, b in enumerate(branches)}
    aorta = branches[by["aorta"]]
    lsa = branches[by["lsa"]]
    neighbour = branches[by["lcca"]] if branches[by["lcca"]].parent == "aorta" else branches[by["bct"]]
    k = lsa.parent_index
    while septum_mm(lsa, neighbour, aorta) < MIN_SEPTUM_MM:
        if k == 1:
            raise VesselError(f"arch: no LSA ostium {MIN_SEPTUM_MM} mm clear of the {neighbour.name}")
        k -= 1
        pts = lsa.points_mm - aorta.points_mm[lsa.parent_index] + aorta.points_mm[k]
        lsa = Branch("lsa", pts, lsa.radii_mm, parent="aorta", parent_index=k)
    branches[by["lsa"]] = lsa
    return branches


def default_arch() -> VesselTree:
    """The shipped default anatomy: a type-I arch, seed 0, unit scales."""
    return make_arch(ArchConfig())


def make_bank(configs: Sequence[ArchConfig]) -> VesselTree:
    """Generates and stacks arches (leading axis = len(configs)) for per-episode sampling."""
    return stack_trees([make_arch(c) for c in configs])


def random_configs(n: int, seed: int, types: Sequence[str] = ARCH_TYPES, scale_range: float = 0.1,
                   jitter_mm: float = 2.0) -> list[ArchConfig]:
    """n arch configs with types cycled and scales drawn uniformly in 1 +- scale_range."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        s = rng.uniform(1 - scale_range, 1 + scale_range, 3)
        out.append(ArchConfig(arch_type=types[i % len(types)], seed=int(rng.integers(2**31)),
                              scale_xy=float(s[0]), scale_z=float(s[1]), scale_diameter=float(s[2]),
                              jitter_mm=jitter_mm))
    return out
