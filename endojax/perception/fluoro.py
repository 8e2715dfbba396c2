"""Synthetic fluoroscopy: a batched, jit-compiled renderer of C-arm frames of the lumen and the wire.

A frame is a parallel-beam X-ray image in the C-arm frame of `anatomy.projection` (image plane
(u, v) mm, depth along the beam). The detector sees the transmitted intensity (Beer-Lambert):

    I(u, v) = T_tissue(u, v) * exp(-mu_contrast * L_lumen(u, v) - mu_wire * L_wire(u, v))

* `L_lumen` (mm) is the path length of the ray through the contrast-filled lumen. It is computed
  by sampling `depth_samples` depths across the depth range of the tubes that can touch the ray
  (those whose projected axis is within their radius of the pixel) and integrating a soft
  occupancy `clip(1/2 - sdf / dz, 0, 1)` of each depth cell (dz the cell length). Using the SDF
  value, not a 0/1 count, makes the integral accurate to a fraction of dz at normal incidence.
  Sampling (rather than summing analytic per-segment chord lengths of the round cones) is
  chosen because (a) the lumen is a *union* of overlapping tubes: consecutive round cones share
  their joint spheres and every branch starts inside its parent, so summed chords double-count
  every joint and ostium, while an exact union needs per-ray interval sorting; (b) it works
  for any `vessel.sdf`, including the trilinear grids of imported meshes; (c) its cost does not
  matter on the hot path: the lumen is static, so `lumen_path_length` is computed once per
  anatomy and C-arm view (`lumen_bank`) and each frame only adds the wire (`render_with_lumen`).
* `L_wire` (mm) is the wire's line integral: per polyline segment, the chord length
  2 sqrt(r^2 - s^2) through a cylinder of the wire's real radius at in-plane distance s from
  the projected segment, averaged over the pixel width (a box filter across the line, in closed
  form: the soft edge at pixel scale; a sub-pixel wire correctly gets a fainter, one-pixel line)
  and divided by the sine of the segment's angle to the beam (foreshortened segments are
  thicker along the ray). Each pixel takes the profile of its nearest segment, so joints are not
  counted twice (where the wire crosses itself in projection only one strand counts).
* `T_tissue` is the patient's soft-tissue transmission: a level, a random low-frequency texture
  and a vignette (image-intensifier fall-off).

Then the detector: Gaussian blur (point-spread function), quantum noise (Gaussian approximation of
Poisson photon counts, std sqrt(I / photons_per_pixel)) plus electronic noise (`noise_std`), and
the display window and gamma. Contrast-filled vessels come out dark, the wire darker, on a
lighter background, as in angiography.

Pixel convention: an image is (H, W) = (height_px, width_px), row 0 at the top. Pixel coordinates
are (col, row) floats with pixel centres at integers; col grows with u (image x), row grows
downwards (against v, which is cranial in the default view). `config.center_uv_mm` is the
image-plane point at the image centre.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from endojax.anatomy import projection
from endojax.anatomy import vessel
from endojax.anatomy.vessel import VesselTree

FAR_MM = 1.0e4  # non-finite wire points are moved this far away (off every frame)


@dataclasses.dataclass(frozen=True)
class FluoroConfig:
    """A synthetic fluoroscopy frame (units in the names).

    Geometry
      height_px, width_px: image size.
      fov_mm: image-plane width of the field of view [mm]; the pixel spacing is fov_mm / width_px
        (square pixels). The default 180 mm at 128 px (1.41 mm/px) frames every target path of the
        generated arches (x about -62..32 mm, y about -12..166 mm, scales +-10%) with a margin.
      center_uv_mm: image-plane point (u, v) [mm] at the image centre.
      depth_samples: depths sampled along each ray for the lumen path length (K), across the depth
        range of the segments that can touch that ray.
      max_segments_per_ray: segments kept per ray (the nearest by projected distance); `lumen_candidates`
        counts how many can touch each ray (on generated arches at most 14 in the default view, 18
        at LAO 29 deg / CRAN 6 deg).
    Attenuation (Beer-Lambert)
      contrast_mu_per_mm: attenuation of contrast-filled blood [1/mm] (0.04: a 25 mm aorta transmits
        ~37%, a 7 mm carotid ~75%).
      wire_mu_per_mm: attenuation of the wire [1/mm] (nitinol is strongly radio-opaque).
      wire_diameter_mm: wire diameter [mm] when `render` is not given one (0.89 mm = 0.035 inch).
    Patient and detector
      tissue_level: soft-tissue transmission of the background, in (0, 1].
      tissue_texture: relative amplitude of the random low-frequency tissue texture.
      vignette: relative intensity fall-off at the image corners.
      blur_sigma_px: Gaussian point-spread function std [px]; 0 disables.
      photons_per_pixel: quanta per pixel at full transmission; quantum-noise std is
        sqrt(I / photons_per_pixel); 0 disables.
      noise_std: additive (electronic) Gaussian noise std, in intensity units.
    Display
      window_lo, window_hi: intensities mapped to 0 and 1 (window); gamma: display gamma.
    """

    height_px: int = 128
    width_px: int = 128
    fov_mm: float = 180.0
    center_uv_mm: tuple[float, float] = (-10.0, 75.0)
    depth_samples: int = 32
    max_segments_per_ray: int = 24
    contrast_mu_per_mm: float = 0.04
    wire_mu_per_mm: float = 1.5
    wire_diameter_mm: float = 0.89
    tissue_level: float = 0.85
    tissue_texture: float = 0.06
    vignette: float = 0.15
    blur_sigma_px: float = 0.6
    photons_per_pixel: float = 2000.0
    noise_std: float = 0.01
    window_lo: float = 0.0
    window_hi: float = 0.95
    gamma: float = 1.0

    def __post_init__(self):
        def bad(field, fix):
            raise ValueError(f"FluoroConfig.{field}={getattr(self, field)!r}: {fix}")

        for f in ("height_px", "width_px", "depth_samples", "max_segments_per_ray"):
            if int(getattr(self, f)) < 1:
                bad(f, "must be a positive integer")
        for f in ("fov_mm", "gamma"):
            if not getattr(self, f) > 0:
                bad(f, "must be > 0")
        for f in ("contrast_mu_per_mm", "wire_mu_per_mm", "wire_diameter_mm", "tissue_texture", "vignette",
                  "blur_sigma_px", "photons_per_pixel", "noise_std"):
            if not getattr(self, f) >= 0:
                bad(f, "must be >= 0")
        if not 0 < self.tissue_level <= 1:
            bad("tissue_level", "must lie in (0, 1]")
        if not self.window_hi > self.window_lo:
            bad("window_hi", f"must exceed window_lo={self.window_lo}")
        if len(self.center_uv_mm) != 2:
            bad("center_uv_mm", "must be a pair (u, v) in mm")
        object.__setattr__(self, "center_uv_mm", tuple(float(c) for c in self.center_uv_mm))

    @property
    def pixel_mm(self) -> float:
        """Pixel spacing [mm/px] (square pixels)."""
        return self.fov_mm / self.width_px

    @property
    def shape(self) -> tuple[int, int]:
        return (self.height_px, self.width_px)


def default_config() -> FluoroConfig:
    return FluoroConfig()


# ------------------------------------------------------------------ pixel geometry
def uv_to_pixel(uv_mm: jax.Array, config: FluoroConfig) -> jax.Array:
    """Image-plane (u, v) [mm] (..., 2) -> pixel coordinates (col, row) (..., 2)."""
    px = config.pixel_mm
    cu, cv = config.center_uv_mm
    col = (uv_mm[..., 0] - cu) / px + (config.width_px - 1) / 2.0
    row = (cv - uv_mm[..., 1]) / px + (config.height_px - 1) / 2.0
    return jnp.stack([col, row], axis=-1)


def pixel_to_uv(pixel: jax.Array, config: FluoroConfig) -> jax.Array:
    """Pixel coordinates (col, row) (..., 2) -> image-plane (u, v) [mm] (..., 2). Inverse of `uv_to_pixel`."""
    px = config.pixel_mm
    cu, cv = config.center_uv_mm
    u = cu + (pixel[..., 0] - (config.width_px - 1) / 2.0) * px
    v = cv - (pixel[..., 1] - (config.height_px - 1) / 2.0) * px
    return jnp.stack([u, v], axis=-1)


def pixel_of(points_mm: jax.Array, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """Anatomy-frame points (..., 3) [mm] -> pixel coordinates (col, row) (..., 2) in the view `rot` (3, 3)."""
    return uv_to_pixel(projection.project(points_mm, rot), config)


def point_of_pixel(pixel: jax.Array, depth_mm: jax.Array, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """Inverse of `pixel_of` given the depth along the beam: (..., 2), (...,) -> (..., 3) anatomy-frame mm."""
    return projection.unproject(pixel_to_uv(pixel, config), depth_mm, rot)


def in_frame(pixel: jax.Array, config: FluoroConfig, margin_px: float = 0.0) -> jax.Array:
    """(...,) bool: pixel coordinates (..., 2) lie inside the image, `margin_px` from its border."""
    col, row = pixel[..., 0], pixel[..., 1]
    lo = -0.5 + margin_px
    return (col >= lo) & (row >= lo) & (col <= config.width_px - 0.5 - margin_px) & (
        row <= config.height_px - 0.5 - margin_px)


def pixel_grid_uv(config: FluoroConfig) -> jax.Array:
    """(H, W, 2) image-plane (u, v) [mm] of every pixel centre."""
    rows, cols = jnp.meshgrid(jnp.arange(config.height_px, dtype=jnp.float32),
                              jnp.arange(config.width_px, dtype=jnp.float32), indexing="ij")
    return pixel_to_uv(jnp.stack([cols, rows], axis=-1), config)


# -------------------------------------------------------------------------- lumen
def _depth_extent(tree: VesselTree, rot: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(zmin, zmax) [mm]: depth range along the beam of a tree's SDF grid box (traceable)."""
    g = tree.grid
    hi = g.origin_mm + g.spacing_mm * (jnp.asarray(g.values_mm.shape[-3:], jnp.float32) - 1.0)  # (a bank's shared grid: (A, Gx, Gy, Gz))
    corners = jnp.stack([jnp.where(jnp.array(bits, bool), hi, g.origin_mm) for bits in np.ndindex(2, 2, 2)])
    d = projection.depth(corners, rot)
    return d.min(), d.max()


def lumen_path_length(tree: VesselTree, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """(H, W) path length [mm] of each pixel's ray through the lumen, for the view `rot` (3, 3).

    Traceable and vmappable over trees of a bank (`vessel.index_tree`). For a round-cone tree each
    ray first keeps the `max_segments_per_ray` segments whose projected axis comes closest (a
    segment whose projected axis is farther than its radius cannot touch the ray, because an
    orthographic projection never lengthens a distance), and samples depth only across those
    segments' depth range; the SDF is then the exact union over them. For a tree with an SDF grid
    (imported meshes) the whole grid box is sampled.
    """
    if tree.grid is not None:
        return _lumen_grid(tree, rot, config)
    uv = pixel_grid_uv(config).reshape(-1, 2)  # (P, 2)
    a3, b3 = tree.seg_a_mm, tree.seg_b_mm
    r_max = jnp.maximum(tree.seg_ra_mm, tree.seg_rb_mm)
    lower = _point_segment_distance(uv, projection.project(a3, rot), projection.project(b3, rot)) - r_max  # (P, S)
    m = min(config.max_segments_per_ray, a3.shape[0])
    neg, idx = jax.lax.top_k(-lower, m)  # (P, M): the M segments nearest each ray
    cand = -neg < 0.0
    za, zb = projection.depth(a3, rot)[idx], projection.depth(b3, rot)[idx]
    r = r_max[idx]
    zmin = jnp.min(jnp.where(cand, jnp.minimum(za, zb) - r, jnp.inf), axis=-1)
    zmax = jnp.max(jnp.where(cand, jnp.maximum(za, zb) + r, -jnp.inf), axis=-1)
    hit = jnp.any(cand, axis=-1)
    zmin = jnp.where(hit, zmin, 0.0)
    dz = jnp.where(hit, (zmax - zmin) / config.depth_samples, 1e-6)
    sa, sb, ra, rb = a3[idx], b3[idx], tree.seg_ra_mm[idx], tree.seg_rb_mm[idx]
    cone = jax.vmap(vessel._round_cone_sdf)

    def cell(acc, i):
        p = projection.unproject(uv, zmin + (i + 0.5) * dz, rot)
        d = jnp.min(jnp.where(cand, cone(p, sa, sb, ra, rb)[0], jnp.inf), axis=-1)
        return acc + jnp.clip(0.5 - d / dz, 0.0, 1.0) * dz, None

    # A scan over depth keeps memory at one (P, M) slab per step.
    length, _ = jax.lax.scan(cell, jnp.zeros(uv.shape[:1], jnp.float32),
                             jnp.arange(config.depth_samples, dtype=jnp.float32))
    return jnp.where(hit, length, 0.0).reshape(config.shape)


def lumen_candidates(tree: VesselTree, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """(H, W) int32: how many segments can touch each pixel's ray. Where this exceeds
    `config.max_segments_per_ray`, `lumen_path_length` drops the farthest; raise the limit."""
    uv = pixel_grid_uv(config).reshape(-1, 2)
    lower = _point_segment_distance(uv, projection.project(tree.seg_a_mm, rot),
                                    projection.project(tree.seg_b_mm, rot)) - jnp.maximum(tree.seg_ra_mm, tree.seg_rb_mm)
    return jnp.sum(lower < 0.0, axis=-1).astype(jnp.int32).reshape(config.shape)


def _point_segment_distance(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """(P, S) distances from points p (P, 2) to segments a->b (S, 2); zero-length segments are points."""
    ab = b - a
    pa = p[:, None, :] - a[None]
    t = jnp.clip(jnp.sum(pa * ab, axis=-1) / jnp.maximum(jnp.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return jnp.linalg.norm(pa - t[..., None] * ab, axis=-1)


def _lumen_grid(tree: VesselTree, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """Lumen path length of a grid-SDF tree: depth samples across the whole grid box."""
    uv = pixel_grid_uv(config).reshape(-1, 2)
    zmin, zmax = _depth_extent(tree, rot)
    dz = jnp.maximum((zmax - zmin) / config.depth_samples, 1e-6)

    def cell(acc, i):
        p = projection.unproject(uv, jnp.full(uv.shape[:1], zmin + (i + 0.5) * dz), rot)
        return acc + jnp.clip(0.5 - vessel.sdf(tree, p) / dz, 0.0, 1.0) * dz, None

    length, _ = jax.lax.scan(cell, jnp.zeros(uv.shape[:1], jnp.float32),
                             jnp.arange(config.depth_samples, dtype=jnp.float32))
    return length.reshape(config.shape)


def lumen_bank(bank: VesselTree, rot: jax.Array, config: FluoroConfig) -> jax.Array:
    """(N, H, W) lumen path lengths [mm] of every anatomy of a stacked bank (one after the other, so
    memory stays at one anatomy's), for `render_with_lumen`. Compute once per bank and C-arm view."""
    n = bank.insertion_point_mm.shape[0]
    return jax.lax.map(lambda i: lumen_path_length(vessel.index_tree(bank, i), rot, config), jnp.arange(n))


# --------------------------------------------------------------------------- wire
def _chord_antiderivative(x: jax.Array, r: jax.Array) -> jax.Array:
    """Integral of 2 sqrt(r^2 - s^2) ds from 0 to x, for |x| <= r (mm^2)."""
    r = jnp.maximum(r, 1e-6)
    x = jnp.clip(x, -r, r)
    return x * jnp.sqrt(jnp.maximum(r * r - x * x, 0.0)) + r * r * jnp.arcsin(jnp.clip(x / r, -1.0, 1.0))


def wire_path_length(wire_points_mm: jax.Array, rot: jax.Array, config: FluoroConfig,
                     wire_diameter_mm: jax.Array | float | None = None) -> jax.Array:
    """(H, W) pixel-averaged path length [mm] of each ray through the wire.

    Args:
      wire_points_mm: (n+1, 3) the wire polyline (e.g. `WireState.points_mm`); non-finite points are
        moved off-frame; repeated points (zero-length segments) are fine.
      rot: (3, 3) C-arm rotation.
      wire_diameter_mm: () or (n,) per-segment diameter [mm]; None uses `config.wire_diameter_mm`.
    """
    pts = jnp.asarray(wire_points_mm, jnp.float32)
    if pts.ndim != 2 or pts.shape[-1] != 3 or pts.shape[0] < 2:
        raise ValueError(f"wire_points_mm must have shape (n+1>=2, 3), got {pts.shape}")
    pts = jnp.where(jnp.isfinite(pts), pts, FAR_MM)
    n = pts.shape[0] - 1
    diam = config.wire_diameter_mm if wire_diameter_mm is None else wire_diameter_mm
    r = 0.5 * jnp.broadcast_to(jnp.asarray(diam, jnp.float32), (n,))
    a3, b3 = pts[:-1], pts[1:]
    a, b = projection.project(a3, rot), projection.project(b3, rot)
    len3 = jnp.linalg.norm(b3 - a3, axis=-1)
    ab = b - a
    len2 = jnp.sqrt(jnp.sum(ab * ab, axis=-1))
    # Path length along the beam through an inclined cylinder: chord / sin(angle to the beam),
    # but never more than the segment itself (a segment along the beam projects to a dot).
    sin_t = jnp.where(len3 > 1e-6, len2 / jnp.maximum(len3, 1e-6), 1.0)
    oblique = jnp.minimum(1.0 / jnp.maximum(sin_t, 1e-6), 1.0 + len3 / (2.0 * jnp.maximum(r, 1e-6)))
    uv = pixel_grid_uv(config)[:, :, None, :]  # (H, W, 1, 2)
    pa = uv - a
    h = jnp.clip(jnp.sum(pa * ab, axis=-1) / jnp.maximum(len2 * len2, 1e-12), 0.0, 1.0)
    d2 = jnp.sum((pa - h[..., None] * ab) ** 2, axis=-1)  # (H, W, n) squared in-plane distance [mm^2]
    # Only the nearest segment's profile per pixel: joints are not counted twice, and the costly
    # profile (sqrt, arcsin) is evaluated once per pixel rather than once per segment.
    near = jnp.argmin(d2, axis=-1)
    s = jnp.sqrt(jnp.min(d2, axis=-1))  # two reductions XLA can fuse: (H, W, n) need not be stored
    rn, on = r[near], oblique[near]
    half = 0.5 * config.pixel_mm
    chord = (_chord_antiderivative(s + half, rn) - _chord_antiderivative(s - half, rn)) / config.pixel_mm
    return chord * on


# ------------------------------------------------------------------ the detector
def _blur_matrix(n: int, sigma_px: float) -> np.ndarray:
    """(n, n) row-normalised Gaussian blur along one image axis (renormalised at the borders)."""
    i = np.arange(n)
    w = np.exp(-0.5 * ((i[:, None] - i[None, :]) / sigma_px) ** 2)
    return (w / w.sum(axis=1, keepdims=True)).astype(np.float32)


def _blur(image: jax.Array, config: FluoroConfig) -> jax.Array:
    if config.blur_sigma_px <= 0:
        return image
    # Separable blur as two small matmuls: cheap on GPUs and trivially batched.
    gy = jnp.asarray(_blur_matrix(config.height_px, config.blur_sigma_px))
    gx = jnp.asarray(_blur_matrix(config.width_px, config.blur_sigma_px))
    return gy @ image @ gx.T


def _tissue(config: FluoroConfig, key: jax.Array) -> jax.Array:
    """(H, W) soft-tissue transmission: level x (1 + low-frequency texture) x vignette."""
    uv = pixel_grid_uv(config)
    cu, cv = config.center_uv_mm
    rel = (uv - jnp.asarray([cu, cv])) / (0.5 * config.fov_mm)
    vig = 1.0 - config.vignette * 0.5 * jnp.sum(rel * rel, axis=-1)
    if config.tissue_texture <= 0:
        return config.tissue_level * vig
    m = 4
    k_dir, k_len, k_ph = jax.random.split(key, 3)
    ang = jax.random.uniform(k_dir, (m,), maxval=2 * math.pi)
    wavelength = jax.random.uniform(k_len, (m,), minval=0.3, maxval=1.2) * config.fov_mm
    phase = jax.random.uniform(k_ph, (m,), maxval=2 * math.pi)
    freq = jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1) * (2 * math.pi / wavelength)[:, None]  # (m, 2)
    tex = jnp.sum(jnp.cos(uv @ freq.T + phase), axis=-1) / math.sqrt(m)
    return config.tissue_level * jnp.clip(1.0 + config.tissue_texture * tex, 0.05, None) * vig


def render_with_lumen(lumen_mm: jax.Array, wire_points_mm: jax.Array, rot: jax.Array, config: FluoroConfig,
                      key: jax.Array, wire_diameter_mm: jax.Array | float | None = None,
                      tissue_key: jax.Array | None = None) -> jax.Array:
    """(H, W) float32 frame in [0, 1] from a precomputed lumen path-length map (the per-step renderer).

    Args:
      lumen_mm: (H, W) from `lumen_path_length` / `lumen_bank` for the same view and config.
      wire_points_mm: (n+1, 3) wire polyline [mm]; rot: (3, 3); key: PRNG key (texture and noise).
      wire_diameter_mm: () or (n,) [mm]; None: `config.wire_diameter_mm`.
      tissue_key: PRNG key of the tissue texture alone (None: drawn from `key`). A patient's
        texture does not change from frame to frame: pass one key per episode here and a fresh
        `key` per frame (the noise), as `endojax.env.image_obs` does.
    """
    if lumen_mm.shape != config.shape:
        raise ValueError(f"lumen_mm has shape {lumen_mm.shape}, the config renders {config.shape}: "
                         "compute it with lumen_path_length(tree, rot, config) for this config")
    k_tex, k_q = jax.random.split(key)
    if tissue_key is not None:
        k_tex = tissue_key
    wire_mm = wire_path_length(wire_points_mm, rot, config, wire_diameter_mm)
    intensity = _tissue(config, k_tex) * jnp.exp(-config.contrast_mu_per_mm * lumen_mm
                                                 - config.wire_mu_per_mm * wire_mm)
    intensity = _blur(intensity, config)
    # Quantum (std sqrt(I / photons)) and electronic (noise_std) noise are independent Gaussians, so
    # their sum is one Gaussian of the summed variance: one normal draw per pixel, not two (the
    # random-number generator is a visible part of a batched render's cost on a GPU).
    var = jnp.zeros(config.shape, jnp.float32)
    if config.photons_per_pixel > 0:
        var = var + jnp.maximum(intensity, 0.0) / config.photons_per_pixel
    if config.noise_std > 0:
        var = var + config.noise_std ** 2
    if config.photons_per_pixel > 0 or config.noise_std > 0:
        intensity = intensity + jnp.sqrt(var) * jax.random.normal(k_q, config.shape)
    frame = jnp.clip((intensity - config.window_lo) / (config.window_hi - config.window_lo), 0.0, 1.0)
    if config.gamma != 1.0:
        frame = frame ** config.gamma
    return frame.astype(jnp.float32)


def render(tree: VesselTree, wire_points_mm: jax.Array, rot: jax.Array, config: FluoroConfig, key: jax.Array,
           wire_diameter_mm: jax.Array | float | None = None) -> jax.Array:
    """(H, W) float32 fluoroscopy frame in [0, 1] of one anatomy and wire (see module docstring).

    Jittable and vmappable (trees from a bank via `vessel.index_tree`, wire points and keys per
    environment). It recomputes the lumen every call; with a fixed view, precompute it once with
    `lumen_bank` and call `render_with_lumen` per step instead (same result, a fraction of the cost).

    Args:
      tree: one anatomy; wire_points_mm: (n+1, 3) [mm]; rot: (3, 3) C-arm rotation; key: PRNG key.
    """
    return render_with_lumen(lumen_path_length(tree, rot, config), wire_points_mm, rot, config, key,
                             wire_diameter_mm)
