"""Exact projection onto the admissible control set of the guidewire.

The set, for ``u = [v, omega]`` (mm/s, rad/s):

    S = {lo <= u <= hi} ∩ {|omega| <= kappa * (|v| + eps)}

is not convex (it pinches to ``|omega| <= kappa * eps`` at ``v = 0``), but it is the union of two
convex polygons, ``S+ = S ∩ {v >= 0}`` and ``S- = S ∩ {v <= 0}``. Each is bounded by a lower
chain ``max(omega_lo, -kappa (|v| + eps))`` and an upper chain ``min(omega_hi, kappa (|v| + eps))``,
so it has at most six vertices. The projection onto a convex polygon is the point itself when it
is inside and otherwise the nearest of the projections onto its edges; the projection onto S is
the nearer of the two polygon projections. Clipping v and then omega is *not* this projection.

All functions broadcast over leading axes and are jit / vmap / grad friendly (no data-dependent
control flow). A diagonal ``metric`` ``m`` gives the projection in the norm
``sum_i m_i (p_i - u_i)^2``; it is the Euclidean projection after scaling coordinates by
``sqrt(m)``, under which S keeps its form (box, kappa and eps rescale).

Precondition (checked by :class:`~endojax.control.nmpc.NMPCConfig`): ``lo <= 0 <= hi``
componentwise, ``kappa >= 0``, ``eps >= 0``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_TINY = 1e-30


def _project_half(v, w, v_hi, w_lo, w_hi, kappa, eps):
    """Euclidean projection of (v, w) onto the convex polygon
    {0 <= v <= v_hi, max(w_lo, -kappa (v + eps)) <= w <= min(w_hi, kappa (v + eps))}.

    Returns (pv, pw, squared distance); arguments broadcast to a common shape (...). The six
    edges are a trailing axis, and the nearest edge point is picked by a one-hot mask rather
    than a gather, so XLA fuses it into few kernels (an unrolled running minimum made XLA
    recompute shared vertices and was 5x slower once kappa and eps vary per element).
    """
    v, w, v_hi, w_lo, w_hi, kappa, eps = jnp.broadcast_arrays(v, w, v_hi, w_lo, w_hi, kappa, eps)
    k_safe = jnp.maximum(kappa, _TINY)
    # Breakpoints where the curvature lines meet the omega box (clipped into [0, v_hi]).
    v_lo_break = jnp.clip(-w_lo / k_safe - eps, 0.0, v_hi)
    v_hi_break = jnp.clip(w_hi / k_safe - eps, 0.0, v_hi)
    zero = jnp.zeros_like(v_hi)
    # (..., 6) counter-clockwise vertices: three on the lower chain, three on the upper one;
    # repeated vertices give harmless zero-length edges.
    vs = jnp.stack([zero, v_lo_break, v_hi, v_hi, v_hi_break, zero], axis=-1)
    k, e = kappa[..., None], eps[..., None]
    ws = jnp.concatenate(
        [
            jnp.maximum(w_lo[..., None], -k * (vs[..., :3] + e)),
            jnp.minimum(w_hi[..., None], k * (vs[..., 3:] + e)),
        ],
        axis=-1,
    )
    ev = jnp.roll(vs, -1, axis=-1) - vs
    ew = jnp.roll(ws, -1, axis=-1) - ws
    pv, pw = v[..., None], w[..., None]
    t = jnp.clip(((pv - vs) * ev + (pw - ws) * ew) / jnp.maximum(ev * ev + ew * ew, _TINY), 0.0, 1.0)
    cv = vs + t * ev
    cw = ws + t * ew
    d2 = (cv - pv) ** 2 + (cw - pw) ** 2
    first = jnp.arange(6) == jnp.argmin(d2, axis=-1)[..., None]
    best_v = jnp.sum(jnp.where(first, cv, 0.0), axis=-1)
    best_w = jnp.sum(jnp.where(first, cw, 0.0), axis=-1)
    inside = (
        (v >= 0.0)
        & (v <= v_hi)
        & (w >= jnp.maximum(w_lo, -kappa * (v + eps)))
        & (w <= jnp.minimum(w_hi, kappa * (v + eps)))
    )
    return (
        jnp.where(inside, v, best_v),
        jnp.where(inside, w, best_w),
        jnp.where(inside, 0.0, jnp.min(d2, axis=-1)),
    )


def project_euclidean(u: jax.Array, lo: jax.Array, hi: jax.Array, kappa, eps) -> jax.Array:
    """Euclidean projection onto {lo <= u <= hi} ∩ {|omega| <= kappa (|v| + eps)}.

    Args:
      u: (..., 2) points [v, omega].
      lo, hi: (..., 2) box bounds (broadcastable), lo <= 0 <= hi.
      kappa: (...) curvature bound (omega units per v unit), >= 0.
      eps: (...) offset in v units, >= 0.

    Returns:
      (..., 2) the nearest point of the set (ties go to the v >= 0 half).
    """
    lo = jnp.asarray(lo, u.dtype)
    hi = jnp.asarray(hi, u.dtype)
    v, w = u[..., 0], u[..., 1]
    pv_pos, pw_pos, d_pos = _project_half(v, w, hi[..., 0], lo[..., 1], hi[..., 1], kappa, eps)
    # The v <= 0 half is the mirror image (v -> -v) of a v >= 0 polygon.
    pv_neg, pw_neg, d_neg = _project_half(-v, w, -lo[..., 0], lo[..., 1], hi[..., 1], kappa, eps)
    take_pos = d_pos <= d_neg
    pv = jnp.where(take_pos, pv_pos, -pv_neg)
    pw = jnp.where(take_pos, pw_pos, pw_neg)
    return jnp.stack([pv, pw], -1)


def project(u: jax.Array, lo, hi, kappa, eps, metric: jax.Array | None = None) -> jax.Array:
    """Projection onto the admissible set in the norm ``sum_i metric_i (p_i - u_i)^2``.

    Args:
      u: (..., 2) points [v_mm_s, omega_rad_s].
      lo, hi: (..., 2) box bounds, lo <= 0 <= hi.
      kappa: curvature bound in rad/mm (omega per unit v), broadcastable to u[..., 0].
      eps: offset in mm/s, broadcastable to u[..., 0].
      metric: (..., 2) positive diagonal metric, or None for the Euclidean norm.

    Returns:
      (..., 2) the nearest admissible point; box bounds are met exactly (final clip of rounding).
    """
    lo = jnp.asarray(lo, u.dtype)
    hi = jnp.asarray(hi, u.dtype)
    if metric is None:
        p = project_euclidean(u, lo, hi, kappa, eps)
    else:
        s = jnp.sqrt(metric)
        sv, sw = s[..., 0], s[..., 1]
        p = project_euclidean(u * s, lo * s, hi * s, kappa * sw / sv, eps * sv) / s
    return jnp.clip(p, lo, hi)


def box_violation(u: jax.Array, lo, hi) -> jax.Array:
    """(...) largest amount by which u (..., 2) leaves the box, >= 0 (units of u)."""
    return jnp.max(jnp.maximum(jnp.maximum(lo - u, u - hi), 0.0), axis=-1)


def curvature_violation(u: jax.Array, kappa, eps) -> jax.Array:
    """(...) max(0, |omega| - kappa (|v| + eps)) in rad/s for u (..., 2)."""
    return jnp.maximum(jnp.abs(u[..., 1]) - kappa * (jnp.abs(u[..., 0]) + eps), 0.0)


def _half_unrolled(v, w, v_hi, w_lo, w_hi, kappa, eps):
    """:func:`_project_half` written edge by edge on arrays of one shape: (pv, pw, squared distance).

    The same vertices, edges and nearest-edge rule (first minimum on ties), but every step is an
    elementwise operation of the inputs' shape, so XLA fuses the whole projection into one or two
    kernels instead of a stack of (..., 6) arrays (far fewer kernels on CPU, where a small solve
    costs about a kernel launch per op).
    """
    k_safe = jnp.maximum(kappa, _TINY)
    v_lo_break = jnp.clip(-w_lo / k_safe - eps, 0.0, v_hi)
    v_hi_break = jnp.clip(w_hi / k_safe - eps, 0.0, v_hi)
    zero = jnp.zeros_like(v)
    vs = [zero, v_lo_break, v_hi, v_hi, v_hi_break, zero]
    ws = [jnp.maximum(w_lo, -kappa * (a + eps)) for a in vs[:3]] + [jnp.minimum(w_hi, kappa * (a + eps)) for a in vs[3:]]
    best_v = best_w = best_d = None
    for i in range(6):
        ev = vs[(i + 1) % 6] - vs[i]
        ew = ws[(i + 1) % 6] - ws[i]
        t = jnp.clip(((v - vs[i]) * ev + (w - ws[i]) * ew) / jnp.maximum(ev * ev + ew * ew, _TINY), 0.0, 1.0)
        cv = vs[i] + t * ev
        cw = ws[i] + t * ew
        d2 = (cv - v) ** 2 + (cw - w) ** 2
        if best_d is None:
            best_v, best_w, best_d = cv, cw, d2
        else:
            better = d2 < best_d
            best_v = jnp.where(better, cv, best_v)
            best_w = jnp.where(better, cw, best_w)
            best_d = jnp.where(better, d2, best_d)
    inside = (
        (v >= 0.0)
        & (v <= v_hi)
        & (w >= jnp.maximum(w_lo, -kappa * (v + eps)))
        & (w <= jnp.minimum(w_hi, kappa * (v + eps)))
    )
    return jnp.where(inside, v, best_v), jnp.where(inside, w, best_w), jnp.where(inside, 0.0, best_d)


def project_fused(u: jax.Array, lo, hi, kappa, eps, metric: jax.Array | None = None) -> jax.Array:
    """:func:`project` with the same result, written for few XLA kernels (see :func:`_half_unrolled`).

    Same arguments; ``lo``, ``hi`` are (2,) and ``kappa``, ``eps`` Python or 0-d scalars here.
    """
    lo = jnp.asarray(lo, u.dtype)
    hi = jnp.asarray(hi, u.dtype)
    v, w = u[..., 0], u[..., 1]
    if metric is None:
        sv = sw = jnp.ones_like(v)
    else:
        s = jnp.sqrt(metric)
        sv, sw = jnp.broadcast_to(s[..., 0], v.shape), jnp.broadcast_to(s[..., 1], v.shape)
    v, w = v * sv, w * sw
    k, e = kappa * sw / sv, eps * sv
    w_lo, w_hi = lo[1] * sw, hi[1] * sw
    pv_pos, pw_pos, d_pos = _half_unrolled(v, w, hi[0] * sv, w_lo, w_hi, k, e)
    pv_neg, pw_neg, d_neg = _half_unrolled(-v, w, -lo[0] * sv, w_lo, w_hi, k, e)
    take_pos = d_pos <= d_neg
    pv = jnp.where(take_pos, pv_pos, -pv_neg) / sv
    pw = jnp.where(take_pos, pw_pos, pw_neg) / sw
    return jnp.clip(jnp.stack([pv, pw], -1), lo, hi)
