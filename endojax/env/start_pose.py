"""The wire's start rotation per anatomy, so that no episode starts with the J-tip through the wall.

At reset the wire is inserted `initial_insertion_mm` past the insertion point with its tip in the
rest (J) shape, rotated by `initial_rotation_range_rad` about its axis. On the default arch that
pose lies inside the lumen; on a generated arch it may not: in 16 of 80 generated arches (13 of train.py's
64-arch bank, 3 of the 16 held-out arches; session 23) the J at rotation 0 reached through the wall
of the descending aorta (up to 3.6 mm) and every episode there failed at its first step, for every
policy. The J's rotation is the robot's own degree of freedom, so the fix is to start it turned:

    start rotation of an anatomy = 0 where the start pose at 0 is inside the lumen (every existing
    start is kept bit for bit), else the candidate nearest 0 (steps of 2 pi / N_CANDIDATES) whose
    pose keeps START_CLEARANCE_MM from the wall, else the one of least penetration.

The pose is the physics' own start (`Physics.init`) put through MuJoCo's C kinematics (no JAX
compile); the lumen is the env's SDF. Only the part past the insertion point is scored: the part
behind it lies in the introducer. An anatomy where even the best rotation leaves the wire deeper
than `max_penetration_mm` past the wall is refused (its episodes would all fail at once).
"""

from __future__ import annotations

import copy

import jax
import mujoco
import numpy as np

from endojax.sim import guidewire as gw
from endojax.sim import physics as physics_lib

N_CANDIDATES = 24  # rotations searched, 15 degrees apart
START_CLEARANCE_MM = 0.25  # wall clearance a turned start must keep [mm]
SAMPLES_PER_SEGMENT = 4  # points along each capsule axis, ends included


def candidate_rotations() -> np.ndarray:
    """(N_CANDIDATES,) rotations [rad] in the order tried: 0, +step, -step, +2 step, ..., pi."""
    step = 2.0 * np.pi / N_CANDIDATES
    k = np.arange(1, N_CANDIDATES // 2 + 1)
    ordered = np.stack([k, -k], axis=1).ravel()[: N_CANDIDATES - 1]
    return np.concatenate([[0.0], ordered * step])


def start_qpos(physics: physics_lib.Physics, inserted_mm: float) -> np.ndarray:
    """(nq,) float64 the physics' start pose (`Physics.init`) with `inserted_mm` [mm] at rotation 0. The same
    for every anatomy (the insertion pose is the model's, not the qpos)."""
    return np.asarray(physics.init(physics.model, inserted_mm, 0.0).qpos, dtype=np.float64)


def start_penetration_mm(physics: physics_lib.Physics, sdf_fn, insertion_point_mm, insertion_dir,
                         qpos: np.ndarray, rotations_rad) -> np.ndarray:
    """(R,) deepest capsule surface past the wall [mm] (negative: the least clearance) of the start pose
    `qpos` (:func:`start_qpos`) turned to each of `rotations_rad` (R,), over the wire past the insertion point.

    sdf_fn: (..., 3) mm -> (...) mm, negative inside (the env's lumen, introducer included).
    """
    config = physics.config
    mj = copy.deepcopy(physics.mj_model)
    placed = physics_lib.set_insertion(physics.model, config, insertion_point_mm, insertion_dir)
    mj.body_pos[1] = np.asarray(placed.body_pos[1])
    mj.body_quat[1] = np.asarray(placed.body_quat[1])
    data = mujoco.MjData(mj)
    rotate_q = int(mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, gw.ROTATE_JOINT)])
    sites = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, gw.site_name(i)) for i in range(config.n_segments)]
    sites.append(mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, gw.TIP_SITE))
    t = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT)[None, :, None]
    samples = []
    for r in np.asarray(rotations_rad, dtype=np.float64):
        data.qpos[:] = qpos
        data.qpos[rotate_q] = r
        mujoco.mj_kinematics(mj, data)
        pts = np.array(data.site_xpos[sites])  # (n + 1, 3) polyline, proximal end to tip
        samples.append(pts[:-1, None] + t * (pts[1:] - pts[:-1])[:, None])  # (n, S, 3)
    samples = np.stack(samples)  # (R, n, S, 3)
    d = np.asarray(insertion_dir, dtype=np.float64)
    past = ((samples - np.asarray(insertion_point_mm)) @ (d / np.linalg.norm(d))) > 0.0  # (R, n, S)
    sdf = np.asarray(jax.vmap(sdf_fn)(samples.reshape(-1, 3).astype(np.float32))).reshape(past.shape)
    surface = sdf + (gw.segment_diameters(config) / 2.0)[None, :, None]
    return np.max(np.where(past, surface, -np.inf), axis=(1, 2))


def start_rotations(env) -> np.ndarray:
    """(n_anatomies,) float32 rotation [rad] each anatomy's resets add to `initial_rotation_range_rad`
    (see the module docstring); raises ValueError for an anatomy no rotation can start in."""
    cfg = env.config
    lo, hi = cfg.initial_rotation_range_rad
    spread = np.unique([lo, hi])  # the range's ends: a start must fit across the whole range
    inserted = np.unique([cfg.initial_insertion_mm, cfg.initial_insertion_mm + cfg.initial_insertion_extra_mm])
    poses = [start_qpos(env.physics, float(s)) for s in inserted]  # once: the same for every anatomy
    out = np.zeros(env.n_anatomies, np.float32)
    for a in range(env.n_anatomies):
        tree = env.anatomy(a)
        sdf_fn = env.sdf_fn(tree)

        def worst(offsets):  # (K,) -> (K,) deepest penetration over the range's ends and insertions
            rot = (np.asarray(offsets)[:, None] + spread[None, :]).ravel()
            pen = np.stack([start_penetration_mm(env.physics, sdf_fn, tree.insertion_point_mm, tree.insertion_dir,
                                                 q, rot) for q in poses])
            return pen.max(axis=0).reshape(len(offsets), len(spread)).max(axis=1)

        if worst([0.0])[0] <= 0.0:
            continue
        cand = candidate_rotations()
        pen = worst(cand)
        ok = np.nonzero(pen <= -START_CLEARANCE_MM)[0]
        best = int(ok[0]) if ok.size else int(np.argmin(pen))
        if pen[best] > cfg.max_penetration_mm:
            raise ValueError(
                f"anatomy {a}: the wire's start pose ({cfg.initial_insertion_mm:g} mm inserted) reaches "
                f"{pen[best]:.2f} mm past the vessel wall at every rotation (limit max_penetration_mm="
                f"{cfg.max_penetration_mm:g}), so every episode would fail at once: use a smaller "
                f"initial_insertion_mm, a thinner or straighter wire tip, or a wider vessel near the insertion point")
        out[a] = cand[best]
    return out
