"""Batched guidewire navigation in an aortic arch, as a Brax environment.

One control step is one fluoroscopy frame (default 7.5 Hz): the action [v_insert, omega] (in
[-1, 1]^2, scaled to the wire's actuator limits) is held for `substeps` MJX physics steps with
SDF wall contacts (`endojax.sim.physics`). Then the distal wire is projected into the C-arm
image plane for the observation, the geodesic path to the target gives the reward, and the
episode ends on arrival, at the step limit, or on a simulation failure.

The step, per environment:

    anatomy SDF (vessel.sdf) -> SDF contacts (sim.contact) -> MJX solver (sim.physics)
      -> readout (tip, tracking points) -> projection (image plane) -> observation / reward

Everything is a pure function of (state, action), usable under `jit(vmap(...))`. With a bank of
anatomies (`make_bank`), each environment carries its anatomy index in `state.info`, and the
SDF, insertion pose and targets are gathered from the bank inside the step.

Observation (default, 16 values, positions in units of `obs_scale_mm` relative to the
projected insertion point): image-plane coordinates of `n_tracking` points along the distal
wire for the current and previous frame, the target's image position, the previous action.
`state.info` also carries the MPC's inputs: `tip_state` = [x, y, vx, vy, theta] (mm, mm/s, rad)
in the image plane, and `path_xy` (P, 2) mm, the projected centreline path to the target.
`wire_points_mm` (n+1, 3) is the wire polyline (proximal end to tip) for renderers and plots, and
for `env.heading_gain(info)` (how wire rotation turns the projected tip heading).
`make_env(..., observation="image")` appends a rendered fluoroscopy frame (`env.image_obs`).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from endojax.anatomy import projection, vessel
from endojax.anatomy.vessel import VesselTree
from endojax.env import start_pose
from endojax.sim import contact as contact_lib
from endojax.sim import physics as physics_lib
from endojax.sim.guidewire import GuidewireConfig


@dataclasses.dataclass(frozen=True)
class NavigationConfig:
    """Task settings (units in the names; see module docstring for the observation).

    Attributes:
      targets: names of the targets an episode may use; one is drawn per reset.
      control_hz: control (fluoroscopy frame) rate [Hz].
      timestep_s: physics timestep [s] (replaces the wire's); None keeps GuidewireConfig.timestep_s.
        substeps = round(1 / (control_hz * timestep)). 5 ms (27 substeps a frame) is the default: in
        64 x 100 random-action steps on the default arch (10-segment wire, docs/physics.md "Stability")
        it failed 4 times against 32 at 10 ms and 1 in 64 x 50 at 2.5 ms (the same J-tip snap), at half
        the cost of 2.5 ms. Zero failures is not reached at any of these.
      max_steps: truncation limit [control steps].
      initial_insertion_mm: inserted length at reset [mm] (tip this far past the insertion point), and
        the least the robot retracts to: pulling the bent J-tip back into the 1 mm introducer
        would jam it against the introducer wall (measured: 2.3 mm penetration, 150 N).
      n_tracking: tracking points along the distal wire; tracking_spacing_mm: their spacing [mm].
      obs_scale_mm: observation positions are divided by this [mm].
      w_target: sparse reward on arrival; w_path: reward per mm of geodesic path shortened [1/mm];
      w_step: constant reward per step (negative: a penalty); w_boundary: penalty weight while the
        tip is closer than d_min_mm to the wall (0 by default, as in the decoupled design).
      max_penetration_mm: a capsule deeper than this past the wall counts as a simulation failure.
      sdf: the anatomy's SDF in the step: "tree" (default) uses the tree as given (its grid if it has one,
        else the exact round-cone union); "grid" samples it (with the ostium fillet) onto a trilinear grid of
        spacing sdf_grid_spacing_mm [mm] at construction (`vessel.with_sdf_grid`, a few seconds on CPU), ~50x
        cheaper per query and the whole step 6x faster on CPU. Stress-tested on the CPU only (docs/physics.md,
        "The grid SDF"): at 0.5 mm no failure in 8,000 random steps, at 1 mm 47.
      ostium_fillet_mm: radius [mm] over which the lumen the wire sees rounds the edges where branches meet
        (`vessel.sdf_filleted`; 0: the plain union, whose ostium lips are knife edges). Applies to the analytic
        ("tree") SDF of trees without a grid and to the grid `sdf="grid"` builds (not to a tree's own grid).
        Measured (docs/training.md): with the knife edges a J-tip pushed at the left carotid's ostium hooked
        the lip, and wall forces and penetrations were several times larger.
      lao_rad, cran_rad: C-arm orientation [rad] (see `anatomy.projection`).
      Domain randomisation (off at the defaults):
      stiffness_scale_range: per-environment bending stiffness scale, uniform in [lo, hi].
      friction_range: per-environment wall friction coefficient, uniform in [lo, hi]; None keeps the wire's.
      action_noise_std: std of Gaussian noise on the executed action, as a fraction of the limits.
      Start randomisation (off at the defaults; it varies the episodes without changing the dynamics):
      initial_rotation_range_rad: the wire's rotation about its axis at reset [rad] (the J-tip's
        orientation; the rotation drive holds it until commanded), uniform in [lo, hi] on top of the
        anatomy's start rotation (`env.start_rotation_rad`: 0 unless the J-tip would start through the
        wall, `endojax.env.start_pose`). The observation has no rotation encoder: in the frontal
        projection a J turned by +r and -r looks the same at reset (tip x, y equal to 0.01 mm on the
        default arch), so a range symmetric about 0 is ambiguous to the policy.
      initial_insertion_extra_mm: extra inserted length at reset [mm], uniform in [0, extra], on top of
        initial_insertion_mm (which stays the retraction limit).
    """

    targets: tuple[str, ...] = ("lcca",)
    control_hz: float = 7.5
    timestep_s: float | None = 0.005
    max_steps: int = 1000
    initial_insertion_mm: float = 20.0
    n_tracking: int = 3
    tracking_spacing_mm: float = 2.0
    obs_scale_mm: float = 100.0
    w_target: float = 1.0
    w_path: float = 0.01
    w_step: float = -0.001
    w_boundary: float = 0.0
    d_min_mm: float = 0.5
    max_penetration_mm: float = 1.0
    sdf: str = "tree"
    sdf_grid_spacing_mm: float = 0.5
    ostium_fillet_mm: float = 6.0
    lao_rad: float = 0.0
    cran_rad: float = 0.0
    stiffness_scale_range: tuple[float, float] = (1.0, 1.0)
    friction_range: tuple[float, float] | None = None
    action_noise_std: float = 0.0
    initial_rotation_range_rad: tuple[float, float] = (0.0, 0.0)
    initial_insertion_extra_mm: float = 0.0

    @property
    def control_dt_s(self) -> float:
        return 1.0 / self.control_hz

    def substeps_for(self, timestep_s: float) -> int:
        return max(1, int(round(self.control_dt_s / timestep_s)))


def default_config() -> NavigationConfig:
    return NavigationConfig()


# Mild domain randomisation (NavigationConfig overrides, as (field, value) pairs so that frozen presets
# can hold them), used by the guidewire training presets and the experiments alike: the env has no
# start randomisation, so without it a deterministic policy on a fixed arch repeats one episode 50
# times from identical reset states, and mean +- std over "50 episodes" would be one episode. With it
# the episodes differ by wire stiffness, wall friction and actuator noise (drawn from the reset key).
MILD_RANDOMISATION = (("stiffness_scale_range", (0.8, 1.2)), ("friction_range", (0.05, 0.15)),
                      ("action_noise_std", 0.05))

DISTAL_BODY_MAX_MM = 9.0  # default_wire: longest distal body segment (mm) unless body_growth is given


def body_growth_for(n_body: int, body_length_mm: float, distal_max_mm: float = DISTAL_BODY_MAX_MM,
                    least: float = 1.2) -> float:
    """The body growth (>= ``least``) whose distal body segment is at most ``distal_max_mm`` long."""
    def distal(g):
        return body_length_mm * (g - 1.0) / (g ** n_body - 1.0)

    lo, hi = least, 4.0
    if n_body < 2 or distal(lo) <= distal_max_mm:
        return lo
    for _ in range(60):  # distal(g) decreases with g
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if distal(mid) > distal_max_mm else (lo, mid)
    return hi


def default_wire(**overrides) -> GuidewireConfig:
    """The environment's default wire: GuidewireConfig with a 1 N drive, a softer J-tip and a fine distal body.

    * ``insert_force_max_un`` 1e6 (1 N; the wire's own default is 2 N): with 0.2 N or 0.5 N (0.2 N was the earlier
      setting) the drive could not push the J-tip into the left carotid at any rotation (docs/training.md); 1 N is
      the order of a clinician's push on a 0.035-inch wire.
    * ``tip_stiffness_scale`` 0.02: the J-tip's E I is that of a 0.26 mm solid nitinol core (0.7 mm x 0.02^(1/4)),
      the order of the tapered distal core of a J-tip guidewire, instead of a solid 0.7 mm rod (50x stiffer).
    * ``body_growth``: at least 1.2, and large enough that the distal body segment is at most DISTAL_BODY_MAX_MM
      (9 mm): the default 12 + 8 segment wire keeps 1.2 (5.9 mm); a 6-segment body gets 1.6 (8.9 mm instead of
      23.6 mm). A 24 mm rigid link next to the J-tip cannot follow the wire into a 7 mm artery, and levered over
      the arch with a 1 N push it sank more than 1 mm into the wall: 2% of random-action steps failed, 0% at 1.6
      (docs/physics.md).
    """
    kw = {"insert_force_max_un": 1e6, "tip_stiffness_scale": 0.02, **overrides}
    if "body_growth" not in overrides:
        c = GuidewireConfig(**kw)
        body = c.length_mm - (c.tip_length_mm if c.n_tip else 0.0)
        kw["body_growth"] = body_growth_for(c.n_body, body)
    return GuidewireConfig(**kw)


class NavigationEnv(Env):
    """Guidewire navigation (Brax `Env`): `reset(rng) -> State`, `step(state, action) -> State`.

    Args:
      vessel_tree: one anatomy, or a bank stacked by `anatomy.vessel.stack_trees` / `arch.make_bank`
        (leading axis = anatomies; an anatomy is drawn per reset).
      config: the task.
      wire: the guidewire (default `default_wire()`); its timestep is replaced by `config.timestep_s`.
    """

    def __init__(self, vessel_tree: VesselTree, config: NavigationConfig = NavigationConfig(),
                 wire: GuidewireConfig | None = None):
        wire = default_wire() if wire is None else wire
        self.config = config
        if config.sdf not in ("grid", "tree"):
            raise ValueError(f'NavigationConfig.sdf={config.sdf!r}: use "grid" or "tree"')
        lo, hi = config.initial_rotation_range_rad
        if not lo <= hi or config.initial_insertion_extra_mm < 0:
            raise ValueError(f"start randomisation: initial_rotation_range_rad={config.initial_rotation_range_rad} "
                             f"needs lo <= hi, initial_insertion_extra_mm={config.initial_insertion_extra_mm} >= 0")
        if config.sdf == "grid" and vessel_tree.grid is None:
            vessel_tree = vessel.with_sdf_grid(vessel_tree, config.sdf_grid_spacing_mm,
                                               fillet_mm=config.ostium_fillet_mm)
        self.banked = vessel_tree.insertion_point_mm.ndim == 2
        self.tree = vessel_tree
        self.n_anatomies = int(vessel_tree.insertion_point_mm.shape[0]) if self.banked else 1
        self.target_ids = self.target_ids_of(config.targets)
        self.wire = wire if config.timestep_s is None else dataclasses.replace(wire, timestep_s=config.timestep_s)
        self.substeps = config.substeps_for(self.wire.timestep_s)
        self.frame_s = self.substeps * self.wire.timestep_s  # one control step as simulated [s]
        first = vessel.index_tree(vessel_tree, 0) if self.banked else vessel_tree
        max_path = float(jnp.max(vessel_tree.target_path_len_mm))
        # Reach: the longest path plus the initial insertion as a margin. The start randomisation's extra
        # insertion is not added: it starts the tip further along the path, so reaching a target needs no
        # more wire (adding it refused the held-out arches of compare_anatomies' generalisation row).
        if self.wire.length_mm < max_path + config.initial_insertion_mm:
            raise ValueError(f"wire length {self.wire.length_mm} mm is shorter than the longest target path "
                             f"({max_path:.0f} mm) plus the initial insertion ({config.initial_insertion_mm} mm): "
                             f"use a longer GuidewireConfig.length_mm")
        start_max_mm = config.initial_insertion_mm + config.initial_insertion_extra_mm
        if start_max_mm >= self.wire.length_mm:
            raise ValueError(f"start insertion up to {start_max_mm} mm (initial_insertion_mm + "
                             f"initial_insertion_extra_mm) is not shorter than the wire ({self.wire.length_mm} mm)")
        self.physics = physics_lib.make_physics(
            self.wire, None, first.insertion_point_mm, first.insertion_dir,
            n_tracking=config.n_tracking, tracking_spacing_mm=config.tracking_spacing_mm)
        self.rot = projection.rotation(config.lao_rad, config.cran_rad)
        # The introducer radius is the anatomy's (its first node is on the introducer branch).
        self.introducer_radius_mm = float(first.node_radius_mm[0])
        self.n_branches = int(np.max(np.asarray(vessel_tree.seg_branch))) + 1  # static, for the filleted SDF
        # (n_anatomies,) rotation [rad] added to every reset's: the J-tip turned where its start at 0 would
        # reach through the wall (endojax.env.start_pose; 0, and the start unchanged, everywhere else).
        self.start_rotation_rad = start_pose.start_rotations(self)

    def with_target_ids(self, target_ids: jax.Array) -> "NavigationEnv":
        """A copy that draws each episode's target from `target_ids` ((T,) int32 indices into the
        anatomy's `target_names`) instead of `config.targets`.

        The ids may be traced: `agents.seeds.make_variant_train` gives each member of a vmapped
        training population its own target this way (one compiled program for the target grid).
        `config.targets` is left as it was (it still names the targets evaluation keys are drawn for).
        """
        env = copy.copy(self)
        env.target_ids = jnp.asarray(target_ids, jnp.int32)
        return env

    def target_ids_of(self, targets: Sequence[str]) -> jax.Array:
        """(T,) int32 indices of the named targets in the anatomy's `target_names`."""
        names = self.tree.target_names
        missing = [t for t in targets if t not in names]
        if missing or not targets:
            raise ValueError(f"targets={tuple(targets)}: unknown {missing}; the anatomy has {names}")
        return jnp.asarray([names.index(t) for t in targets], jnp.int32)

    def heading_gain(self, info: dict[str, Any]) -> jax.Array:
        """() the tip model's heading gain in this state: rad the projected tip heading turns per rad
        of wire rotation (:func:`~endojax.anatomy.projection.heading_gain` of the tip segment about
        the last body segment, from `info["wire_points_mm"]`; the method's kinematic model assumes 1).
        Batched states: vmap it."""
        pts = info["wire_points_mm"]
        k = self.wire.n_tip
        tip = pts[-1] - pts[-2]
        axis = pts[-k - 1] - pts[-k - 2]
        return projection.heading_gain(tip, axis, self.rot)

    # --------------------------------------------------------------- Brax interface
    @property
    def observation_size(self) -> int:
        return 4 * self.config.n_tracking + 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def action_limits(self) -> jax.Array:
        """(2,) physical scale of a unit action: [v_insert mm/s, omega rad/s]."""
        return jnp.array([self.wire.v_insert_max_mm_s, self.wire.omega_max_rad_s])

    def anatomy(self, index: jax.Array) -> VesselTree:
        return vessel.index_tree_shared_grid(self.tree, index) if self.banked else self.tree

    def _model(self, info: dict[str, Any]):
        """The MJX model of one environment: its insertion pose and randomised parameters."""
        tree = self.anatomy(info["anatomy"])
        m = self.physics.model
        if self.banked:
            m = physics_lib.set_insertion(m, self.wire, tree.insertion_point_mm, tree.insertion_dir)
        m = physics_lib.scale_stiffness(m, info["stiffness_scale"])
        if self.config.friction_range is not None:
            m = physics_lib.set_friction(m, info["friction"])
        return m, tree

    def sdf_fn(self, tree: VesselTree):
        """The lumen the wire sees: the anatomy's SDF united with an introducer as long as the wire.

        The anatomy's own introducer branch is short (it only gives plots and meshes a sheath);
        the wire's proximal part still lies behind it, so it gets a straight lumen of the
        introducer's radius reaching back a whole wire length.
        """
        radius = self.introducer_radius_mm
        fillet = self.config.ostium_fillet_mm
        if fillet > 0 and tree.grid is None:
            lumen = lambda p: vessel.sdf_filleted(tree, p, fillet, self.n_branches)
        else:
            lumen = lambda p: vessel.sdf(tree, p)

        def fn(p):
            intro = contact_lib.introducer_sdf(p, tree.insertion_point_mm, tree.insertion_dir,
                                               self.wire.length_mm + 10.0, radius)
            return jnp.minimum(lumen(p), intro)

        return fn

    def reset(self, rng: jax.Array) -> State:
        cfg = self.config
        k_anat, k_tgt, k_stiff, k_fric, k_noise = jax.random.split(rng, 5)
        anatomy = jax.random.randint(k_anat, (), 0, self.n_anatomies)
        target = self.target_ids[jax.random.randint(k_tgt, (), 0, self.target_ids.shape[0])]
        lo, hi = cfg.stiffness_scale_range
        info = {
            "anatomy": anatomy,
            "target": target,
            "stiffness_scale": jax.random.uniform(k_stiff, (), minval=lo, maxval=hi),
            "friction": (jax.random.uniform(k_fric, (), minval=cfg.friction_range[0], maxval=cfg.friction_range[1])
                         if cfg.friction_range is not None else jnp.asarray(self.wire.friction)),
            "rng": k_noise,
        }
        m, tree = self._model(info)
        sdf_fn = self.sdf_fn(tree)
        data = self.physics.init(m, *self._start_pose(rng, anatomy))
        wire = self.physics.readout(m, data, sdf_fn)
        origin = projection.project(tree.insertion_point_mm, self.rot)
        track2d = projection.project(wire.tracking_mm, self.rot)
        remaining = vessel.remaining_path(tree, wire.tip_mm, target)
        tip2d = track2d[0]
        info.update(
            origin_uv=origin,
            prev_track_uv=track2d,
            prev_action=jnp.zeros(2),
            remaining_mm=remaining,
            initial_path_mm=remaining,
            step_count=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros(()),
            force_sum=jnp.zeros(()),
            truncation=jnp.zeros(()),
            tip_mm=wire.tip_mm,
            wire_points_mm=wire.points_mm,
            tip_state=jnp.concatenate([tip2d, jnp.zeros(2), projection.heading(wire.tip_dir, self.rot)[None]]),
            path_xy=projection.project(tree.target_path_mm[target], self.rot),
        )
        obs = self._obs(info, track2d, tree, target)
        zero = jnp.zeros(())
        metrics = {
            "success": zero, "failure": zero, "failure_nonfinite": zero, "steps": zero, "path_ratio": zero,
            "return": zero,
            "wall_force_mean_un": zero, "wall_force_max_un": zero, "penetration_max_mm": jnp.asarray(wire.penetration_max_mm),
            "inserted_mm": jnp.asarray(wire.inserted_mm), "boundary_violation": zero,
        }
        return State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info)

    def _start_pose(self, rng: jax.Array, anatomy: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(inserted length [mm], rotation [rad]) at reset: the rotation is the anatomy's start rotation plus
        one drawn from `initial_rotation_range_rad`. Its key is folded out of the reset key, not split from
        it, so that configs without start randomisation keep their reset streams bit for bit."""
        cfg = self.config
        k_ins, k_rot = jax.random.split(jax.random.fold_in(rng, 0x5747))
        lo, hi = cfg.initial_rotation_range_rad
        inserted = cfg.initial_insertion_mm + cfg.initial_insertion_extra_mm * jax.random.uniform(k_ins, ())
        turn = jnp.asarray(self.start_rotation_rad)[anatomy]
        return inserted, jax.random.uniform(k_rot, (), minval=lo, maxval=hi) + turn

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        info = dict(state.info)
        m, tree = self._model(info)
        sdf_fn = self.sdf_fn(tree)
        target = info["target"]
        rng, k_noise = jax.random.split(info["rng"])
        a = jnp.clip(action, -1.0, 1.0)
        a_exec = a + cfg.action_noise_std * jax.random.normal(k_noise, (2,)) if cfg.action_noise_std > 0 else a
        ctrl = jnp.clip(a_exec, -1.0, 1.0) * self.action_limits
        # Retraction stops at initial_insertion_mm: the speed is limited so that this frame's travel
        # ends there (zeroing it only once the wire is at the limit let one frame retract 4.7 mm past it).
        v_floor = jnp.minimum(0.0, (cfg.initial_insertion_mm - state.metrics["inserted_mm"]) / self.frame_s)
        ctrl = ctrl.at[0].set(jnp.maximum(ctrl[0], v_floor))
        data, stats = self.physics.substeps(m, state.pipeline_state, ctrl, self.substeps, sdf_fn)
        wire = self.physics.readout(m, data, sdf_fn)

        # A failed simulation keeps the last good state, so no NaN reaches the observation,
        # the replay buffer or (through batched reductions) any other environment.
        # "Outside beyond a tolerance": a capsule surface deeper than max_penetration_mm past the
        # wall (its axis may leave the lumen by up to max_penetration_mm - radius).
        nonfinite = ~(stats.finite & wire.finite)
        failed = nonfinite | ~(stats.penetration_max_mm <= cfg.max_penetration_mm)
        data = jax.tree_util.tree_map(lambda new, old: jnp.where(failed, old, new), data, state.pipeline_state)
        tip = jnp.where(failed, info["tip_mm"], wire.tip_mm)
        track3d = jnp.where(failed, jnp.zeros_like(wire.tracking_mm), wire.tracking_mm)
        track2d = jnp.where(failed, info["prev_track_uv"], projection.project(track3d, self.rot))

        remaining = vessel.remaining_path(tree, tip, target)
        reached = jnp.linalg.norm(tip - tree.target_pos_mm[target]) <= tree.target_radius_mm[target]
        reached = reached & ~failed
        clearance = -sdf_fn(tip)
        near_wall = clearance < cfg.d_min_mm
        reward = (cfg.w_target * reached + cfg.w_path * (info["remaining_mm"] - remaining) + cfg.w_step
                  - cfg.w_boundary * near_wall)
        reward = jnp.where(failed, 0.0, reward)
        steps = info["step_count"] + 1
        truncated = (steps >= cfg.max_steps) & ~reached & ~failed
        done = reached | failed | truncated

        # Statistics of a failed step are garbage (often NaN); they must not reach the metrics.
        fsum = jnp.where(failed, 0.0, stats.wall_force_sum_un)
        fmax = jnp.where(failed, 0.0, stats.wall_force_max_un)
        pen = jnp.where(failed, 0.0, stats.penetration_max_mm)
        dt = cfg.control_dt_s
        tip2d = track2d[0]
        vel2d = (tip2d - info["prev_track_uv"][0]) / dt
        force_sum = info["force_sum"] + fsum
        episode_return = info["episode_return"] + reward
        obs = self._obs({**info, "prev_action": a}, track2d, tree, target, prev_track=info["prev_track_uv"])
        info.update(
            rng=rng, prev_track_uv=track2d, prev_action=a, remaining_mm=remaining, step_count=steps,
            episode_return=episode_return, force_sum=force_sum, truncation=truncated.astype(jnp.float32),
            tip_mm=tip,
            wire_points_mm=jnp.where(failed, info["wire_points_mm"], wire.points_mm),
            tip_state=jnp.where(failed, info["tip_state"],
                                jnp.concatenate([tip2d, vel2d, projection.heading(wire.tip_dir, self.rot)[None]])),
        )
        metrics = {
            "success": reached.astype(jnp.float32),
            "failure": failed.astype(jnp.float32),
            "failure_nonfinite": nonfinite.astype(jnp.float32),
            "steps": steps.astype(jnp.float32),
            "path_ratio": vessel.path_ratio(remaining, info["initial_path_mm"]),
            "return": episode_return,
            "wall_force_mean_un": force_sum / steps,
            "wall_force_max_un": jnp.maximum(state.metrics["wall_force_max_un"], fmax),
            "penetration_max_mm": jnp.maximum(state.metrics["penetration_max_mm"], pen),
            "inserted_mm": jnp.where(failed, state.metrics["inserted_mm"], wire.inserted_mm),
            "boundary_violation": jnp.maximum(state.metrics["boundary_violation"], near_wall.astype(jnp.float32)),
        }
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done.astype(jnp.float32),
                             metrics=metrics, info=info)

    def _obs(self, info, track2d, tree, target, prev_track=None) -> jax.Array:
        """(observation_size,) normalised observation (see module docstring)."""
        s = 1.0 / self.config.obs_scale_mm
        origin = info["origin_uv"]
        prev = track2d if prev_track is None else prev_track
        tgt = projection.project(tree.target_pos_mm[target], self.rot)
        return jnp.concatenate([
            ((track2d - origin) * s).ravel(), ((prev - origin) * s).ravel(), (tgt - origin) * s, info["prev_action"],
        ])


def parse_env_overrides(items, *, extra=(), exclude=()) -> dict:
    """`--env-set KEY=VALUE` strings -> make_env keywords (a later key wins): KEY a NavigationConfig or
    GuidewireConfig field, plus `extra` and less `exclude` (names); ValueError naming the flag and the
    known keys otherwise."""
    from endojax.overrides import field_names, parse_overrides

    fields = (field_names(NavigationConfig, GuidewireConfig) | set(extra)) - set(exclude)
    return parse_overrides(items, fields, flag="--env-set", what="NavigationConfig / GuidewireConfig")


def make_env(vessel_tree: VesselTree | None = None, observation: str = "state", image=None, detector=None,
             **overrides) -> Env:
    """A navigation env on `vessel_tree` (default: the shipped default arch), config overrides by keyword.

    Keywords that are GuidewireConfig fields go to the wire, the rest to NavigationConfig.
    observation: "state" (this module's observation) or "image" (a synthetic fluoroscopy frame
    rendered inside the step is appended: `endojax.env.image_obs.ImageObservationWrapper`, configured
    by `image` (an `ImageObsConfig`) and `detector`).
    """
    from endojax.anatomy.arch import default_arch
    from endojax.env import image_obs

    if observation not in image_obs.OBSERVATIONS:
        raise ValueError(f"observation must be one of {image_obs.OBSERVATIONS}, got {observation!r}")
    wire_fields = {f.name for f in dataclasses.fields(GuidewireConfig)}
    wire_kw = {k: v for k, v in overrides.items() if k in wire_fields and k != "timestep_s"}
    nav_kw = {k: v for k, v in overrides.items() if k not in wire_kw}
    env = NavigationEnv(vessel_tree if vessel_tree is not None else default_arch(), NavigationConfig(**nav_kw),
                        default_wire(**wire_kw))
    if observation == "state":
        return env
    return image_obs.ImageObservationWrapper(env, image if image is not None else image_obs.ImageObsConfig(),
                                             detector)
