"""Wall contact from the vessel's signed-distance field, written into MJX's contact arrays.

MJX collides meshes only as convex hulls, so the lumen cannot be a collision geom. Instead the capsules of the
wire own contact slots (explicit ``<pair>``s against a static proxy sphere, see ``guidewire.py``; a slot covers
part of a capsule's axis, ``SlotLayout``). After
``mjx.collision`` has filled the slots (with meaningless sphere-capsule results but the right friction, solref,
solimp, margin and condim from the pairs), ``write_sdf_contacts`` overwrites each slot's (and remembers the slots'
points along their capsules in ``d.userdata``, extra samples for the next step: ``local_maxima_parameters``)

* ``dist``: ``-(sdf(p*) + r)``, minus the penetration of the deepest point ``p*`` on the slot's part of the axis,
* ``pos``: midway between the wall point and the capsule surface point along the SDF gradient,
* ``frame``: rows (normal, tangent1, tangent2), normal ``= -grad sdf / |grad sdf|``: from the wall (geom1, the
  static proxy) into the lumen, towards the capsule (geom2), which is MuJoCo's convention (normal from geom1 to
  geom2),

so ``mjx.make_constraint`` and MuJoCo's soft-constraint solver handle the wall implicitly, with friction.

``sdf_fn`` is any pure JAX function ``p: (..., 3) mm -> (...) mm``, negative inside the lumen, whose gradient is the
outward wall normal (e.g. ``functools.partial(endojax.anatomy.vessel.sdf, tree)``).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

SdfFn = Callable[[jax.Array], jax.Array]


class DeepestPoints(NamedTuple):
    """The deepest point of each capsule against the lumen wall.

    axis_point: (C, 3) mm, point on the capsule's axis with the largest SDF.
    sdf: (C,) mm, SDF there (> 0: the axis is outside the lumen).
    normal: (C, 3) unit, -grad sdf: the wall's normal pointing into the lumen.
    penetration: (C,) mm, ``sdf + radius``: how far the capsule surface reaches past the wall (> 0 penetrates).
    parameter: (C,) the point's parameter along the capsule's axis (``slot_points``; None elsewhere).
    """

    axis_point: jax.Array
    sdf: jax.Array
    normal: jax.Array
    penetration: jax.Array
    parameter: jax.Array | None = None


def introducer_sdf(p: jax.Array, insertion_point: jax.Array, insertion_dir: jax.Array, length_mm: float,
                   radius_mm: float) -> jax.Array:
    """SDF (..., ) mm of a straight introducer lumen: a capsule from the insertion point back along -dir.

    Union it (``jnp.minimum``) with a vessel SDF so the not-yet-inserted wire has a lumen. ``length_mm`` should be
    at least the wire length. p: (..., 3) mm; insertion_point (3,) mm; insertion_dir (3,) unit.
    """
    a = jnp.asarray(insertion_point)
    d = jnp.asarray(insertion_dir)
    d = d / jnp.linalg.norm(d)
    t = jnp.clip(jnp.sum((p - a) * d, axis=-1), -length_mm, 0.0)
    q = a + t[..., None] * d
    return jnp.linalg.norm(p - q, axis=-1) - radius_mm


def capsule_axes(d: mjx.Data, geom_ids: np.ndarray, m: mjx.Model) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Axis end points (C, 3), (C, 3) mm and radii (C,) mm of capsules ``geom_ids`` (static ints)."""
    pos = d.geom_xpos[geom_ids]
    axis = d.geom_xmat[geom_ids][:, :, 2]  # a capsule's axis is its local z
    half = m.geom_size[geom_ids, 1]
    radius = m.geom_size[geom_ids, 0]
    return pos - half[:, None] * axis, pos + half[:, None] * axis, radius


GOLDEN = 0.5 * (math.sqrt(5.0) - 1.0)  # 0.618...


def deepest_parameter(sdf_fn: SdfFn, a: jax.Array, b: jax.Array, n_samples: int, refine: int = 10) -> jax.Array:
    """(C,) parameter s in [0, 1] of the point ``a + s (b - a)`` with the largest SDF on each segment a->b (C, 3).

    Samples ``n_samples`` points (both ends included), then refines the best sample:

    * ``refine > 0``: a golden-section search for the maximum over the bracket of the best sample's neighbours,
      ``refine`` iterations (one SDF value each, plus two to start), shrinking the bracket by 0.618 each. Why:
      where the lumen widens abruptly (the introducer's mouth, a branch's ostium) the SDF along a capsule's axis
      has a kink at the rim, rising slowly on one side (at the capsule's small angle to the wall) and falling
      steeply on the other; the best coarse sample misses the peak by about (that angle) x (sample spacing),
      0.3-0.6 mm for a 40 mm body segment, and a parabola through a kink is no better. Golden-section converges
      on a kink as on a smooth maximum.
    * ``refine == 0``: a parabola through the best sample and its neighbours (exact for smooth maxima only).
    """
    ab = b - a
    f = _sdf_along(sdf_fn, a, ab, jnp.linspace(0.0, 1.0, n_samples))  # (C, S)
    i = jnp.argmax(f, axis=1)
    return _refine_sample(sdf_fn, a, ab, f, i, refine)


def _sdf_along(sdf_fn: SdfFn, a: jax.Array, ab: jax.Array, t: jax.Array) -> jax.Array:
    """(C, S) SDF at the points a + t ab of segments a, ab (C, 3), for parameters t (S,) shared or (C, S)."""
    t = jnp.broadcast_to(t, (a.shape[0],) + t.shape[-1:])
    return sdf_fn(a[:, None, :] + t[:, :, None] * ab[:, None, :])


def _sample_bracket(f: jax.Array, i: jax.Array) -> tuple[jax.Array, ...]:
    """The golden-section bracket of sample ``i`` (C,) of the samples ``f`` (C, S) at linspace(0, 1, S):
    (lo, mid, hi, f_lo, f_mid, f_hi) for ``_refine_bracket`` (f_lo and f_hi, only the parabola's, are f_mid)."""
    n_samples = f.shape[1]
    last = max(n_samples - 1, 1)
    fi = jnp.take_along_axis(f, i[:, None], axis=1)[:, 0]
    return jnp.maximum(i - 1, 0) / last, i / last, jnp.minimum(i + 1, n_samples - 1) / last, fi, fi, fi


def _refine_sample(sdf_fn: SdfFn, a: jax.Array, ab: jax.Array, f: jax.Array, i: jax.Array, refine: int) -> jax.Array:
    """(C,) parameter of the maximum near sample ``i`` (C,) of the samples ``f`` (C, S) at linspace(0, 1, S).

    ``deepest_parameter``'s refinement: golden-section over the bracket [i - 1, i + 1] (``refine > 0``) or a
    parabola (``refine == 0``); the result is never worse than sample i.
    """
    n_samples = f.shape[1]
    last = max(n_samples - 1, 1)
    if refine > 0 and n_samples >= 2:
        return _refine_bracket(sdf_fn, a, ab, *_sample_bracket(f, i), refine)
    if n_samples >= 3:
        c = jnp.clip(i, 1, n_samples - 2)
        fm, f0, fp = (jnp.take_along_axis(f, (c + o)[:, None], axis=1)[:, 0] for o in (-1, 0, 1))
        curv = fm - 2.0 * f0 + fp
        shift = jnp.where(curv < -1e-12, 0.5 * (fm - fp) / jnp.where(curv < -1e-12, curv, -1.0), 0.0)
        # stay within one sample of the best sample
        u = jnp.clip(c + shift, jnp.maximum(i - 1, 0), jnp.minimum(i + 1, n_samples - 1))
        return jnp.where(curv < -1e-12, u, i.astype(u.dtype)) / last
    return i.astype(f.dtype) / last


def top_local_maxima(f: jax.Array, k: int) -> jax.Array:
    """(C, k) indices of the k largest local maxima of samples ``f`` (C, S) (in order along the axis), largest first.

    A sample is a local maximum if no neighbour exceeds it (an end sample has one neighbour). Each pick removes
    its own and its neighbours' indices, so the brackets [i - 1, i + 1] of the picks never overlap beyond an end
    point. Where fewer than k local maxima remain, the largest remaining samples fill in.
    """
    n = f.shape[1]
    neg = jnp.full_like(f[:, :1], -jnp.inf)
    left = jnp.concatenate([neg, f[:, :-1]], axis=1)
    right = jnp.concatenate([f[:, 1:], neg], axis=1)
    is_max = (f >= left) & (f >= right)
    # local maxima rank before every other sample (SDF values here are mm, far below the offset)
    score = jnp.where(is_max, f, f - 1.0e4)
    idx = jnp.arange(n)
    picks = []
    for _ in range(k):
        i = jnp.argmax(score, axis=1)
        picks.append(i)
        score = jnp.where(jnp.abs(idx[None, :] - i[:, None]) <= 1, -jnp.inf, score)
    return jnp.stack(picks, axis=1)


def _refine_bracket(sdf_fn: SdfFn, a: jax.Array, ab: jax.Array, lo: jax.Array, mid: jax.Array, hi: jax.Array,
                    f_lo: jax.Array, f_mid: jax.Array, f_hi: jax.Array, refine: int) -> jax.Array:
    """(C,) parameter of the maximum in [lo, hi] (C,) around the sample ``mid`` (the best of the three samples).

    Golden-section search (``refine > 0`` iterations) or, with ``refine == 0``, the vertex of the parabola through
    the three samples; the result is never worse than ``mid``.
    """
    if refine > 0:
        along = lambda s: sdf_fn(a + s[:, None] * ab)  # (C,) -> (C,)
        c = hi - GOLDEN * (hi - lo)
        e = lo + GOLDEN * (hi - lo)
        fc, fe = along(c), along(e)

        def shrink(_, x):
            lo, hi, c, e, fc, fe = x
            left = fc > fe  # the maximum lies in [lo, e]: drop (e, hi]
            lo2, hi2 = jnp.where(left, lo, c), jnp.where(left, e, hi)
            new = jnp.where(left, hi2 - GOLDEN * (hi2 - lo2), lo2 + GOLDEN * (hi2 - lo2))
            fnew = along(new)
            c2, fc2 = jnp.where(left, new, e), jnp.where(left, fnew, fe)
            e2, fe2 = jnp.where(left, c, new), jnp.where(left, fc, fnew)
            return lo2, hi2, c2, e2, fc2, fe2

        # a loop, not unrolled: keeps the compiled program small (compile time is a budget, docs/physics.md)
        _, _, c, e, fc, fe = jax.lax.fori_loop(0, refine, shrink, (lo, hi, c, e, fc, fe))
        # the best of the sample and the two final interior points (a maximum at a bracket end stays a sample)
        return jnp.where(jnp.maximum(fc, fe) > f_mid, jnp.where(fc >= fe, c, e), mid)
    # parabola through (lo, f_lo), (mid, f_mid), (hi, f_hi), kept within the bracket
    d0, d2 = mid - lo, mid - hi
    num = d0 * d0 * (f_mid - f_hi) - d2 * d2 * (f_mid - f_lo)
    den = d0 * (f_mid - f_hi) - d2 * (f_mid - f_lo)
    ok = (jnp.abs(den) > 1e-12) & (d0 > 0) & (d2 < 0)
    u = jnp.clip(mid - 0.5 * num / jnp.where(ok, den, 1.0), lo, hi)
    return jnp.where(ok, u, mid)


def local_maxima_parameters(sdf_fn: SdfFn, a: jax.Array, b: jax.Array, k: int, n_samples: int,
                            refine: int = 10, previous: jax.Array | None = None) -> jax.Array:
    """(C, k) parameters s in [0, 1] of the k deepest local maxima of the SDF along each segment a->b (C, 3).

    ``(n_samples - 1) k + 1`` samples over the whole segment (the sample points of k equal parts with
    ``n_samples`` each), plus the ``previous`` (C, k) parameters (the slots' points of the last step) as extra
    samples; the k largest local maxima of them, in order along the axis (``top_local_maxima``), each refined
    over the bracket of its neighbouring samples like ``deepest_parameter``.

    Why the whole axis and not k fixed parts: a rigid segment levered over a rim (the introducer's mouth) touches
    the wall at the rim and, on the opposite side, at an end; with one slot per half both contacts fell in one
    half whenever the rim was in the half with the end, the slot jumped between the two, and the side it left,
    pressed by the drive, sank 0.8-1.1 mm into the wall within one 5 ms step. Why the previous points: the rim is
    a sharp peak of the SDF along the axis (a kink) next to a valley, so 4.6 mm samples on a 37 mm segment can
    have both its neighbours below the end sample, and then it is no sampled local maximum at all; a peak found
    once moves by a fraction of a millimetre per step, so the last step's point is a sample next to it
    (docs/physics.md, "Stability").
    """
    rep = lambda x: jnp.repeat(x, k, axis=0)
    brackets = _local_maxima_brackets(sdf_fn, a, b, k, n_samples, previous)
    return _refine_bracket(sdf_fn, rep(a), rep(b - a), *brackets, refine).reshape(-1, k)


def _local_maxima_brackets(sdf_fn: SdfFn, a: jax.Array, b: jax.Array, k: int, n_samples: int,
                           previous: jax.Array | None) -> tuple[jax.Array, ...]:
    """``local_maxima_parameters``' samples: (lo, mid, hi, f_lo, f_mid, f_hi), each (C k,), capsule by capsule."""
    n = (n_samples - 1) * k + 1
    t = jnp.broadcast_to(jnp.linspace(0.0, 1.0, n, dtype=a.dtype), (a.shape[0], n))
    if previous is not None:
        t = jnp.sort(jnp.concatenate([t, jnp.clip(previous.astype(a.dtype), 0.0, 1.0)], axis=1), axis=1)
    ab = b - a
    f = _sdf_along(sdf_fn, a, ab, t)  # (C, S)
    idx = top_local_maxima(f, k)  # (C, k)
    last = t.shape[1] - 1
    lo_i, hi_i = jnp.maximum(idx - 1, 0), jnp.minimum(idx + 1, last)
    take = lambda x, j: jnp.take_along_axis(x, j, axis=1).reshape(-1)
    return take(t, lo_i), take(t, idx), take(t, hi_i), take(f, lo_i), take(f, idx), take(f, hi_i)


def deepest_points(sdf_fn: SdfFn, a: jax.Array, b: jax.Array, radius: jax.Array, n_samples: int,
                   refine: int = 10) -> DeepestPoints:
    """Deepest point of each capsule a->b (C, 3) mm of ``radius`` (C,) mm against the SDF.

    ``deepest_parameter`` finds the point (``n_samples + refine + 2`` SDF values with golden-section,
    ``n_samples + 1`` with the parabola), then one value and gradient there. An interior point takes the normal
    perpendicular to the axis (``point_contacts``); at an end the wall may face the capsule's end cap (the tip
    against a closed vessel), so the gradient stays as it is.
    """
    s = deepest_parameter(sdf_fn, a, b, n_samples, refine)
    ab = b - a
    interior = (s > 1e-6) & (s < 1.0 - 1e-6)
    return point_contacts(sdf_fn, a + s[:, None] * ab, radius, ab, interior)


def point_contacts(sdf_fn: SdfFn, p: jax.Array, radius: jax.Array, axis: jax.Array | None = None,
                   perpendicular: jax.Array | None = None) -> DeepestPoints:
    """Value, normal and penetration of spheres of ``radius`` (C,) mm at points p (C, 3) mm.

    Where ``perpendicular`` (C,) bool is set, the normal is the SDF gradient with its component along ``axis``
    (C, 3) removed. Why: at a smooth interior maximum of the SDF along a capsule's axis the gradient is already
    perpendicular to it, so nothing changes there; but at a kink of the SDF, where the lumen widens abruptly
    (the introducer's mouth, a branch's ostium: the union of two tubes has a rim there), the gradient is the one
    of whichever tube wins the min, e.g. the wide vessel's end sphere, whose normal runs nearly along the wire.
    A contact with that normal holds the wire against insertion and leaves it free to slide sideways over the
    rim. The true nearest wall point is on the rim, across the axis, which the perpendicular part of either
    one-sided gradient points to.
    """
    value, grad = jax.vmap(jax.value_and_grad(lambda x: sdf_fn(x)))(p)
    if axis is not None:
        u = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), 1e-9)
        g_perp = grad - jnp.sum(grad * u, axis=-1, keepdims=True) * u
        keep = perpendicular & (jnp.linalg.norm(g_perp, axis=-1) > 1e-6)
        grad = jnp.where(keep[:, None], g_perp, grad)
    gnorm = jnp.linalg.norm(grad, axis=-1, keepdims=True)
    # on the medial axis the gradient may vanish; the contact is then far from active, any unit normal will do
    normal = jnp.where(gnorm > 1e-9, -grad / jnp.maximum(gnorm, 1e-9), jnp.array([0.0, 0.0, 1.0]))
    return DeepestPoints(p, value, normal, value + radius)


def contact_frames(normal: jax.Array) -> jax.Array:
    """(C, 3, 3) right-handed frames whose first row is the unit ``normal`` (C, 3)."""
    # pick the helper axis least aligned with the normal, then Gram-Schmidt
    helper = jnp.where(jnp.abs(normal[:, :1]) < 0.57, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    t1 = jnp.cross(normal, helper)
    t1 = t1 / jnp.linalg.norm(t1, axis=-1, keepdims=True)
    t2 = jnp.cross(normal, t1)
    return jnp.stack([normal, t1, t2], axis=1)


# includemargin given to mjx.make_constraint so that it builds every contact row with its full Jacobian; the rows'
# reference acceleration and impedance are then recomputed from the true distance by ``speculative_rows``.
ALWAYS_ACTIVE_MM = 1.0e4


class SlotLayout(NamedTuple):
    """What each contact slot covers (static numpy arrays, (C,) in contact order; see ``guidewire.py``).

    A slot finds the deepest point of its capsule's axis over the part ``[t0, t1]`` (0: the capsule's ``a`` end,
    1: its ``b`` end, as ``capsule_axes`` returns them), or, with a ``rank``, one of the capsule's deepest local
    maxima. Body segments have two slots: a rigid segment levered over a rim (the introducer's mouth) touches the
    wall at the rim and, on the opposite side, at an end; one slot per segment holds only the deeper of the two,
    and its normal flips between them.

    geoms: capsule geom ids; t0, t1: the slot's part of the axis;
    a_next, b_next: the capsule joined at the a / b end (-1: a free end, the tip, or the drive's segment 0);
    rank: None, or per slot -1 (the deepest point of [t0, t1]) or r >= 0: the slot holds the (r + 1)-th deepest
      local maximum of its whole capsule's axis among the capsule's k slots (``local_maxima_parameters``; the
      capsule's slots then have t0 = 0, t1 = 1 and ranks 0 .. k - 1). ``GuidewireConfig.contact_slot_split``.
    """

    geoms: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    a_next: np.ndarray
    b_next: np.ndarray
    rank: np.ndarray | None = None


def slot_parameters(sdf_fn: SdfFn, a: jax.Array, b: jax.Array, layout: SlotLayout, n_samples: int,
                    refine: int, previous: jax.Array | None = None) -> jax.Array:
    """(C,) parameter along each slot's capsule axis a->b (C, 3) of the slot's contact point (``SlotLayout``).

    ``previous`` (C,): the slots' parameters of the last step, extra samples for the ranked slots (None: none).
    """
    t0 = jnp.asarray(layout.t0, a.dtype)
    t1 = jnp.asarray(layout.t1, a.dtype)
    ab = b - a
    rank = np.full(len(layout.geoms), -1) if layout.rank is None else np.asarray(layout.rank)
    geoms = np.asarray(layout.geoms)
    part = np.nonzero(rank < 0)[0]
    a2, b2 = a[part] + t0[part, None] * ab[part], a[part] + t1[part, None] * ab[part]
    s = jnp.zeros(len(layout.geoms), a.dtype)
    if refine == 0 or not np.any(rank >= 0):  # no ranked slots (or the parabola): each part on its own
        if part.size:
            u = deepest_parameter(sdf_fn, a2, b2, n_samples, refine)
            s = s.at[part].set(t0[part] + u * (t1[part] - t0[part]))
        if refine == 0 and np.any(rank >= 0):
            s = _ranked_parameters(sdf_fn, a, b, geoms, rank, n_samples, 0, previous, s)
        return s
    # one golden-section search for every slot (a loop per kind of slot costs more than the searches on CPU)
    starts, axes, brackets, slots = [], [], [], []
    if part.size:
        f = _sdf_along(sdf_fn, a2, b2 - a2, jnp.linspace(0.0, 1.0, n_samples, dtype=a.dtype))
        brackets.append(_sample_bracket(f, jnp.argmax(f, axis=1)))
        starts.append(a2), axes.append(b2 - a2), slots.append(part)
    for first, k, ids in _ranked_groups(geoms, rank):
        prev = None if previous is None else previous[ids].reshape(len(first), k)
        brackets.append(_local_maxima_brackets(sdf_fn, a[first], b[first], k, n_samples, prev))
        starts.append(jnp.repeat(a[first], k, axis=0)), axes.append(jnp.repeat(ab[first], k, axis=0))
        block = ids.reshape(len(first), k)  # pick r of capsule gi goes to its slot of rank r
        slots.append(np.take_along_axis(block, np.argsort(rank[block], axis=1), axis=1).reshape(-1))
    cat = lambda xs: jnp.concatenate(xs, axis=0)
    u = _refine_bracket(sdf_fn, cat(starts), cat(axes), *(cat([bk[j] for bk in brackets]) for j in range(6)),
                        refine)
    order = np.concatenate(slots)
    is_part = rank[order] < 0  # a part's parameter maps back onto the whole axis
    return s.at[order].set(np.where(is_part, layout.t0[order], 0.0).astype(a.dtype)
                           + u * np.where(is_part, layout.t1[order] - layout.t0[order], 1.0).astype(a.dtype))


def _ranked_groups(geoms: np.ndarray, rank: np.ndarray):
    """Static groups of ranked slots by k slots per capsule: (each capsule's first slot id, whose axis is the
    capsule's, k, the group's slot ids capsule by capsule)."""
    ranked = np.nonzero(rank >= 0)[0]
    counts = {int(g): int(np.sum(geoms[ranked] == g)) for g in np.unique(geoms[ranked])}
    for k in sorted(set(counts.values())):
        caps = [g for g in counts if counts[g] == k]
        ids = np.concatenate([ranked[geoms[ranked] == g] for g in caps])
        yield ids[::k], k, ids


def _ranked_parameters(sdf_fn, a, b, geoms, rank, n_samples, refine, previous, s):
    """``slot_parameters`` of the ranked slots, one ``local_maxima_parameters`` per group (the parabola's path)."""
    for first, k, ids in _ranked_groups(geoms, rank):
        prev = None if previous is None else previous[ids].reshape(len(first), k)
        par = local_maxima_parameters(sdf_fn, a[first], b[first], k, n_samples, refine, prev)  # (G, k)
        rows = np.repeat(np.arange(len(first)), k)
        s = s.at[ids].set(par[rows, rank[ids]])
    return s


def slot_points(m: mjx.Model, d: mjx.Data, sdf_fn: SdfFn, layout: SlotLayout, n_samples: int,
                refine: int) -> DeepestPoints:
    """Contact point of every slot (``SlotLayout``): fields (C, 3) / (C,).

    Normals (``point_contacts``): perpendicular to the capsule's axis inside it, perpendicular to the wire's
    tangent (the two capsules' mean axis) at a joint, the plain SDF gradient at the free tip end.
    """
    a, b, r = capsule_axes(d, layout.geoms, m)
    ab = b - a
    s = slot_parameters(sdf_fn, a, b, layout, n_samples, refine, remembered_parameters(d, layout))
    axis = d.geom_xmat[layout.geoms][:, :, 2]
    a_axis = d.geom_xmat[np.maximum(layout.a_next, 0)][:, :, 2]
    b_axis = d.geom_xmat[np.maximum(layout.b_next, 0)][:, :, 2]
    at_a, at_b = s <= 1e-6, s >= 1.0 - 1e-6
    tangent = jnp.where(at_a[:, None], axis + a_axis, jnp.where(at_b[:, None], axis + b_axis, axis))
    free = (at_a & (layout.a_next < 0)) | (at_b & (layout.b_next < 0))
    return point_contacts(sdf_fn, a + s[:, None] * ab, r, tangent, ~free)._replace(parameter=s)


def remembered_parameters(d: mjx.Data, layout: SlotLayout) -> jax.Array | None:
    """(C,) the slots' axis parameters of the last step, kept in ``d.userdata`` (``write_sdf_contacts`` stores
    them; the MJCF sizes ``nuserdata``); None where the layout has no ranked slots or the data no room."""
    c = len(layout.geoms)
    if layout.rank is None or not np.any(np.asarray(layout.rank) >= 0) or d.userdata.shape[-1] < c:
        return None
    return d.userdata[..., :c]


def write_sdf_contacts(m: mjx.Model, d: mjx.Data, sdf_fn: SdfFn, layout: SlotLayout, n_samples: int,
                       refine: int = 10) -> tuple[mjx.Data, DeepestPoints, jax.Array]:
    """Overwrite the contact slots' dist / pos / frame from the SDF. Call after ``mjx.collision``.

    The slots' ``includemargin`` is set to ``ALWAYS_ACTIVE_MM`` so that ``mjx.make_constraint`` keeps every row;
    call ``speculative_rows`` after it.

    Args:
      m, d: MJX model and data after ``mjx.collision`` (kinematics done).
      sdf_fn: lumen SDF, (..., 3) mm -> (...) mm.
      layout: what each slot is (``SlotLayout``, static).
      n_samples, refine: points per capsule axis and golden-section iterations (``deepest_points``).
    Returns:
      the data with contacts replaced (and the slots' axis parameters in ``userdata`` where the layout has ranked
      slots), the contact points (C = ncon, in slot order) and the pairs' margins (C,) mm.
    """
    deep = slot_points(m, d, sdf_fn, layout, n_samples, refine)
    if remembered_parameters(d, layout) is not None:  # the next step's extra samples (``local_maxima_parameters``)
        d = d.replace(userdata=d.userdata.at[..., :len(layout.geoms)].set(deep.parameter.astype(d.userdata.dtype)))
    r = deep.penetration - deep.sdf  # the slot's radius
    # midpoint between the wall point (p - sdf * g) and the capsule surface point (p + r * g), g = -normal
    pos = deep.axis_point - deep.normal * (0.5 * (r - deep.sdf))[:, None]
    c = d._impl.contact
    margin = c.includemargin
    c = c.replace(dist=-deep.penetration, pos=pos, frame=contact_frames(deep.normal),
                  includemargin=jnp.full_like(margin, ALWAYS_ACTIVE_MM))
    return d.tree_replace({"_impl.contact": c}), deep, margin


def _kbi(m: mjx.Model, solref: jax.Array, solimp: jax.Array, pos: jax.Array):
    """MuJoCo's soft-constraint stiffness, damping and impedance (mujoco.readthedocs.io, 'Solver parameters')."""
    timeconst, dampratio = solref[..., 0], solref[..., 1]
    if not m.opt.disableflags & mjx.DisableBit.REFSAFE:
        timeconst = jnp.maximum(timeconst, 2 * m.opt.timestep)
    dmin = jnp.clip(solimp[..., 0], mujoco.mjMINIMP, mujoco.mjMAXIMP)
    dmax = jnp.clip(solimp[..., 1], mujoco.mjMINIMP, mujoco.mjMAXIMP)
    width = jnp.maximum(mujoco.mjMINVAL, solimp[..., 2])
    mid = jnp.clip(solimp[..., 3], mujoco.mjMINIMP, mujoco.mjMAXIMP)
    power = jnp.maximum(1.0, solimp[..., 4])
    k = 1.0 / (dmax * dmax * timeconst * timeconst * dampratio * dampratio)
    b = 2.0 / (dmax * timeconst)
    k = jnp.where(solref[..., 0] <= 0, -solref[..., 0] / (dmax * dmax), k)
    b = jnp.where(solref[..., 1] <= 0, -solref[..., 1] / dmax, b)
    x = jnp.abs(pos) / width
    y = jnp.where(x < mid, x ** power / mid ** (power - 1), 1 - (1 - x) ** power / (1 - mid) ** (power - 1))
    imp = jnp.clip(dmin + y * (dmax - dmin), dmin, dmax)
    imp = jnp.where(x > 1.0, dmax, imp)
    return k, b, imp


def speculative_rows(m: mjx.Model, d: mjx.Data, margin: jax.Array, rows: np.ndarray, body2: np.ndarray) -> mjx.Data:
    """Recompute the wall contacts' constraint rows from the true distance, keeping every row active.

    MJX (like MuJoCo) drops a contact row until the geoms penetrate. A quasi-static wire can move further than its
    radius in one step (a J-tip springing off a wall, a buckling wire), so a row that appears only after
    penetration lets it sink in. Here every slot's rows stay in the solver with ``pos = dist - margin``, which may
    be positive (a gap): the reference acceleration ``aref = -b J v - k imp pos`` then bounds how fast the wire may
    close the gap (MuJoCo's critically damped reference dynamics), and the unilateral solver applies force only
    when the wire would approach faster than that: a speculative contact. With penetration (pos < 0) the row is
    exactly MuJoCo's.

    Args:
      m, d: after ``mjx.make_constraint`` on contacts written by ``write_sdf_contacts``.
      margin: (C,) mm, the pairs' margins (returned by ``write_sdf_contacts``).
      rows: (C, R) static efc row indices of each contact (R = 1 frictionless, 2 (condim - 1) pyramidal).
      body2: (C,) static body id of each slot's capsule (geom1 is the static wall proxy, body 0).
    """
    c = d._impl.contact
    pos = c.dist - margin  # (C,)
    k, b, imp = _kbi(m, c.solref, c.solimp, pos)
    invweight = m.body_invweight0[body2, 0]  # + world's, which is 0
    if rows.shape[1] > 1:  # pyramidal: MuJoCo's common edge weight
        mu = c.friction[:, 0]
        invweight = invweight * (1 + mu * mu) * 2 * mu * mu / m.opt.impratio
    r = jnp.maximum(invweight * (1 - imp) / imp, mujoco.mjMINVAL)
    efc_j = d._impl.efc_J[rows]  # (C, R, nv)
    jv = efc_j @ d.qvel
    aref = -b[:, None] * jv - (k * imp * pos)[:, None]
    flat = rows.reshape(-1)
    rep = lambda x: jnp.broadcast_to(x[:, None], rows.shape).reshape(-1)
    return d.tree_replace({
        "_impl.efc_aref": d._impl.efc_aref.at[flat].set(aref.reshape(-1)),
        "_impl.efc_D": d._impl.efc_D.at[flat].set(rep(1.0 / r)),
        "_impl.efc_pos": d._impl.efc_pos.at[flat].set(rep(c.dist)),
        "_impl.efc_margin": d._impl.efc_margin.at[flat].set(rep(margin)),
    })
