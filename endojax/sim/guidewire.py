"""The guidewire as a MuJoCo model: a capsule chain generated from a frozen config.

Units (package-wide): mm, s, g; force uN (= g mm/s^2), torque uN mm, Young's modulus Pa (= uN/mm^2).

Layout of the generated MJCF (see ``docs/physics.md``):

* The wire is a chain of ``n_body`` coarse body segments (diameter 0.89 mm) followed by ``n_tip`` fine tip
  segments (diameter 0.7 mm). Body 0 is the proximal end, body ``n - 1`` ends at the tip. Each body's local +x
  axis runs along its segment, from its origin (the joint) to its distal end.
* Body 0 carries the robot's two proximal degrees of freedom: a slide joint ``insert`` along the introducer axis
  (range ``[0, length_mm]``: the inserted length) and a hinge ``rotate`` about the same axis. Velocity actuators
  ``v_insert`` (mm/s) and ``omega`` (rad/s) drive them.
* Insertion convention: ``insertion_point`` (3,) mm and unit ``insertion_dir`` (3,) (pointing into the vessel)
  come from the anatomy. At inserted length ``s`` (the ``insert`` joint's qpos), the wire's proximal end sits at
  ``insertion_point - (length_mm - s) * insertion_dir``; a straight wire's tip would be at
  ``insertion_point + s * insertion_dir``. The not-yet-inserted wire lies along ``-insertion_dir`` behind the
  insertion point, so the anatomy's SDF must contain a straight introducer lumen there, at least
  ``length_mm`` long (``endojax.sim.contact.introducer_sdf`` builds one).
* Bending: every body after the first has a ball joint (or a pair of hinges about local y and z) with stiffness
  from Euler-Bernoulli theory, ``k = E I / l`` for equal segments (``I = pi d^4 / 64``); between unequal
  segments the two half segments act in series (``1/k = l_a/(2 E I_a) + l_b/(2 E I_b)``).
* The J-tip is the rest configuration: the tip bodies are rotated about their local z axis in the MJCF, so
  ``qpos0`` (identity quaternions / zero hinge angles) is the curved, unloaded tip and the joint springs pull
  towards it.
* A spatial tendon ``wire_length`` threads sites at every joint and at the tip; its length is sensed
  (``tendonpos`` sensor) and equals the wire's arc length while the chain is inextensible.
* Wall contact: explicit ``<pair>``s of the capsules against a static proxy sphere ``wall_proxy``: two per body
  segment, one per tip segment, none for segment 0 (``body_contact_slots`` / ``tip_contact_slots``). The pairs
  size MJX's contact arrays and carry friction / solref / solimp / margin / condim; ``endojax.sim.contact``
  overwrites their distance, position and frame from the vessel SDF. All geoms have ``contype = conaffinity = 0``
  so MuJoCo generates no other contacts (in particular no self-contacts along the chain).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

# MJCF names shared with endojax.sim.physics (the readouts look these up by name).
INSERT_JOINT = "insert"
ROTATE_JOINT = "rotate"
INSERT_ACTUATOR = "v_insert"
ROTATE_ACTUATOR = "omega"
TENDON = "wire_length"
TENDON_SENSOR = "wire_length"
PROXY_GEOM = "wall_proxy"
MIN_FRICTION = 0.05  # lowest sliding friction for condim 3 (see GuidewireConfig.condim)
TIP_SITE = "tip"
HOLD_SUFFIX = "_hold"  # the "hold" drive's position servos: v_insert_hold, omega_hold


def body_name(i: int) -> str:
    return f"seg{i}"


def geom_name(i: int) -> str:
    return f"cap{i}"


def joint_name(i: int) -> str:
    return f"bend{i}"


def site_name(i: int) -> str:
    return f"s{i}"


@dataclasses.dataclass(frozen=True)
class GuidewireConfig:
    """A J-tip guidewire (defaults: a 0.035-inch nitinol J-tip wire) and its numerical settings.

    Geometry
      length_mm: total wire length, body plus tip [mm]. Also the insertion range: ``insert`` in [0, length_mm].
      n_body: number of body (proximal) segments.
      n_tip: number of tip (distal) segments; the tip is discretised finer than the body.
      tip_length_mm: length of the thin distal section [mm]; default = the J-arc length, 12.1 mm * 0.4 pi.
      body_growth: ratio of consecutive body segment lengths, proximal over distal (1 = uniform). Values > 1
        put short segments next to the tip, where the wire bends in the vessel, and long ones at the proximal
        end, which mostly lies straight in the introducer.
      body_diameter_mm / tip_diameter_mm: outer diameters [mm] (0.89 mm = 0.035 inch body, 0.7 mm tip).
      j_tip: whether the tip has the J rest shape (False: a straight wire, e.g. for the cantilever test).
      j_radius_mm: J-tip rest curvature radius [mm]; j_angle_rad: total J-tip bend [rad] (over the distal
        ``j_radius_mm * j_angle_rad`` of the wire).
    Material
      youngs_modulus_pa: Young's modulus [Pa = uN/mm^2]. 7.5e10 Pa: the austenite modulus of superelastic nitinol,
        quoted at about 75-83 GPa in manufacturers' data (e.g. Johnson Matthey's nitinol technical properties) and
        in Duerig, Pelton & Stoeckel, "An overview of nitinol medical applications", Mater. Sci. Eng. A 273-275
        (1999) 149-160. A real wire's core tapers under a polymer jacket, so treat this as an upper bound and
        scale it down (or randomise it) to match a particular product.
      body_stiffness_scale / tip_stiffness_scale: multipliers on E I of the body / tip segments (1 = a solid
        nitinol rod of the outer diameter, as specified). Real wires are a tapered nitinol core under a polymer
        jacket and coil: 0.035-inch wires are typically one to two orders of magnitude less stiff in bending than a
        solid rod (E I = 2.3e9 uN mm^2 = 2.3e-3 N m^2 here) and their tips more so, so these are the knobs to match
        a product (or to randomise).
      density_g_mm3: mass density [g/mm^3]; nitinol 6.45e-3.
    Numerics (see docs/physics.md for why these values are stable and quasi-static)
      timestep_s: physics timestep [s].
      integrator: "implicitfast" (velocity actuators and damping implicit) or "euler" (damping implicit).
      armature_factor: joint armature a_j = armature_factor * k_j * timestep^2 [g mm^2]; bounds the joint's
        natural frequency to sqrt(k_j / a_j) = 1 / (timestep * sqrt(armature_factor)).
      relax_time_s: joint damping b_j = k_j * relax_time_s [uN mm s/rad]: every bending joint relaxes towards
        equilibrium with this time constant [s], whatever its stiffness (quasi-static: << one control step).
      insert_armature_g: armature of the insertion slide [g]; rotate_armature_g_mm2: of the rotation hinge [g mm^2].
      drive: how the robot's two drives act on the wire's proximal end.
        "hold" (default): like a robot's roller drive, each holds the position its commanded velocity has
        integrated to: a velocity servo kv (v_cmd - qdot), kv = force_max / v_max, plus a position servo
        kp (reference - q), kp = kv / drive_time_constant_s, on the integrated command (a MuJoCo integrator
        actuator whose activation is the reference), their sum limited to the force / torque limit at the
        joint. A freely moving wire tracks the command without lag; beyond the limit the wire slips in the
        drive (the reference is kept within ``drive_slip_factor * force_max / kp`` of the wire, so it does not
        wind up). A wire held at zero command stays where it is, and its rotation at the commanded angle while
        the J-tip presses on a wall.
        "velocity": the velocity servo alone. At zero command it is only a damper: a loaded wire drifts at
        F / kv, and the J-tip's wall torque turned the wire's proximal end by radians within seconds, whatever
        rotation had been commanded (docs/physics.md), so the commanded rotation is lost.
        In both, a freely moving wire tracks any command within the limits without saturating, and a blocked
        wire is pushed with at most the force limit.
      drive_time_constant_s: kv / kp of the "hold" drive [s]; stable (implicit kv, explicit kp) for
        timestep_s < 2 * drive_time_constant_s.
      drive_slip_factor: the "hold" drive's reference stays within this many saturation errors (force_max / kp)
        of the wire (> 1).
      insert_force_max_un: force limit of the insertion drive [uN] (2e6 uN = 2 N);
      rotate_torque_max_un_mm: torque limit of the rotation drive [uN mm] (1e6 uN mm = 1 mN m).
      solver: MuJoCo's constraint solver, "Newton" (default: a Cholesky of the nv x nv Hessian per iteration) or
        "CG" (conjugate gradients preconditioned by the factorised mass matrix: no factorisation per iteration);
        or "NewtonFixed": ``endojax.sim.newton``, exactly solver_iterations Newton steps with exact line searches
        and no early stop (no while loops in the batched step; the MJCF says "Newton", ls_iterations and
        solver_tolerance are unused). On an H200 at 32768 envs 6 steps ran 1.17x MJX's 8 / 8 at its failure rate;
        slower on the CPU (docs/physics.md).
      newton_kernel: how "NewtonFixed" runs its solve: "xla" (jax.numpy, the default) or "pallas" (one Pallas
        kernel per environment that keeps its matrices on chip, ``endojax.sim.newton_pallas``; for GPUs: elsewhere
        Pallas interprets it, which is slow). On an H200 at 32768 envs 8 steps in the kernel ran 57.8k env steps/s
        at 9 failures per 10^6, 6 steps 69.7k at 17 (MJX's 8 / 8: ~42k at 12 on other H200s; docs/physics.md).
      solver_iterations / ls_iterations: constraint solver iterations and line-search iterations (upper bounds:
        the solver stops early once every environment of a batch has converged to solver_tolerance).
      solver_tolerance: MuJoCo's relative cost-improvement tolerance for that early stop (dimensionless).
    Actuator limits
      v_insert_max_mm_s: |insertion velocity| limit [mm/s]; omega_max_rad_s: |rotation rate| limit [rad/s].
    Wall contact (MuJoCo soft contact, written into each capsule's <pair>)
      friction: sliding friction coefficient mu (dimensionless).
      solref: (time constant [s], damping ratio); MuJoCo clamps the time constant to >= 2 * timestep unless
        refsafe is False.
      refsafe: MuJoCo's "refsafe" safety clamp of every soft constraint's time constant to >= 2 * timestep
        (True, MuJoCo's default). False writes <flag refsafe="disable"/>, so that a larger timestep keeps the
        wall as stiff as solref says (the clamp makes the contact stiffness fall as 1 / (2 timestep)^2). Measured
        unstable where the clamp would act: 10 ms steps with a 10 ms time constant (docs/physics.md, roofline).
      solimp: (dmin, dmax, width [mm], midpoint, power) impedance.
      margin_mm: contact margin [mm]: the constraint engages when the gap is below this.
      condim: contact dimensionality: 1 (frictionless) or 3 (sliding friction, pyramidal cone). The pyramid's
        edge rows are weighted by mu^2, which makes the float32 solve ill-conditioned at low friction (mu = 0.02
        let the wire sink 1.4 mm into a wall), so condim 3 needs friction >= MIN_FRICTION; use condim 1 for a
        frictionless wall. (An elliptic cone was tried: with the always-active rows of
        ``contact.speculative_rows`` its friction acts across gaps, and walls leaked 10x more.)
      contact_samples: points sampled along each capsule's axis to find its deepest point against the SDF.
      contact_refine: golden-section iterations refining that point (0: a parabola through the best samples,
        which misses the kink of the SDF at a lip, such as the introducer's mouth; ``contact.deepest_points``).
      body_contact_slots / tip_contact_slots: contact slots per body / tip segment (``contact_slot_split``
        says where each sits). A rigid body segment levered over a rim (the introducer's mouth) touches the wall
        at the rim and, on the opposite side, at an end; one slot holds only the deeper of the two (docs/physics.md,
        "Stability"). Segment 0 has none: the drive keeps it on the introducer axis.
      contact_slot_split: how a segment's several slots share its axis. "maxima" (default): the k slots hold the
        k deepest local maxima of the SDF along the whole axis, one each, from (contact_samples - 1) k + 1 samples
        plus the slots' points of the last step (kept in mjData.userdata; ``contact.local_maxima_parameters``).
        "parts": each slot holds the deepest point of an equal part of the axis (the earlier design); with two
        parts, a lever whose rim and end contacts both fell in one half lost one of them from step to step and
        sank up to 1.1 mm into the wall at the introducer's mouth (docs/physics.md).
      wall_contact: False builds the wire without contact pairs (free space; benchmarks without contact).
    gravity_mm_s2: gravity [mm/s^2]; zero by default: in blood the wire's net weight (~1e4 uN for 250 mm) is
      small against its bending and wall forces (~1e5-1e6 uN), and the anatomy frame's "down" is not fixed.
    """

    length_mm: float = 250.0
    n_body: int = 12
    n_tip: int = 8
    tip_length_mm: float = 12.1 * 0.4 * math.pi
    body_growth: float = 1.2
    body_diameter_mm: float = 0.89
    tip_diameter_mm: float = 0.7
    j_tip: bool = True
    j_radius_mm: float = 12.1
    j_angle_rad: float = 0.4 * math.pi
    youngs_modulus_pa: float = 7.5e10
    body_stiffness_scale: float = 1.0
    tip_stiffness_scale: float = 1.0
    density_g_mm3: float = 6.45e-3
    joint: str = "ball"
    timestep_s: float = 1.0 / 360.0
    integrator: str = "implicitfast"
    armature_factor: float = 0.5
    relax_time_s: float = 0.03
    insert_armature_g: float = 10.0
    rotate_armature_g_mm2: float = 100.0
    insert_force_max_un: float = 2e6
    rotate_torque_max_un_mm: float = 1e6
    drive: str = "hold"
    drive_time_constant_s: float = 0.05
    drive_slip_factor: float = 1.5
    solver: str = "Newton"
    newton_kernel: str = "xla"
    solver_iterations: int = 8
    ls_iterations: int = 8
    solver_tolerance: float = 1e-8
    v_insert_max_mm_s: float = 35.0
    omega_max_rad_s: float = 3.14
    friction: float = 0.1
    solref: tuple[float, float] = (0.004, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.99, 0.999, 0.01, 0.5, 2.0)
    refsafe: bool = True
    margin_mm: float = 0.02
    condim: int = 3
    contact_samples: int = 5
    contact_refine: int = 10
    body_contact_slots: int = 2
    tip_contact_slots: int = 1
    contact_slot_split: str = "maxima"
    wall_contact: bool = True
    gravity_mm_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def n_segments(self) -> int:
        return self.n_body + self.n_tip

    def validate(self) -> "GuidewireConfig":
        """Raises ValueError naming the bad field; returns self."""
        def bad(field, value, fix):
            raise ValueError(f"GuidewireConfig.{field}={value!r}: {fix}")

        if self.n_body < 1:
            bad("n_body", self.n_body, "need at least one body segment")
        if self.n_tip < 0:
            bad("n_tip", self.n_tip, "must be >= 0")
        if self.n_segments < 2:
            bad("n_body+n_tip", self.n_segments, "need at least 2 segments (one bending joint)")
        if not self.length_mm > 0:
            bad("length_mm", self.length_mm, "must be > 0")
        if self.n_tip > 0 and not 0 < self.tip_length_mm < self.length_mm:
            bad("tip_length_mm", self.tip_length_mm, f"must lie in (0, length_mm={self.length_mm})")
        if not self.body_growth > 0:
            bad("body_growth", self.body_growth, "must be > 0 (1 = uniform body segments)")
        for f in ("body_diameter_mm", "tip_diameter_mm", "youngs_modulus_pa", "density_g_mm3", "timestep_s",
                  "j_radius_mm", "insert_force_max_un",
                  "rotate_torque_max_un_mm", "v_insert_max_mm_s", "omega_max_rad_s", "body_stiffness_scale",
                  "tip_stiffness_scale"):
            if not getattr(self, f) > 0:
                bad(f, getattr(self, f), "must be > 0")
        if self.drive not in ("hold", "velocity"):
            bad("drive", self.drive, 'use "hold" (position-holding roller drive) or "velocity" (velocity servo)')
        if self.drive == "hold" and not self.timestep_s < 2.0 * self.drive_time_constant_s:
            bad("drive_time_constant_s", self.drive_time_constant_s, "the hold drive needs timestep_s < 2 * "
                "drive_time_constant_s to be stable")
        if self.drive == "hold" and not self.drive_slip_factor > 1.0:
            bad("drive_slip_factor", self.drive_slip_factor, "must be > 1 (see the docstring)")
        if self.joint not in ("ball", "hinge"):
            bad("joint", self.joint, 'use "ball" or "hinge" (a pair of hinges about local y and z)')
        if self.integrator not in ("implicitfast", "euler"):
            bad("integrator", self.integrator, 'use "implicitfast" or "euler"')
        if not self.armature_factor >= 0 or not self.relax_time_s >= 0:
            bad("armature_factor/relax_time_s", (self.armature_factor, self.relax_time_s), "must be >= 0")
        if 4 * self.armature_factor + 2 * self.relax_time_s / self.timestep_s <= 1:
            bad("armature_factor/relax_time_s", (self.armature_factor, self.relax_time_s),
                "explicit joint springs are unstable unless 4*armature_factor + 2*relax_time_s/timestep_s > 1 "
                "(docs/physics.md)")
        if self.condim not in (1, 3):
            bad("condim", self.condim, "the SDF wall contact supports 1 (frictionless) or 3 (sliding friction)")
        if self.contact_samples < 2:
            bad("contact_samples", self.contact_samples, "need >= 2 points per capsule (its two ends)")
        if self.body_contact_slots < 1 or self.tip_contact_slots < 1:
            bad("body_contact_slots/tip_contact_slots", (self.body_contact_slots, self.tip_contact_slots),
                "need >= 1 slot per segment")
        if self.contact_slot_split not in ("maxima", "parts"):
            bad("contact_slot_split", self.contact_slot_split, 'use "maxima" (the deepest local maxima of the axis) '
                'or "parts" (the deepest point of each equal part)')
        if self.contact_refine < 0:
            bad("contact_refine", self.contact_refine, "must be >= 0 (0: parabolic refinement)")
        if self.condim == 3 and not self.friction >= MIN_FRICTION:
            bad("friction", self.friction, f"condim 3 needs friction >= {MIN_FRICTION} (see the condim docstring); "
                "use condim=1 for a frictionless wall")
        if self.solver not in ("Newton", "CG", "NewtonFixed"):
            bad("solver", self.solver, 'use "Newton", "CG" or "NewtonFixed"')
        if self.newton_kernel not in ("xla", "pallas"):
            bad("newton_kernel", self.newton_kernel, 'use "xla" or "pallas"')
        if not self.solver_tolerance >= 0:
            bad("solver_tolerance", self.solver_tolerance, "must be >= 0")
        if self.solver_iterations < 1 or self.ls_iterations < 1:
            bad("solver_iterations/ls_iterations", (self.solver_iterations, self.ls_iterations), "must be >= 1")
        if self.j_tip and self.n_tip > 0 and self.j_radius_mm * self.j_angle_rad > self.length_mm:
            bad("j_radius_mm*j_angle_rad", self.j_radius_mm * self.j_angle_rad, "J arc longer than the wire")
        return self


# ----------------------------------------------------------------------------------------------------------
# Discretisation (numpy; all static per config)


def segment_lengths(config: GuidewireConfig) -> np.ndarray:
    """(n,) segment lengths [mm], proximal (index 0) to distal."""
    c = config.validate()
    body_len = c.length_mm - (c.tip_length_mm if c.n_tip else 0.0)
    # distal-to-proximal geometric growth, then reversed to base-first order
    w = c.body_growth ** np.arange(c.n_body)
    body = body_len * w / w.sum()
    tip = np.full(c.n_tip, c.tip_length_mm / max(c.n_tip, 1))
    return np.concatenate([body[::-1], tip]) if c.n_tip else body[::-1].copy()


def segment_diameters(config: GuidewireConfig) -> np.ndarray:
    """(n,) outer diameter [mm] of each segment."""
    return np.concatenate([np.full(config.n_body, config.body_diameter_mm),
                           np.full(config.n_tip, config.tip_diameter_mm)])


def second_moment(d_mm: np.ndarray) -> np.ndarray:
    """Area moment of inertia I = pi d^4 / 64 [mm^4] of a solid round wire."""
    return np.pi * np.asarray(d_mm) ** 4 / 64.0


def joint_stiffness(config: GuidewireConfig) -> np.ndarray:
    """(n-1,) bending stiffness [uN mm / rad] of joint j (between segments j-1 and j), j = 1..n-1.

    Euler-Bernoulli: a joint lumps the flexibility of the half segments on either side (in series), which is
    ``E I / l`` for equal segments and second-order accurate for a cantilever (docs/physics.md).
    """
    l = segment_lengths(config)
    scale = np.concatenate([np.full(config.n_body, config.body_stiffness_scale),
                            np.full(config.n_tip, config.tip_stiffness_scale)])
    ei = config.youngs_modulus_pa * scale * second_moment(segment_diameters(config))
    compliance = 0.5 * l[:-1] / ei[:-1] + 0.5 * l[1:] / ei[1:]
    return 1.0 / compliance


def arc_from_tip(config: GuidewireConfig) -> np.ndarray:
    """(n+1,) arc distance [mm] from the tip of each segment's proximal end (index i), and of the tip (index n)."""
    l = segment_lengths(config)
    return np.concatenate([np.cumsum(l[::-1])[::-1], [0.0]])


def rest_angles(config: GuidewireConfig) -> np.ndarray:
    """(n-1,) J-tip rest bend [rad] of joint j = 1..n-1, about the body's local z axis.

    Each segment inside the J arc (the distal ``j_radius_mm * j_angle_rad``) turns by curvature times its length
    inside the arc; the turn sits at the segment's proximal joint, so the joints of equal segments lie on a circle
    and the total bend is exactly ``j_angle_rad``.
    """
    n = config.n_segments
    if not config.j_tip or config.n_tip == 0:
        return np.zeros(n - 1)
    s = arc_from_tip(config)
    arc = config.j_radius_mm * config.j_angle_rad
    a, b = s[1:], s[:-1]  # distal / proximal arc coordinate of each segment
    inside = np.clip(np.minimum(b, arc) - a, 0.0, None)
    turn = inside / config.j_radius_mm  # (n,) per segment
    turn[0] = 0.0  # segment 0 has no proximal bending joint (it is clamped to the drive)
    if inside[0] > 0:
        raise ValueError("GuidewireConfig: the J arc reaches the first (clamped) segment; shorten j_radius_mm * "
                         "j_angle_rad or add segments")
    return turn[1:]


def joint_armature(config: GuidewireConfig) -> np.ndarray:
    """(n-1,) armature [g mm^2] of each bending joint: a_j = armature_factor * k_j * dt^2."""
    return config.armature_factor * joint_stiffness(config) * config.timestep_s ** 2


def joint_damping(config: GuidewireConfig) -> np.ndarray:
    """(n-1,) damping [uN mm s / rad] of each bending joint: b_j = k_j * relax_time_s."""
    return joint_stiffness(config) * config.relax_time_s


# ----------------------------------------------------------------------------------------------------------
# MJCF


def insertion_quat(insertion_dir: Sequence[float]) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) rotating +x onto ``insertion_dir``."""
    d = np.asarray(insertion_dir, dtype=float)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        raise ValueError(f"insertion_dir={insertion_dir!r}: need a finite non-zero 3-vector")
    d = d / np.linalg.norm(d)
    x = np.array([1.0, 0.0, 0.0])
    c = float(np.dot(x, d))
    if c < -1 + 1e-9:  # opposite: rotate pi about z
        return np.array([0.0, 0.0, 0.0, 1.0])
    axis = np.cross(x, d)
    q = np.array([1.0 + c, *axis])
    return q / np.linalg.norm(q)


def base_position(config: GuidewireConfig, insertion_point, insertion_dir) -> np.ndarray:
    """(3,) world position [mm] of the ``insert`` joint frame: the wire's proximal end at zero insertion."""
    p = np.asarray(insertion_point, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"insertion_point={insertion_point!r}: need a finite 3-vector in mm")
    d = np.asarray(insertion_dir, dtype=float)
    d = d / np.linalg.norm(d)
    return p - config.length_mm * d


def _perpendicular(v) -> np.ndarray:
    v = np.asarray(v, dtype=float) / np.linalg.norm(v)
    a = np.array([0.0, 0.0, 1.0]) if abs(v[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    p = np.cross(v, a)
    return p / np.linalg.norm(p)


def _f(x) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.atleast_1d(x))


def build_mjcf(config: GuidewireConfig, insertion_point: Sequence[float] = (0.0, 0.0, 0.0),
               insertion_dir: Sequence[float] = (1.0, 0.0, 0.0)) -> str:
    """MJCF string of the guidewire (loadable by ``mujoco.MjModel.from_xml_string`` and ``mjx.put_model``).

    Args:
      config: the wire.
      insertion_point: (3,) mm, where the wire enters the vessel (from the anatomy).
      insertion_dir: (3,) direction into the vessel along the introducer axis (normalised here).
    """
    c = config.validate()
    n = c.n_segments
    l = segment_lengths(c)
    r = 0.5 * segment_diameters(c)
    k = joint_stiffness(c)
    arm = joint_armature(c)
    damp = joint_damping(c)
    theta = rest_angles(c)
    pos0 = base_position(c, insertion_point, insertion_dir)
    quat0 = insertion_quat(insertion_dir)

    out = []
    w = out.append
    w(f'<mujoco model="guidewire_{n}seg_{c.joint}">')
    w('  <compiler angle="radian" autolimits="true"/>')
    solver = "Newton" if c.solver == "NewtonFixed" else c.solver  # (NewtonFixed is endojax's, not MuJoCo's)
    w(f'  <option timestep="{c.timestep_s:.9g}" integrator="{c.integrator}" jacobian="dense" cone="pyramidal" '
      f'solver="{solver}" iterations="{c.solver_iterations}" ls_iterations="{c.ls_iterations}" '
      f'tolerance="{c.solver_tolerance:.9g}" '
      f'gravity="{_f(c.gravity_mm_s2)}">')
    if not c.refsafe:
        w('    <flag refsafe="disable"/>')
    w('  </option>')
    # userdata: each contact slot's point along its capsule from the last step (endojax.sim.contact)
    n_slots = ((c.n_body - 1) * c.body_contact_slots + c.n_tip * c.tip_contact_slots) if c.wall_contact else 0
    w(f'  <size memory="1M" nuserdata="{n_slots}"/>')
    w('  <visual><global offwidth="800" offheight="600"/><map znear="0.001"/></visual>')
    w('  <default>')
    w(f'    <geom contype="0" conaffinity="0" density="{c.density_g_mm3:.9g}" rgba="0.75 0.75 0.8 1"/>')
    w('    <site size="0.05" rgba="1 0.3 0.3 1"/>')
    w('  </default>')
    w('  <worldbody>')
    # Static proxy for the wall: it only exists to give every capsule a contact slot (see module docstring).
    # It sits 100 mm beside the drive, out of the wire's reach, so plain MuJoCo (viewer, tests) never touches it.
    side = _perpendicular(insertion_dir)
    w(f'    <geom name="{PROXY_GEOM}" type="sphere" size="0.1" pos="{_f(pos0 + 100.0 * side)}" rgba="0 0 0 0"/>')
    indent = "    "
    for i in range(n):
        if i == 0:
            w(f'{indent}<body name="{body_name(0)}" pos="{_f(pos0)}" quat="{_f(quat0)}">')
            # "hold" drive: velocity and position servo act on the same joint, limited together at the joint
            lim_i = (f' actuatorfrclimited="true" actuatorfrcrange="{-c.insert_force_max_un:.9g} '
                     f'{c.insert_force_max_un:.9g}"' if c.drive == "hold" else "")
            lim_r = (f' actuatorfrclimited="true" actuatorfrcrange="{-c.rotate_torque_max_un_mm:.9g} '
                     f'{c.rotate_torque_max_un_mm:.9g}"' if c.drive == "hold" else "")
            w(f'{indent}  <joint name="{INSERT_JOINT}" type="slide" axis="1 0 0" range="0 {c.length_mm:.9g}" '
              f'armature="{c.insert_armature_g:.9g}" solreflimit="{2 * c.timestep_s:.9g} 1"{lim_i}/>')
            w(f'{indent}  <joint name="{ROTATE_JOINT}" type="hinge" axis="1 0 0" '
              f'armature="{c.rotate_armature_g_mm2:.9g}"{lim_r}/>')
        else:
            t = theta[i - 1]
            q = (math.cos(t / 2), 0.0, 0.0, math.sin(t / 2))  # rest bend about local z
            w(f'{indent}<body name="{body_name(i)}" pos="{l[i - 1]:.9g} 0 0" quat="{_f(q)}">')
            attrs = f'stiffness="{k[i - 1]:.9g}" armature="{arm[i - 1]:.9g}" damping="{damp[i - 1]:.9g}"'
            if c.joint == "ball":
                w(f'{indent}  <joint name="{joint_name(i)}" type="ball" {attrs}/>')
            else:
                w(f'{indent}  <joint name="{joint_name(i)}y" type="hinge" axis="0 1 0" {attrs}/>')
                w(f'{indent}  <joint name="{joint_name(i)}z" type="hinge" axis="0 0 1" {attrs}/>')
        w(f'{indent}  <geom name="{geom_name(i)}" type="capsule" fromto="0 0 0 {l[i]:.9g} 0 0" size="{r[i]:.9g}"/>')
        w(f'{indent}  <site name="{site_name(i)}" pos="0 0 0"/>')
        if i == n - 1:
            w(f'{indent}  <site name="{TIP_SITE}" pos="{l[i]:.9g} 0 0"/>')
        indent += "  "
    for i in range(n - 1, -1, -1):
        indent = indent[:-2]
        w(f'{indent}</body>')
    w('  </worldbody>')
    if c.wall_contact:
        # Segment 0 gets no slot: the drive's slide and hinge keep it on the introducer axis, so it cannot reach
        # the wall (nor can joint 1, its distal end). Segment i's k slots are k identical pairs, in order.
        w('  <contact>')
        for i in range(1, n):
            for _ in range(c.body_contact_slots if i < c.n_body else c.tip_contact_slots):
                w(f'    <pair geom1="{PROXY_GEOM}" geom2="{geom_name(i)}" condim="{c.condim}" '
                  f'friction="{c.friction:.9g} {c.friction:.9g} 0.005 0.0001 0.0001" solref="{_f(c.solref)}" '
                  f'solimp="{_f(c.solimp)}" margin="{c.margin_mm:.9g}"/>')
        w('  </contact>')
    w('  <tendon>')
    w(f'    <spatial name="{TENDON}" width="0.02">')
    for i in range(n):
        w(f'      <site site="{site_name(i)}"/>')
    w(f'      <site site="{TIP_SITE}"/>')
    w('    </spatial>')
    w('  </tendon>')
    w('  <actuator>')
    drives = ((INSERT_ACTUATOR, INSERT_JOINT, c.insert_force_max_un, c.v_insert_max_mm_s, f"0 {c.length_mm:.9g}"),
              (ROTATE_ACTUATOR, ROTATE_JOINT, c.rotate_torque_max_un_mm, c.omega_max_rad_s, None))
    for name, joint, fmax, vmax, _ in drives:  # velocity servos kv (v_cmd - qdot): ctrl 0 and 1
        limits = "" if c.drive == "hold" else f' forcerange="{-fmax:.9g} {fmax:.9g}"'  # "hold": the joint's limit
        w(f'    <velocity name="{name}" joint="{joint}" kv="{fmax / vmax:.9g}" ctrlrange="{-vmax:.9g} {vmax:.9g}"'
          f'{limits}/>')
    if c.drive == "hold":  # position servos on the integrated command: ctrl 2 and 3 (= ctrl 0 and 1), act 0 and 1
        for name, joint, fmax, vmax, actrange in drives:
            kp = fmax / vmax / c.drive_time_constant_s
            act = f'actlimited="true" actrange="{actrange}"' if actrange else 'actlimited="false"'
            w(f'    <general name="{name}{HOLD_SUFFIX}" joint="{joint}" dyntype="integrator" gaintype="fixed" '
              f'gainprm="{kp:.9g}" biastype="affine" biasprm="0 {-kp:.9g} 0" {act} '
              f'ctrlrange="{-vmax:.9g} {vmax:.9g}"/>')
    w('  </actuator>')
    w('  <sensor>')
    w(f'    <tendonpos name="{TENDON_SENSOR}" tendon="{TENDON}"/>')
    w(f'    <jointpos name="inserted_length" joint="{INSERT_JOINT}"/>')
    w('  </sensor>')
    w('</mujoco>')
    return "\n".join(out) + "\n"
