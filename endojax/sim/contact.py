"""Wall contact from the vessel's signed-distance field, written into MJX's contact arrays.

MJX collides meshes only as convex hulls, so the lumen cannot be a collision geom. Instead the capsules of the
wire own contact slots (explicit ``<pair>``s against a static proxy sphere, see ``guidewire.py``; a slot covers
part of a capsule's axis, ``SlotLayout``). After
``mjx.collision`` has filled the slots (with meaningless sphere-capsule results but the right friction, solref,
solimp, margin and condim from the pairs), ``write_sdf_contacts`` overwrites each slot's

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
    """

    axis_point: jax.Array
    sdf: jax.Array
    normal: jax.Array
    penetration: jax.Array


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
    t = jnp.linspace(0.0, 1.0, n_samples)
    ab = b - a
    f = sdf_fn(a[:, None, :] + t[None, :, None] * ab[:, None, :])  # (C, S)
    i = jnp.argmax(f, axis=1)
    last = max(n_samples - 1, 1)
    if refine > 0 and n_samples >= 2:
        along = lambda s: sdf_fn(a + s[:, None] * ab)  # (C,) -> (C,)
        lo = jnp.maximum(i - 1, 0) / last
        hi = jnp.minimum(i + 1, n_samples - 1) / last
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
        fi = jnp.take_along_axis(f, i[:, None], axis=1)[:, 0]
        s = jnp.where(fc >= fe, c, e)
        return jnp.where(jnp.maximum(fc, fe) > fi, s, i / last)
    if n_samples >= 3:
        c = jnp.clip(i, 1, n_samples - 2)
        fm, f0, fp = (jnp.take_along_axis(f, (c + o)[:, None], axis=1)[:, 0] for o in (-1, 0, 1))
        curv = fm - 2.0 * f0 + fp
        shift = jnp.where(curv < -1e-12, 0.5 * (fm - fp) / jnp.where(curv < -1e-12, curv, -1.0), 0.0)
        # stay within one sample of the best sample
        u = jnp.clip(c + shift, jnp.maximum(i - 1, 0), jnp.minimum(i + 1, n_samples - 1))
        return jnp.where(curv < -1e-12, u, i.astype(u.dtype)) / last
    return i.astype(t.dtype) / last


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
    1: its ``b`` end, as ``capsule_axes`` returns them). Body segments are split over two slots: a rigid segment
    levered over a rim (the introducer's mouth) touches the wall near one end and, on the opposite side, at the
    other; one slot per segment holds only the deeper of the two, and its normal flips between them.

    geoms: capsule geom ids; t0, t1: the slot's part of the axis;
    a_next, b_next: the capsule joined at the a / b end (-1: a free end, the tip, or the drive's segment 0).
    """

    geoms: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    a_next: np.ndarray
    b_next: np.ndarray


def slot_points(m: mjx.Model, d: mjx.Data, sdf_fn: SdfFn, layout: SlotLayout, n_samples: int,
                refine: int) -> DeepestPoints:
    """Contact point of every slot (``SlotLayout``): fields (C, 3) / (C,).

    Normals (``point_contacts``): perpendicular to the capsule's axis inside it, perpendicular to the wire's
    tangent (the two capsules' mean axis) at a joint, the plain SDF gradient at the free tip end.
    """
    a, b, r = capsule_axes(d, layout.geoms, m)
    ab = b - a
    a2 = a + jnp.asarray(layout.t0, a.dtype)[:, None] * ab
    b2 = a + jnp.asarray(layout.t1, a.dtype)[:, None] * ab
    s = layout.t0 + deepest_parameter(sdf_fn, a2, b2, n_samples, refine) * (layout.t1 - layout.t0)
    axis = d.geom_xmat[layout.geoms][:, :, 2]
    a_axis = d.geom_xmat[np.maximum(layout.a_next, 0)][:, :, 2]
    b_axis = d.geom_xmat[np.maximum(layout.b_next, 0)][:, :, 2]
    at_a, at_b = s <= 1e-6, s >= 1.0 - 1e-6
    tangent = jnp.where(at_a[:, None], axis + a_axis, jnp.where(at_b[:, None], axis + b_axis, axis))
    free = (at_a & (layout.a_next < 0)) | (at_b & (layout.b_next < 0))
    return point_contacts(sdf_fn, a + s[:, None] * ab, r, tangent, ~free)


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
      the data with contacts replaced, the contact points (C = ncon, in slot order) and the pairs' margins (C,) mm.
    """
    deep = slot_points(m, d, sdf_fn, layout, n_samples, refine)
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
