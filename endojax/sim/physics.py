"""One physics step of the guidewire: MJX's stages composed by hand, with SDF wall contacts in between.

``mjx.step`` (mujoco-mjx 3.17) is ``forward`` then an integrator, and ``forward`` is
``fwd_position -> sensor_pos -> fwd_velocity -> sensor_vel -> fwd_actuation -> fwd_acceleration -> solve ->
sensor_acc``. ``step`` below is the same sequence with ``fwd_position`` unrolled so that the SDF contacts
(``endojax.sim.contact``) are written between ``mjx.collision`` and ``mjx.make_constraint``.

Everything here is a pure function of (model, data, ...), usable under ``jit`` and ``vmap``; the model is an
argument so that batched model fields (domain randomisation, per-environment insertion poses) work.

Usage::

    phys = make_physics(GuidewireConfig(), sdf_fn, insertion_point, insertion_dir)
    data = phys.init(phys.model, inserted_mm=20.0)
    data, stats = phys.substeps(phys.model, data, jnp.array([35.0, 0.0]), 10)   # ctrl = [v mm/s, omega rad/s]
    wire = phys.readout(phys.model, data)                                         # tip, tracking points, ...

``sdf_fn`` may be given to ``make_physics`` (fixed anatomy) or per call (``sdf_fn=``), e.g. built inside a
vmapped environment step from that environment's vessel tree.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from endojax.sim import contact as contact_lib
from endojax.sim import guidewire as gw
from endojax.sim import newton

SdfFn = contact_lib.SdfFn


class StepStats(NamedTuple):
    """Per-step (or, from ``substeps``, aggregated over the substeps) diagnostics, per environment.

    wall_force_sum_un: () total normal wall force [uN] (``substeps``: mean over the substeps).
    wall_force_max_un: () largest normal force of a single capsule contact [uN] (``substeps``: max).
    penetration_max_mm: () deepest capsule surface past the wall [mm] (<= 0: no contact) (``substeps``: max).
    finite: () bool, the state stayed finite (``substeps``: in every substep).
    outside: () bool, some capsule's axis left the lumen (sdf > 0) (``substeps``: in any substep).
    """

    wall_force_sum_un: jax.Array
    wall_force_max_un: jax.Array
    penetration_max_mm: jax.Array
    finite: jax.Array
    outside: jax.Array

    @property
    def ok(self) -> jax.Array:
        """() bool: no simulation failure (finite and inside the lumen)."""
        return self.finite & ~self.outside


class WireState(NamedTuple):
    """Readout of the wire at the data's current qpos (shapes for one environment).

    tip_mm: (3,) tip position [mm]; tip_dir: (3,) unit tangent at the tip (heading).
    tracking_mm: (K, 3) points along the distal wire [mm], at arc distances ``tracking_arc_mm`` from the tip.
    points_mm: (n+1, 3) joint positions from the proximal end to the tip [mm] (the wire polyline, for plots).
    inserted_mm: () inserted length [mm]: the ``insert`` slide joint.
    rotation_rad: () proximal rotation [rad]: the ``rotate`` hinge.
    wire_length_mm: () arc length [mm] from the tendon-length sensor (equals ``length_mm``: inextensibility).
    penetration_max_mm: () [mm] deepest capsule surface past the wall (nan without an SDF).
    finite: () bool, qpos and qvel are finite.
    """

    tip_mm: jax.Array
    tip_dir: jax.Array
    tracking_mm: jax.Array
    points_mm: jax.Array
    inserted_mm: jax.Array
    rotation_rad: jax.Array
    wire_length_mm: jax.Array
    penetration_max_mm: jax.Array
    finite: jax.Array


class Physics(NamedTuple):
    """Pure functions of the guidewire physics (see module docstring) and the models they run on.

    init(model, inserted_mm=0.0, rotation_rad=0.0) -> mjx.Data
        Wire at rest with the given inserted length [mm] and rotation [rad]: straight inside the introducer,
        relaxed (J-tip) past the insertion point. qvel = 0.
    step(model, data, ctrl, sdf_fn=None) -> (mjx.Data, StepStats)
        One physics step; ctrl (2,) = [v_insert mm/s, omega rad/s], clipped to the limits; insertion stops at
        0 and at length_mm.
    substeps(model, data, ctrl, n, sdf_fn=None) -> (mjx.Data, StepStats)
        ``n`` (static int) steps under ``lax.scan`` with constant ctrl; stats aggregated over the steps.
    readout(model, data, sdf_fn=None) -> WireState
        Tip, tracking points, polyline, inserted length, wire length and penetration at the current qpos.
    slot_layout, force_rows, slot_bodies: the static contact-slot tables (``contact.SlotLayout``; (C, R) efc rows
        of each slot; (C,) body of each slot's capsule), for diagnostics and stage benchmarks.
    """

    config: gw.GuidewireConfig
    mj_model: mujoco.MjModel
    model: mjx.Model
    init: Callable[..., mjx.Data]
    step: Callable[..., tuple[mjx.Data, StepStats]]
    substeps: Callable[..., tuple[mjx.Data, StepStats]]
    readout: Callable[..., WireState]
    tracking_arc_mm: np.ndarray
    slot_layout: contact_lib.SlotLayout | None = None
    force_rows: np.ndarray | None = None
    slot_bodies: np.ndarray | None = None


def load_model(config: gw.GuidewireConfig, insertion_point=(0.0, 0.0, 0.0),
               insertion_dir=(1.0, 0.0, 0.0)) -> tuple[mujoco.MjModel, mjx.Model]:
    """Compile the MJCF with MuJoCo and put it on the device with MJX."""
    mj_model = mujoco.MjModel.from_xml_string(gw.build_mjcf(config, insertion_point, insertion_dir))
    return mj_model, mjx.put_model(mj_model)


def set_insertion(model: mjx.Model, config: gw.GuidewireConfig, insertion_point: jax.Array,
                  insertion_dir: jax.Array) -> mjx.Model:
    """Model with the wire's drive moved to a new insertion pose (traceable; vmap it for per-env anatomies).

    insertion_point (3,) mm, insertion_dir (3,) (normalised here). Only ``body_pos``/``body_quat`` of the first
    segment change.
    """
    d = jnp.asarray(insertion_dir, dtype=jnp.float32)
    d = d / jnp.linalg.norm(d)
    x = jnp.array([1.0, 0.0, 0.0])
    c = jnp.dot(x, d)
    q = jnp.concatenate([jnp.atleast_1d(1.0 + c), jnp.cross(x, d)])
    q = jnp.where(c < -1 + 1e-6, jnp.array([0.0, 0.0, 0.0, 1.0]), q / jnp.linalg.norm(q))
    pos = jnp.asarray(insertion_point, dtype=jnp.float32) - config.length_mm * d
    body = 1  # seg0: the first body after the world
    return model.replace(body_pos=model.body_pos.at[body].set(pos), body_quat=model.body_quat.at[body].set(q))


def _qmul(u: jax.Array, v: jax.Array) -> jax.Array:
    """Quaternion product u * v, (..., 4) (w, x, y, z)."""
    uw, ux, uy, uz = jnp.moveaxis(u, -1, 0)
    vw, vx, vy, vz = jnp.moveaxis(v, -1, 0)
    return jnp.stack([uw * vw - ux * vx - uy * vy - uz * vz,
                      uw * vx + ux * vw + uy * vz - uz * vy,
                      uw * vy - ux * vz + uy * vw + uz * vx,
                      uw * vz + ux * vy - uy * vx + uz * vw], axis=-1)


def _qrot(v: jax.Array, q: jax.Array) -> jax.Array:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions.

    Written out per component: a `jnp.sum` over the 3-axis is a reduction, which ends an XLA fusion; in
    `chain_kinematics`' scan body they were kernels of their own (on the CPU 6% fewer tree-pass kernels without).
    """
    s, ux, uy, uz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    uv = 2 * (ux * vx + uy * vy + uz * vz)
    ss = s * s - (ux * ux + uy * uy + uz * uz)
    s2 = 2 * s
    return jnp.stack([uv * ux + ss * vx + s2 * (uy * vz - uz * vy),
                      uv * uy + ss * vy + s2 * (uz * vx - ux * vz),
                      uv * uz + ss * vz + s2 * (ux * vy - uy * vx)], axis=-1)


def _qmat(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        jnp.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1)], -2)


def _axis_angle(axis: jax.Array, angle: jax.Array) -> jax.Array:
    return jnp.concatenate([jnp.cos(0.5 * angle)[..., None], axis * jnp.sin(0.5 * angle)[..., None]], -1)


def chain_kinematics(m: mjx.Model, d: mjx.Data, joint: str, unroll: int = 1) -> mjx.Data:
    """``mjx.kinematics`` for the guidewire's serial chain, as a ``lax.scan`` along the wire.

    Same outputs as ``mjx.kinematics`` (normalised qpos, xanchor, xaxis, xpos, xquat, xmat, xipos, ximat, geom and
    site frames). Why: XLA:CPU fuses mjx's unrolled tree pass into kernels that recompute each parent quaternion
    for every use, so the cost of the unrolled pass grows exponentially with chain depth (on this jax 0.10 / mjx
    3.17: 0.1 ms at 4 bodies, 2.5 ms at 8, ~10 min at 10); a scan materialises each body's frame once and also
    keeps the compiled program size independent of the number of segments. ``joint``: "ball" or "hinge" (pairs).
    """
    qpos, qpos0 = d.qpos, m.qpos0
    # body 1 (seg0): slide `insert` then hinge `rotate`, both about local x, child of the world
    p, q = m.body_pos[1], m.body_quat[1]
    anc0, ax0 = _qrot(m.jnt_pos[0], q) + p, _qrot(m.jnt_axis[0], q)
    p = p + ax0 * (qpos[0] - qpos0[0])
    anc1, ax1 = _qrot(m.jnt_pos[1], q) + p, _qrot(m.jnt_axis[1], q)
    q = _qmul(q, _axis_angle(m.jnt_axis[1], qpos[1] - qpos0[1]))
    p = anc1 - _qrot(m.jnt_pos[1], q)

    if joint == "ball":
        qb = qpos[2:].reshape(-1, 4)
        qb = qb / (jnp.linalg.norm(qb, axis=-1, keepdims=True) + 1e-12)
        xs = (m.body_pos[2:], m.body_quat[2:], m.jnt_pos[2:], m.jnt_axis[2:], qb)

        def body(carry, x):
            p, q = carry
            bpos, bquat, jpos, jaxis, qloc = x
            p = p + _qrot(bpos, q)
            q = _qmul(q, bquat)
            anchor, axis = _qrot(jpos, q) + p, _qrot(jaxis, q)
            q = _qmul(q, qloc)
            p = anchor - _qrot(jpos, q)
            return (p, q), (p, q, anchor[None], axis[None])

        qpos = jnp.concatenate([qpos[:2], qb.reshape(-1)])
    else:
        nb = m.nbody - 2
        ang = (qpos[2:] - qpos0[2:]).reshape(nb, 2)
        xs = (m.body_pos[2:], m.body_quat[2:], m.jnt_pos[2:].reshape(nb, 2, 3), m.jnt_axis[2:].reshape(nb, 2, 3),
              ang)

        def body(carry, x):
            p, q = carry
            bpos, bquat, jpos, jaxis, a = x
            p = p + _qrot(bpos, q)
            q = _qmul(q, bquat)
            anchors, axes = [], []
            for k in range(2):
                anchor, axis = _qrot(jpos[k], q) + p, _qrot(jaxis[k], q)
                q = _qmul(q, _axis_angle(jaxis[k], a[k]))
                p = anchor - _qrot(jpos[k], q)
                anchors.append(anchor)
                axes.append(axis)
            return (p, q), (p, q, jnp.stack(anchors), jnp.stack(axes))

    _, (ps, qs, ancs, axs) = jax.lax.scan(body, (p, q), xs, unroll=unroll)
    xpos = jnp.concatenate([jnp.zeros((1, 3), p.dtype), p[None], ps])
    xquat = jnp.concatenate([jnp.array([[1.0, 0.0, 0.0, 0.0]], q.dtype), q[None], qs])
    xanchor = jnp.concatenate([anc0[None], anc1[None], ancs.reshape(-1, 3)])
    xaxis = jnp.concatenate([ax0[None], ax1[None], axs.reshape(-1, 3)])

    def to_global(bid, lpos, lquat):
        return xpos[bid] + _qrot(lpos, xquat[bid]), _qmat(_qmul(xquat[bid], lquat))

    xipos, ximat = to_global(np.arange(m.nbody), m.body_ipos, m.body_iquat)
    d = d.replace(qpos=qpos, xanchor=xanchor, xaxis=xaxis, xpos=xpos, xquat=xquat, xmat=_qmat(xquat),
                  xipos=xipos, ximat=ximat)
    geom_xpos, geom_xmat = to_global(np.asarray(m.geom_bodyid), m.geom_pos, m.geom_quat)
    site_xpos, site_xmat = to_global(np.asarray(m.site_bodyid), m.site_pos, m.site_quat)
    return d.replace(geom_xpos=geom_xpos, geom_xmat=geom_xmat, site_xpos=site_xpos, site_xmat=site_xmat)


INTRODUCER_BEND_KEPT = 0.01  # fraction of the J rest bend kept by `init` for the wire inside the introducer

# The stages of one physics step as jax.named_scope paths, in the step's order (kernel_profile sums over them).
PHYSICS_SCOPES = ("physics/tree", "physics/contacts", "physics/rows", "physics/velocity", "physics/solve",
                  "physics/integrate")


def _no_eulerdamp(m: mjx.Model) -> mjx.Model:
    return m.tree_replace({"opt.disableflags": m.opt.disableflags | mjx.DisableBit.EULERDAMP})


def _implicit_solve(m: mjx.Model, d: mjx.Data, integrator: str, fixed_iterations: int = 0,
                    newton_kernel: str = "xla") -> mjx.Data:
    """Solve the constraints with the mass matrix of the implicit velocity update, ``M - dt * dF/dv``.

    MuJoCo's constraint solver predicts the step with ``M`` alone and treats damping and velocity-actuator gains
    explicitly; its integrator then applies them implicitly. For this wire both are far stiffer than ``M`` allows
    explicitly (joint damping ``dt b / a = relax_time_s / (armature_factor dt)``, the insertion servo
    ``dt kv / m``), so the solver's prediction overshoots and its contact forces are wrong, which blows up at a
    wall. Solving with ``M - dt dF/dv`` (the matrix the integrator uses) makes the solver's predicted
    step the actual step; the integrator is then a plain semi-implicit Euler advance (``_no_eulerdamp``).

    ``fixed_iterations > 0``: ``endojax.sim.newton.solve`` with that many Newton steps instead of ``mjx.solve``, run
    by ``newton_kernel`` ("xla" or "pallas").
    """
    if integrator == "implicitfast":
        qderiv = mjx.deriv_smooth_vel(m, d)
        mi = d._impl.M - m.opt.timestep * qderiv if qderiv is not None else d._impl.M
    else:  # euler: damping only
        mi = d._impl.M + jnp.diag(m.opt.timestep * m.dof_damping)
    d = d.tree_replace({"_impl.M": mi})
    if fixed_iterations > 0 and d._impl.efc_J.size > 0:  # (it factorises M itself, in its kernel for "pallas")
        return mjx.sensor_acc(m, newton.solve(m, d, fixed_iterations, newton_kernel))
    d = mjx.factor_m(m, d)
    qacc_smooth = jax.scipy.linalg.cho_solve((d._impl.qLD, False), d.qfrc_smooth)
    d = d.replace(qacc_smooth=qacc_smooth)
    if d._impl.efc_J.size == 0:
        return d.replace(qacc=qacc_smooth)
    return mjx.sensor_acc(m, mjx.solve(m, d))


def _tracking_map(config: gw.GuidewireConfig, arc_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Static body ids and local x offsets [mm] of points at ``arc_mm`` from the tip."""
    s = gw.arc_from_tip(config)  # proximal end of segment i at s[i]; tip at s[n] = 0
    n = config.n_segments
    seg = np.clip(np.searchsorted(-s[:n], -np.asarray(arc_mm), side="right") - 1, 0, n - 1)
    # segment i spans arc [s[i+1], s[i]]; the offset from its proximal end is s[i] - arc
    offset = s[seg] - np.asarray(arc_mm)
    return seg + 1, offset  # body id = segment index + 1 (world is body 0)


def make_physics(config: gw.GuidewireConfig = gw.GuidewireConfig(), sdf_fn: Optional[SdfFn] = None,
                 insertion_point=(0.0, 0.0, 0.0), insertion_dir=(1.0, 0.0, 0.0), *, n_tracking: int = 3,
                 tracking_spacing_mm: float = 2.0, kinematics: str = "scan") -> Physics:
    """Build the wire's model and its pure physics functions.

    Args:
      config: the guidewire.
      sdf_fn: default lumen SDF ``(..., 3) mm -> (...) mm`` (negative inside); can be overridden per call.
      insertion_point: (3,) mm; insertion_dir: (3,) unit, into the vessel (see ``guidewire.py`` for the frame).
      n_tracking, tracking_spacing_mm: tracking points at arc 0, spacing, 2 * spacing, ... from the tip.
      kinematics: "scan" (``chain_kinematics``, default) or "mjx" (``mjx.kinematics``, unrolled over the chain;
        exponentially slow on XLA:CPU beyond ~8 segments, see ``chain_kinematics``).
    """
    if kinematics not in ("scan", "mjx"):
        raise ValueError(f'make_physics: kinematics={kinematics!r}; use "scan" or "mjx"')
    config = config.validate()
    default_sdf = sdf_fn
    mj_model, model = load_model(config, insertion_point, insertion_dir)
    n = config.n_segments
    if n_tracking < 1 or (n_tracking - 1) * tracking_spacing_mm > config.length_mm:
        raise ValueError(f"make_physics: n_tracking={n_tracking}, tracking_spacing_mm={tracking_spacing_mm} must "
                         f"place >= 1 point within the wire ({config.length_mm} mm)")

    def jid(name):
        return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)

    insert_q = int(mj_model.jnt_qposadr[jid(gw.INSERT_JOINT)])
    rotate_q = int(mj_model.jnt_qposadr[jid(gw.ROTATE_JOINT)])
    tendon_adr = int(mj_model.sensor_adr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SENSOR,
                                                           gw.TENDON_SENSOR)])
    tip_site = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE)
    seg_sites = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, gw.site_name(i))
                          for i in range(n)] + [tip_site])
    length = float(config.length_mm)
    vmax, wmax = float(config.v_insert_max_mm_s), float(config.omega_max_rad_s)
    hold = config.drive == "hold"
    if hold:  # activation address of each drive's reference, and how far it may lead the wire (the slip bound)
        def aid(name):
            return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

        act_adr = np.array([mj_model.actuator_actadr[aid(gw.INSERT_ACTUATOR + gw.HOLD_SUFFIX)],
                            mj_model.actuator_actadr[aid(gw.ROTATE_ACTUATOR + gw.HOLD_SUFFIX)]])
        act_q = np.array([insert_q, rotate_q])
        slip = config.drive_slip_factor * config.drive_time_constant_s * np.array([vmax, wmax])
        ctrl_order = np.array([aid(n) for n in (gw.INSERT_ACTUATOR, gw.ROTATE_ACTUATOR, gw.INSERT_ACTUATOR + gw.HOLD_SUFFIX,
                                                gw.ROTATE_ACTUATOR + gw.HOLD_SUFFIX)])
        if not np.array_equal(ctrl_order, np.arange(4)):
            raise RuntimeError(f"make_physics: unexpected actuator order {ctrl_order.tolist()}")

    # Bending joints: qpos address, arc position from the tip and the "straight" qpos (undoing the J rest bend).
    # "Straight" keeps 1% of the J bend: a wire exactly on the introducer's axis sits where the lumen SDF has no
    # gradient, so its first contact normals would be arbitrary and the released tip could sink into the wall.
    theta = gw.rest_angles(config) * (1.0 - INTRODUCER_BEND_KEPT)
    arc = gw.arc_from_tip(config)
    straight_q = np.array(mj_model.qpos0, dtype=np.float64)
    in_vessel_mask = []  # (qpos index, arc) for entries that differ between straight and rest
    for i in range(1, n):
        if config.joint == "ball":
            adr = int(mj_model.jnt_qposadr[jid(gw.joint_name(i))])
            straight_q[adr:adr + 4] = (np.cos(-theta[i - 1] / 2), 0.0, 0.0, np.sin(-theta[i - 1] / 2))
            in_vessel_mask += [(adr + k, arc[i]) for k in range(4)]
        else:
            adr = int(mj_model.jnt_qposadr[jid(gw.joint_name(i) + "z")])
            straight_q[adr] = -theta[i - 1]
            in_vessel_mask.append((adr, arc[i]))
    mask_idx = np.array([a for a, _ in in_vessel_mask], dtype=int)
    mask_arc = np.array([s for _, s in in_vessel_mask])

    # Contact slots: which capsule and which part of its axis each slot covers (static), read from one eager
    # collision pass (slots follow the MJCF's pairs; a segment's k identical pairs split its axis in k parts).
    layout = contact_lib.SlotLayout(*(np.zeros(0, dtype=int),) * 5)
    slot_bodies = np.zeros(0, dtype=int)
    force_rows = np.zeros((0, 1), dtype=int)
    fixed_iterations = config.solver_iterations if config.solver == "NewtonFixed" else 0
    if config.wall_contact:
        # (chain_kinematics, not mjx.kinematics: the same positions, and eagerly 1.7 s instead of 5.7 s for a
        # 10-segment wire on the 2-core CPU, paid by every env construction)
        d0 = mjx.collision(model, chain_kinematics(model, mjx.make_data(model), config.joint))
        geom_pairs = np.asarray(d0._impl.contact.geom)
        proxy = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, gw.PROXY_GEOM)
        if not (np.all(geom_pairs[:, 0] == proxy) and
                np.all(mj_model.geom_type[geom_pairs[:, 1]] == mujoco.mjtGeom.mjGEOM_CAPSULE)):
            raise RuntimeError("make_physics: unexpected contact slot layout (geom1 must be the wall proxy, geom2 "
                               f"a capsule), got {geom_pairs.tolist()}")
        slot_geoms = geom_pairs[:, 1]
        cap = {int(mj_model.geom_bodyid[g]) - 1: g for g in range(mj_model.ngeom)
               if mj_model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE}  # segment index -> geom
        seg = np.asarray(mj_model.geom_bodyid[slot_geoms]) - 1
        # is a capsule's `a` end (contact.capsule_axes) its proximal one? (its body's origin is the joint)
        a_end, _, _ = contact_lib.capsule_axes(d0, slot_geoms, model)
        a_proximal = (np.linalg.norm(np.asarray(a_end) - np.asarray(d0.xpos)[seg + 1], axis=1)
                      < 1e-3 * np.asarray(mj_model.geom_size[slot_geoms, 1]) + 1e-6)
        prev = np.array([cap.get(i - 1, -1) for i in seg])
        nxt = np.array([cap.get(i + 1, -1) for i in seg])
        t0, t1, rank = np.zeros(len(seg)), np.ones(len(seg)), np.full(len(seg), -1)
        for g in np.unique(slot_geoms):
            k = np.nonzero(slot_geoms == g)[0]
            if len(k) > 1 and config.contact_slot_split == "maxima":  # the k deepest local maxima of the axis
                rank[k] = np.arange(len(k))
            else:  # k equal parts of the axis
                t0[k], t1[k] = np.arange(len(k)) / len(k), np.arange(1, len(k) + 1) / len(k)
        layout = contact_lib.SlotLayout(slot_geoms, t0, t1, np.where(a_proximal, prev, nxt),
                                        np.where(a_proximal, nxt, prev), rank)
        dim = np.asarray(d0._impl.contact.dim)
        adr = np.asarray(d0._impl.contact.efc_address)
        if not np.all(dim == dim[0]) or dim[0] not in (1, 3):
            raise ValueError(f"GuidewireConfig.condim={config.condim}: the SDF wall contact supports condim 1 or 3")
        # efc rows of each contact; pyramidal: every edge carries normal force
        nrow = 1 if dim[0] == 1 else 2 * (dim[0] - 1)
        force_rows = adr[:, None] + np.arange(nrow)[None, :]
        slot_bodies = np.asarray(mj_model.geom_bodyid[slot_geoms])

    tracking_arc = np.arange(n_tracking) * float(tracking_spacing_mm)
    track_body, track_off = _tracking_map(config, tracking_arc)

    def kin(m, d):
        return chain_kinematics(m, d, config.joint) if kinematics == "scan" else mjx.kinematics(m, d)

    def get_sdf(sdf):
        sdf = default_sdf if sdf is None else sdf
        if sdf is None and config.wall_contact:
            raise ValueError("this guidewire has wall contact (GuidewireConfig.wall_contact=True): pass sdf_fn to "
                             "make_physics or to the call")
        return sdf

    def init(m: mjx.Model, inserted_mm=0.0, rotation_rad=0.0) -> mjx.Data:
        d = mjx.make_data(m)
        s = jnp.clip(jnp.asarray(inserted_mm, dtype=jnp.float32), 0.0, length)
        qpos = jnp.asarray(m.qpos0)
        if mask_idx.size:
            # joints past the insertion point take their rest (J) shape, those still in the introducer are straight
            rest = qpos[mask_idx]
            qpos = qpos.at[mask_idx].set(jnp.where(mask_arc < s, rest, jnp.asarray(straight_q[mask_idx], qpos.dtype)))
        qpos = qpos.at[insert_q].set(s).at[rotate_q].set(jnp.asarray(rotation_rad, qpos.dtype))
        d = d.replace(qpos=qpos)
        if hold:  # the drives hold the initial pose
            d = d.replace(act=d.act.at[act_adr].set(qpos[act_q].astype(d.act.dtype)))
        return d

    def clip_ctrl(d: mjx.Data, ctrl: jax.Array) -> jax.Array:
        ctrl = jnp.asarray(ctrl, dtype=d.qpos.dtype)
        v = jnp.clip(ctrl[0], -vmax, vmax)
        q = d.qpos[insert_q]
        # the robot stops at the ends of the travel instead of pushing into the joint limit
        v = jnp.where(((q <= 0.0) & (v < 0.0)) | ((q >= length) & (v > 0.0)), 0.0, v)
        u = jnp.stack([v, jnp.clip(ctrl[1], -wmax, wmax)])
        return jnp.concatenate([u, u]) if hold else u  # "hold": the position servos integrate the same command

    def step(m: mjx.Model, d: mjx.Data, ctrl: jax.Array, sdf_fn: Optional[SdfFn] = None):
        sdf = get_sdf(sdf_fn)
        d = d.replace(ctrl=clip_ctrl(d, ctrl))
        # The named scopes (PHYSICS_SCOPES) only label the program's kernels, for endojax.kernel_profile.
        with jax.named_scope("physics/tree"):  # fwd_position, unrolled
            d = kin(m, d)
            d = mjx.com_pos(m, d)
            d = mjx.camlight(m, d)
            d = mjx.tendon(m, d)
            d = mjx.crb(m, d)
            d = mjx.tendon_armature(m, d)
        # (mjx.factor_m moves to _implicit_solve, which factors the implicit update's matrix instead)
        with jax.named_scope("physics/contacts"):
            d = mjx.collision(m, d)
            if config.wall_contact:
                d, deep, margin = contact_lib.write_sdf_contacts(m, d, sdf, layout, config.contact_samples,
                                                                 config.contact_refine)
                pen, outside = jnp.max(deep.penetration), jnp.max(deep.sdf) > 0.0
            else:
                pen, outside = jnp.array(-jnp.inf), jnp.array(False)
        with jax.named_scope("physics/rows"):
            d = mjx.make_constraint(m, d)
            if config.wall_contact:
                d = contact_lib.speculative_rows(m, d, margin, force_rows, slot_bodies)
        with jax.named_scope("physics/velocity"):
            d = mjx.transmission(m, d)
            # rest of forward
            d = mjx.sensor_pos(m, d)
            d = mjx.fwd_velocity(m, d)
            d = mjx.sensor_vel(m, d)
            d = mjx.fwd_actuation(m, d)
            # fwd_acceleration without its solve (done in _implicit_solve)
            qfrc_applied = d.qfrc_applied + mjx.xfrc_accumulate(m, d)
            d = d.replace(qfrc_smooth=d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + qfrc_applied)
        # Constraint solve against the implicit integrator's mass matrix (see _implicit_solve), then advance.
        with jax.named_scope("physics/solve"):
            d = _implicit_solve(m, d, config.integrator, fixed_iterations, config.newton_kernel)
        with jax.named_scope("physics/integrate"):
            d = mjx.euler(_no_eulerdamp(m), d)
            if hold:  # beyond its force limit the wire slips in the drive: the reference stays near the wire
                q = d.qpos[act_q]
                d = d.replace(act=d.act.at[act_adr].set(jnp.clip(d.act[act_adr], q - slip, q + slip)))

        if config.wall_contact:
            f = d._impl.efc_force[force_rows].sum(axis=1)
            fsum, fmax = f.sum(), f.max()
        else:
            fsum = fmax = jnp.zeros((), d.qpos.dtype)
        finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        return d, StepStats(fsum, fmax, pen, finite, outside)

    def substeps(m: mjx.Model, d: mjx.Data, ctrl: jax.Array, n: int, sdf_fn: Optional[SdfFn] = None):
        def body(d, _):
            d, st = step(m, d, ctrl, sdf_fn)
            return d, st

        d, st = jax.lax.scan(body, d, None, length=int(n))
        return d, StepStats(jnp.mean(st.wall_force_sum_un), jnp.max(st.wall_force_max_un),
                            jnp.max(st.penetration_max_mm), jnp.all(st.finite), jnp.any(st.outside))

    def readout(m: mjx.Model, d: mjx.Data, sdf_fn: Optional[SdfFn] = None) -> WireState:
        sdf = sdf_fn if sdf_fn is not None else default_sdf
        d = kin(m, d)
        d = mjx.tendon(m, d)
        d = mjx.sensor_pos(m, d)
        x0 = d.xmat[track_body][:, :, 0]
        tracking = d.xpos[track_body] + x0 * jnp.asarray(track_off, d.xpos.dtype)[:, None]
        tip_body = n  # last segment
        if sdf is not None and config.wall_contact:
            pen = jnp.max(contact_lib.slot_points(m, d, sdf, layout, config.contact_samples,
                                                  config.contact_refine).penetration)
        else:
            pen = jnp.array(jnp.nan, d.qpos.dtype)
        return WireState(
            tip_mm=d.site_xpos[tip_site],
            tip_dir=d.xmat[tip_body][:, 0],
            tracking_mm=tracking,
            points_mm=d.site_xpos[seg_sites],
            inserted_mm=d.qpos[insert_q],
            rotation_rad=d.qpos[rotate_q],
            wire_length_mm=d.sensordata[tendon_adr],
            penetration_max_mm=pen,
            finite=jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)),
        )

    return Physics(config, mj_model, model, init, step, substeps, readout, tracking_arc, layout, force_rows,
                   slot_bodies)


def scale_stiffness(model: mjx.Model, scale: jax.Array) -> mjx.Model:
    """Model with bending stiffness scaled by ``scale`` (traceable, for domain randomisation).

    Armature and damping of the bending joints scale with it, which keeps the stability margin and the
    relaxation time (docs/physics.md); the drive's slide and hinge (dofs 0, 1) are untouched.
    """
    s = jnp.asarray(scale, model.jnt_stiffness.dtype)
    jmask = np.arange(model.njnt) >= 2
    dmask = np.arange(model.nv) >= 2
    return model.replace(
        jnt_stiffness=jnp.where(jmask, model.jnt_stiffness * s, model.jnt_stiffness),
        dof_armature=jnp.where(dmask, model.dof_armature * s, model.dof_armature),
        dof_damping=jnp.where(dmask, model.dof_damping * s, model.dof_damping),
    )


def set_friction(model: mjx.Model, mu: jax.Array) -> mjx.Model:
    """Model with the wall's sliding friction coefficient set to ``mu`` (traceable, for domain randomisation).

    ``mu`` is clipped to ``guidewire.MIN_FRICTION`` (the pyramidal cone is ill-conditioned below it).
    """
    mu = jnp.maximum(jnp.asarray(mu, model.pair_friction.dtype), gw.MIN_FRICTION)
    return model.replace(pair_friction=model.pair_friction.at[:, :2].set(mu))


__all__ = ["PHYSICS_SCOPES", "Physics", "StepStats", "WireState", "load_model", "make_physics", "set_insertion", "scale_stiffness",
           "set_friction"]
