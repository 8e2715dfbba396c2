"""Kinematic tip model of the guidewire in the image plane, and its reference trajectory.

State ``x = [x_mm, y_mm, vx_mm_s, vy_mm_s, theta_rad]`` (tip position, tip velocity and
heading in the image plane), control ``u = [v_insert_mm_s, omega_rad_s]``. One step of
``dt_s`` seconds (one fluoroscopy frame by default):

    x+     = x + vx * dt
    y+     = y + vy * dt
    vx+    = a * v * cos(theta) + (1 - a) * vx
    vy+    = a * v * sin(theta) + (1 - a) * vy
    theta+ = theta + omega * dt

with the smoothing factor ``a`` in (0, 1) (a first-order low-pass on the tip velocity).
The method's model turns the heading by ``omega * dt``; ``heading_gain`` g generalises it to
``theta+ = theta + g * omega * dt`` (g = 1 is the method's model): rotating a J-tip wire about its
own axis turns the *projected* tip heading by g rad per rad, with g from the J's 3D shape
(:func:`~endojax.anatomy.projection.heading_gain`; along a scripted push on the default arch g was
0 .. -0.32, and it grows large where the tip points nearly along the beam).
The solvers take g per instance (it is just the omega entering the heading scaled by g).

Because ``theta`` is a cumulative sum of ``omega`` and the velocity a linear filter of
``v * [cos theta, sin theta]``, a whole rollout is a few small matrix products
(:func:`rollout_matrices`, :func:`rollout_closed_form`); the solver uses that form, and
:func:`rollout` (a ``lax.scan`` of :func:`step`) is the reference it is tested against.

The centreline is a 2D polyline ``path_xy: (M, 2)`` in mm, ordered from the insertion
side towards the target; padded paths repeat their last point (zero-length segments are
harmless everywhere here).
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

STATE_DIM = 5
CONTROL_DIM = 2

def _matvec_rollout() -> bool:
    """Matrix-vector products on CPU (XLA:CPU runs them through its dot kernels, ~6x faster than
    the broadcast-and-reduce form there); broadcast products elsewhere, where they fuse.
    ENDOJAX_ROLLOUT=matvec|broadcast overrides (read at trace time)."""
    mode = os.environ.get("ENDOJAX_ROLLOUT", "")
    if mode in ("matvec", "broadcast"):
        return mode == "matvec"
    return jax.default_backend() == "cpu"


def full_precision(fn):
    """Trace ``fn``'s matrix products at full float32 precision (``jax.default_matmul_precision("highest")``).

    GPUs multiply float32 matrices in TF32 by default (a 10-bit mantissa): the rollout product then
    misplaces the predicted tip by up to ~0.012 mm (emulated), five times the d_C tolerance of 2e-3 mm
    (accurate solves violated it by up to 0.011 mm on 12 of 200 instances on an H100, 2026-12-13;
    benchmarks/raw/nmpc_tf32_position_error_cpu_2026-12-13.txt). The products
    here are tiny (H = 20), so full precision costs little. The setting is read as the products are
    traced, so it holds under jit, vmap and grad; on CPU it changes nothing.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped


# Guards divisions by squared segment lengths (mm^2) for padded, zero-length segments.
_TINY_MM2 = 1e-12


def step(x: jax.Array, u: jax.Array, dt_s: float, smoothing: float, heading_gain=1.0) -> jax.Array:
    """One step of the tip model.

    Args:
      x: (..., 5) state [x_mm, y_mm, vx_mm_s, vy_mm_s, theta_rad].
      u: (..., 2) control [v_insert_mm_s, omega_rad_s].
      dt_s: step length in s.
      smoothing: the factor ``a`` in (0, 1).
      heading_gain: () or (...) g, rad of projected heading per rad of rotation (1: the method's model).

    Returns:
      (..., 5) next state.
    """
    px, py, vx, vy, th = (x[..., i] for i in range(STATE_DIM))
    v, om = u[..., 0], u[..., 1]
    a = smoothing
    return jnp.stack(
        [
            px + vx * dt_s,
            py + vy * dt_s,
            a * v * jnp.cos(th) + (1.0 - a) * vx,
            a * v * jnp.sin(th) + (1.0 - a) * vy,
            th + heading_gain * om * dt_s,
        ],
        axis=-1,
    )


def rollout(x0: jax.Array, us: jax.Array, dt_s: float, smoothing: float, heading_gain=1.0) -> jax.Array:
    """States along a control sequence by repeated :func:`step` (``lax.scan``).

    Args:
      x0: (5,) initial state.
      us: (H, 2) controls u_0 .. u_{H-1}.
      heading_gain: () g (see :func:`step`).

    Returns:
      (H + 1, 5) states x_0 .. x_H.
    """

    def body(x, u):
        x_next = step(x, u, dt_s, smoothing, heading_gain)
        return x_next, x_next

    _, xs = jax.lax.scan(body, x0, us)
    return jnp.concatenate([x0[None], xs], axis=0)


class RolloutMatrices(NamedTuple):
    """Constant matrices of the closed-form rollout for a horizon H (numpy, float64).

    theta   = theta_0 + heading @ omega                      heading: (H+1, H)
    v_xy    = decay * v_xy_0 + velocity @ (v * [cos, sin])   velocity: (H+1, H), decay: (H+1,)
    p_xy    = p_0 + drift * v_xy_0 + position @ (v * [cos, sin])   position: (H+1, H), drift: (H+1,)
    """

    heading: np.ndarray
    velocity: np.ndarray
    decay: np.ndarray
    position: np.ndarray
    drift: np.ndarray


def rollout_matrices(horizon: int, dt_s: float, smoothing: float) -> RolloutMatrices:
    """Matrices of the closed-form rollout (see :class:`RolloutMatrices`)."""
    h = int(horizon)
    a = float(smoothing)
    beta = 1.0 - a
    k = np.arange(h + 1)[:, None]
    j = np.arange(h)[None, :]
    strict = (j < k).astype(np.float64)  # [k, j] = 1 if j < k: sums over earlier steps
    heading = dt_s * strict
    velocity = np.where(j < k, a * beta ** np.maximum(k - 1 - j, 0), 0.0)
    decay = beta ** np.arange(h + 1, dtype=np.float64)
    position = dt_s * strict @ velocity[:h]
    drift = dt_s * strict @ decay[:h]
    return RolloutMatrices(heading, velocity, decay, position, drift)


@full_precision
def rollout_components(x0: jax.Array, v: jax.Array, omega: jax.Array, mats: RolloutMatrices):
    """Closed-form rollout as five (H + 1,) arrays (x, y, vx, vy, theta).

    Matrix-vector products on CPU, broadcast products and row sums elsewhere (see
    :func:`_matvec_rollout`).

    Args:
      x0: (5,) initial state; v, omega: (H,) controls; mats: from :func:`rollout_matrices`.
    """
    dtype = v.dtype
    heading = jnp.asarray(mats.heading, dtype)
    velocity = jnp.asarray(mats.velocity, dtype)
    position = jnp.asarray(mats.position, dtype)
    decay = jnp.asarray(mats.decay, dtype)
    drift = jnp.asarray(mats.drift, dtype)
    if _matvec_rollout():
        theta = x0[4] + heading @ omega
        cx = v * jnp.cos(theta[:-1])
        cy = v * jnp.sin(theta[:-1])
        vx = decay * x0[2] + velocity @ cx
        vy = decay * x0[3] + velocity @ cy
        px = x0[0] + drift * x0[2] + position @ cx
        py = x0[1] + drift * x0[3] + position @ cy
        return px, py, vx, vy, theta
    theta = x0[4] + jnp.sum(heading * omega, axis=1)
    cx = v * jnp.cos(theta[:-1])
    cy = v * jnp.sin(theta[:-1])
    vx = decay * x0[2] + jnp.sum(velocity * cx, axis=1)
    vy = decay * x0[3] + jnp.sum(velocity * cy, axis=1)
    px = x0[0] + drift * x0[2] + jnp.sum(position * cx, axis=1)
    py = x0[1] + drift * x0[3] + jnp.sum(position * cy, axis=1)
    return px, py, vx, vy, theta


@full_precision
def rollout_jacobian(x0: jax.Array, v: jax.Array, omega: jax.Array, mats: RolloutMatrices):
    """Closed-form rollout and its Jacobian with respect to the controls, in O(H^2).

    With c_j = v_j cos(theta_j), s_j = v_j sin(theta_j) and theta_j depending on omega_a for a < j:
    d c_j / d v_j = cos(theta_j), d c_j / d omega_a = -dt s_j [a < j] (likewise s_j with +dt c_j),
    so d (M c) / d omega_a = -dt sum_{j > a} M[:, j] s_j: a reversed cumulative sum over j.

    Args:
      x0: (5,) initial state; v, omega: (H,) controls; mats: from :func:`rollout_matrices`.

    Returns:
      comps: five (H + 1,) arrays (x, y, vx, vy, theta) as :func:`rollout_components`;
      d_v, d_omega: five (H + 1, H) arrays each, d comp_k / d v_j and d comp_k / d omega_j.
    """
    dtype = v.dtype
    h = v.shape[0]
    heading = jnp.asarray(mats.heading, dtype)
    velocity = jnp.asarray(mats.velocity, dtype)
    position = jnp.asarray(mats.position, dtype)
    decay = jnp.asarray(mats.decay, dtype)
    drift = jnp.asarray(mats.drift, dtype)
    dt = float(mats.heading[1, 0])
    theta = x0[4] + jnp.sum(heading * omega, axis=1)
    cos, sin = jnp.cos(theta[:-1]), jnp.sin(theta[:-1])
    cx, cy = v * cos, v * sin

    later = jnp.asarray(np.arange(h)[:, None] > np.arange(h)[None, :], dtype)

    def after(m):  # sum_{j > a} m[:, j] (a product: XLA:CPU lowers cumsum to a slow reduce-window)
        return m @ later

    comps = (
        x0[0] + drift * x0[2] + jnp.sum(position * cx, axis=1),
        x0[1] + drift * x0[3] + jnp.sum(position * cy, axis=1),
        decay * x0[2] + jnp.sum(velocity * cx, axis=1),
        decay * x0[3] + jnp.sum(velocity * cy, axis=1),
        theta,
    )
    d_v = (position * cos, position * sin, velocity * cos, velocity * sin, jnp.zeros((h + 1, h), dtype))
    d_w = (
        -dt * after(position * cy),
        dt * after(position * cx),
        -dt * after(velocity * cy),
        dt * after(velocity * cx),
        heading,
    )
    return comps, d_v, d_w


def rollout_closed_form(x0: jax.Array, us: jax.Array, mats: RolloutMatrices, heading_gain=1.0) -> jax.Array:
    """Same as :func:`rollout`, without a sequential loop.

    Args:
      x0: (5,) initial state.
      us: (H, 2) controls.
      mats: from :func:`rollout_matrices` with the same H, dt and smoothing.
      heading_gain: () g (see :func:`step`).

    Returns:
      (H + 1, 5) states x_0 .. x_H.
    """
    return jnp.stack(rollout_components(x0, us[:, 0], heading_gain * us[:, 1], mats), axis=-1)


# ----------------------------------------------------------------------------- polyline


def _check_path(path_xy: jax.Array) -> None:
    if path_xy.ndim != 2 or path_xy.shape[-1] != 2 or path_xy.shape[0] < 2:
        raise ValueError(
            f"path_xy must have shape (M, 2) with M >= 2 (2D centreline points in mm), got {path_xy.shape}; "
            "pad short paths by repeating their last point and vmap over a batch axis."
        )


def polyline_arclength(path_xy: jax.Array) -> jax.Array:
    """Cumulative arc length at each vertex.

    Args:
      path_xy: (M, 2) polyline in mm.

    Returns:
      (M,) arc length in mm, starting at 0.
    """
    _check_path(path_xy)
    seg = jnp.diff(path_xy, axis=0)
    length = jnp.sqrt(jnp.sum(seg**2, axis=-1) + _TINY_MM2) - jnp.sqrt(_TINY_MM2)
    return jnp.concatenate([jnp.zeros((1,), path_xy.dtype), jnp.cumsum(length)])


def segment_sq_distances(p_xy: jax.Array, path_xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Squared distance from points to every segment of a polyline.

    Args:
      p_xy: (..., 2) points in mm.
      path_xy: (M, 2) polyline in mm.

    Returns:
      sq: (..., M - 1) squared distances in mm^2; t: (..., M - 1) position of the nearest point
      on each segment as a fraction of the segment in [0, 1].
    """
    a = path_xy[:-1]
    ab = path_xy[1:] - a
    ap = p_xy[..., None, :] - a
    ab2 = jnp.sum(ab * ab, axis=-1)
    t = jnp.clip(jnp.sum(ap * ab, axis=-1) / jnp.maximum(ab2, _TINY_MM2), 0.0, 1.0)
    diff = ap - t[..., None] * ab
    return jnp.sum(diff * diff, axis=-1), t


class Segments(NamedTuple):
    """Polyline segments as separate coordinate arrays, (M - 1,) each (mm, and 1/mm^2)."""

    ax: jax.Array
    ay: jax.Array
    ex: jax.Array
    ey: jax.Array
    inv_len2: jax.Array


def polyline_segments(path_xy: jax.Array) -> Segments:
    """Precompute the segments of a (M, 2) polyline for :func:`sq_distance_to_segments`."""
    _check_path(path_xy)
    a = path_xy[:-1]
    e = path_xy[1:] - a
    len2 = e[:, 0] ** 2 + e[:, 1] ** 2
    return Segments(a[:, 0], a[:, 1], e[:, 0], e[:, 1], 1.0 / jnp.maximum(len2, _TINY_MM2))


def nearest_segment(px: jax.Array, py: jax.Array, seg: Segments) -> jax.Array:
    """(N,) int index of the segment nearest to each point (px, py) (N,) (first one on ties)."""
    apx = px[:, None] - seg.ax
    apy = py[:, None] - seg.ay
    t = jnp.clip((apx * seg.ex + apy * seg.ey) * seg.inv_len2, 0.0, 1.0)
    dx = apx - t * seg.ex
    dy = apy - t * seg.ey
    return jnp.argmin(dx * dx + dy * dy, axis=1)


def sq_distance_to_segments(px: jax.Array, py: jax.Array, seg: Segments) -> jax.Array:
    """d_C^2 in mm^2 for points given as coordinate arrays px, py (N,) -> (N,).

    The nearest segment is found without gradient (an argmin over all segments) and the distance
    is then taken to that segment alone: the same value and the same derivatives as the min over
    segments (envelope theorem), but the backward pass touches (N,) arrays instead of (N, M - 1).
    """
    j = jax.lax.stop_gradient(nearest_segment(px, py, seg))
    ax, ay, ex, ey, inv = (jnp.take(a, j) for a in seg)
    apx = px - ax
    apy = py - ay
    t = jnp.clip((apx * ex + apy * ey) * inv, 0.0, 1.0)
    dx = apx - t * ex
    dy = apy - t * ey
    return dx * dx + dy * dy


def sq_distance_to_window(px: jax.Array, py: jax.Array, window: Segments) -> jax.Array:
    """d^2 in mm^2 from each point (px, py) (N,) to its own segments: ``window`` fields are (N, W)."""
    ax, ay, ex, ey, inv = window
    apx = px[:, None] - ax
    apy = py[:, None] - ay
    t = jnp.clip((apx * ex + apy * ey) * inv, 0.0, 1.0)
    dx = apx - t * ex
    dy = apy - t * ey
    return jnp.min(dx * dx + dy * dy, axis=1)


def sq_distance_to_polyline(p_xy: jax.Array, path_xy: jax.Array) -> jax.Array:
    """d_C(p)^2: squared distance in mm^2 from points (..., 2) to the polyline (M, 2) (min over segments)."""
    _check_path(path_xy)
    sq, _ = segment_sq_distances(p_xy, path_xy)
    return jnp.min(sq, axis=-1)


def distance_to_polyline(p_xy: jax.Array, path_xy: jax.Array) -> jax.Array:
    """d_C(p): distance in mm from points (..., 2) to the polyline (M, 2)."""
    return jnp.sqrt(sq_distance_to_polyline(p_xy, path_xy))


def closest_arclength(p_xy: jax.Array, path_xy: jax.Array) -> jax.Array:
    """Arc length in mm of the point of the polyline nearest to ``p_xy`` (2,)."""
    sq, t = segment_sq_distances(p_xy, path_xy)
    j = jnp.argmin(sq)
    cum = polyline_arclength(path_xy)
    return cum[j] + t[j] * (cum[j + 1] - cum[j])


def point_at_arclength(path_xy: jax.Array, s_mm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Point and unit tangent of the polyline at arc lengths ``s_mm`` (...,), clamped to [0, L].

    At a vertex the tangent of the segment ending there is used; zero-length (padded) segments
    are never selected except for a path of zero length, whose tangent falls back to +x.

    Returns:
      point (..., 2) in mm, tangent (..., 2) unit vectors.
    """
    _check_path(path_xy)
    cum = polyline_arclength(path_xy)
    s = jnp.clip(s_mm, 0.0, cum[-1])
    n_seg = path_xy.shape[0] - 1
    j = jnp.clip(jnp.sum(cum[1:] < s[..., None], axis=-1), 0, n_seg - 1)
    a, b = path_xy[j], path_xy[j + 1]
    seg_len = cum[j + 1] - cum[j]
    t = jnp.clip((s - cum[j]) / jnp.maximum(seg_len, 1e-9), 0.0, 1.0)
    point = a + t[..., None] * (b - a)
    # Tangent: this segment if it has length, else the overall start->end direction, else +x.
    chord = path_xy[-1] - path_xy[0]
    d = jnp.where((seg_len > 1e-9)[..., None], b - a, chord)
    norm = jnp.sqrt(jnp.sum(d * d, axis=-1, keepdims=True))
    fallback = jnp.broadcast_to(jnp.array([1.0, 0.0], path_xy.dtype), d.shape)
    tangent = jnp.where(norm > 1e-9, d / jnp.maximum(norm, 1e-9), fallback)
    return point, tangent


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def lumen_aligned_state(x: jax.Array, path_xy: jax.Array) -> jax.Array:
    """The tip state as the lumen would move it: heading along the centreline, not the tip's pointing.

    Position unchanged; heading = the tangent of ``path_xy`` at the point nearest to the tip (on the
    branch of angles within pi of the tip's heading); velocity = its component along that tangent. A
    J-tip points far off the vessel axis (about 90 degrees at the env's reset) while insertion moves
    it along the lumen, so the model fed the pointing predicts the tip leaving the tube and the
    NMPC brakes (docs/experiments.md, "lumen heading").

    Args:
      x: (5,) tip state [x_mm, y_mm, vx_mm_s, vy_mm_s, theta_rad].
      path_xy: (M, 2) centreline polyline in mm.

    Returns:
      (5,) state.
    """
    _, tangent = point_at_arclength(path_xy, closest_arclength(x[:2], path_xy))
    along = jnp.dot(x[2:4], tangent) * tangent
    theta = x[4] + _wrap(jnp.arctan2(tangent[1], tangent[0]) - x[4])
    return jnp.concatenate([x[:2], along, theta[None]])


def reference_trajectory(
    x0: jax.Array, path_xy: jax.Array, horizon: int, dt_s: float, v_ref_mm_s: float
) -> jax.Array:
    """Target-directed reference states along the centreline.

    The reference starts at the point of the path nearest to the tip (arc length ``s_tip``) and
    advances along the path at ``v_ref_mm_s``: ``s_k = min(s_tip + k * v_ref * dt, L)``, so it
    stops at the end of the path (the target). Reference heading is the path tangent at
    ``s_k``, unwrapped so that it starts within pi of the tip heading and changes continuously
    along the horizon (the cost uses plain angle differences). Reference velocity is
    ``v_ref * tangent`` while the reference moves and zero once it has reached the target.

    Args:
      x0: (5,) tip state.
      path_xy: (M, 2) centreline polyline in mm, insertion side -> target.
      horizon: H.
      dt_s: step in s.
      v_ref_mm_s: reference speed along the path in mm/s (>= 0).

    Returns:
      (H + 1, 5) reference states for k = 0 .. H.
    """
    _check_path(path_xy)
    s_tip = closest_arclength(x0[:2], path_xy)
    length = polyline_arclength(path_xy)[-1]
    s_free = s_tip + v_ref_mm_s * dt_s * jnp.arange(horizon + 1, dtype=x0.dtype)
    point, tangent = point_at_arclength(path_xy, s_free)
    moving = (s_free < length).astype(x0.dtype)
    vel = v_ref_mm_s * moving[:, None] * tangent
    ang = jnp.arctan2(tangent[:, 1], tangent[:, 0])
    theta0 = x0[4] + _wrap(ang[0] - x0[4])
    theta = theta0 + jnp.concatenate([jnp.zeros((1,), x0.dtype), jnp.cumsum(_wrap(jnp.diff(ang)))])
    return jnp.concatenate([point, vel, theta[:, None]], axis=-1)
