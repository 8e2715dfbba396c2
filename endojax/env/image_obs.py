"""Image observations for the navigation environment: a rendered fluoroscopy frame in the observation.

`make_env(..., observation="state" | "image")` builds a `NavigationEnv` and, for "image", wraps it in
`ImageObservationWrapper`. Every control step the wrapper renders the frame of the simulated wire
(`perception.fluoro.render_with_lumen`, the lumen maps precomputed once per anatomy and C-arm view),
so the image path is a pure function of the state and runs inside `jit` / `vmap` like the rest of
the step.

Observation layout: one flat float32 vector (what the trainer's flat-observation contract and
Brax's wrappers expect, `observation_size` an int):

    obs = [vector (S,), frame (H * W,)]      frame row-major, intensities in [0, 1], row 0 at the top

`image_shape = (H, W)` tells the trainer (`endojax.agents.train`, through Brax's attribute
forwarding also from outside wrappers such as `EpisodeWrapper`) that the last H * W entries are a
frame, which its networks encode with a CNN (`f_img`). The vector part depends on `tip`:

* `tip="state"`: the wrapped env's own observation (simulated tracking points, target, last
  action: S = `env.observation_size`); the frame is added on top.
* `tip="detector"`: the published perception module's `o_t = [p_tip, f_img, u_{t-1}, p_target]`:
  S = 6, `[p_tip (2), p_target (2), u_{t-1} (2)]`, with p_tip the tip *detected in the frame*
  (`perception.detector.detect`) and the temporal rule `detector.track` (below the confidence
  threshold the last valid position is kept), positions relative to the projected insertion point
  in units of `obs_scale_mm`, like the env's. Needs a trained detector at the frame's size.

`state.info` gains `render_key` (the episode's tissue-texture key: the patient's texture stays
fixed over an episode, only the noise changes per frame) and `render_rng` (the per-frame noise
key, split every step); with `tip="detector"` also `tip_detect_uv` (2,) [mm] (this frame's
detection), `tip_track_uv` (2,) [mm] (after the tracking rule), `tip_track_valid` (1.0 once a
confident detection was seen) and `tip_confidence`. Everything else of the env
(reward, done, metrics, `info["tip_state"]` etc.) is unchanged.

The wire polyline is read from `info["wire_points_mm"]` if the environment provides it, else it is
recomputed from the physics state (`env.physics.readout`: forward kinematics at the state's qpos,
a small fraction of the step's 13 physics substeps).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
from brax.envs.base import State, Wrapper

from endojax.anatomy import projection, vessel
from endojax.env import navigation
from endojax.perception import fluoro
from endojax.perception.fluoro import FluoroConfig
from endojax.sim import physics as physics_lib

OBSERVATIONS = ("state", "image")


@dataclasses.dataclass(frozen=True)
class ImageObsConfig:
    """What the image observation holds.

    Attributes:
      fluoro: the frame (size, field of view, noise, ...). 128 x 128 by default; 64 x 64 costs
        4x less to render, encode and store in the replay (at 2.8 mm/px the 0.89 mm wire is a
        faint one-pixel line, still visible).
      tip: "state" (vector = the env's observation) or "detector" (vector = [detected p_tip,
        p_target, u_{t-1}]); see the module docstring.
      conf_threshold: detections below this confidence are ignored by the tracking rule.
      fixed_texture: one tissue texture per episode (True) or a new one every frame.
      lumen: what the contrast-filled lumen is rendered from. "segments": the anatomy's round-cone
        union (its centreline tree), even when the env samples its SDF from a grid: exact for
        generated arches, and what the tip detector is trained on. "sdf": the env's own
        `vessel.sdf` of each anatomy (a grid if it has one): for imported meshes, whose grid is
        the real lumen.
    """

    fluoro: FluoroConfig = FluoroConfig()
    tip: str = "state"
    conf_threshold: float = 0.5
    fixed_texture: bool = True
    lumen: str = "segments"

    def __post_init__(self):
        if self.lumen not in ("segments", "sdf"):
            raise ValueError(f"ImageObsConfig.lumen must be 'segments' or 'sdf', got {self.lumen!r}")
        if self.tip not in ("state", "detector"):
            raise ValueError(f"ImageObsConfig.tip must be 'state' or 'detector', got {self.tip!r}")
        if not 0.0 <= self.conf_threshold <= 1.0:
            raise ValueError(f"ImageObsConfig.conf_threshold={self.conf_threshold} must lie in [0, 1]")


class ImageObservationWrapper(Wrapper):
    """A `NavigationEnv` whose observation is `[vector, frame]` (module docstring).

    Args:
      env: the navigation environment (a `NavigationEnv`, not yet wrapped in Brax's training
        wrappers: put `EpisodeWrapper` etc. around this one).
      config: the image observation.
      detector: `(params, DetectorConfig)` from `perception.detector.load_detector`, required by
        `tip="detector"`; its frame geometry must be `config.fluoro`'s.
    """

    def __init__(self, env: navigation.NavigationEnv, config: ImageObsConfig = ImageObsConfig(),
                 detector: Optional[tuple[Any, Any]] = None):
        super().__init__(env)
        if not isinstance(env, navigation.NavigationEnv):
            raise TypeError(f"ImageObservationWrapper wraps a NavigationEnv directly, got {type(env).__name__}")
        self.image_config = config
        self.fluoro_config = config.fluoro
        if config.tip == "detector":
            if detector is None:
                raise ValueError("ImageObsConfig.tip='detector' needs detector=(params, DetectorConfig) "
                                 "(perception.detector.load_detector of a trained detector)")
            if detector[1].fluoro != config.fluoro:
                raise ValueError("the detector was trained on other frames than this env renders: use "
                                 "ImageObsConfig(fluoro=detector_config.fluoro)")
        self.detector = detector
        # The lumen is static: one path-length map per anatomy and view, computed once here.
        rot = env.rot
        if config.lumen == "segments":
            tree = env.tree.replace(grid=None) if env.tree.grid is not None else env.tree
            anatomy = (lambda i: vessel.index_tree(tree, i)) if env.banked else (lambda i: tree)
        else:
            anatomy = env.anatomy
        # (one anatomy after the other: memory stays at one anatomy's ray samples)
        lumens = jax.jit(lambda: jax.lax.map(lambda i: fluoro.lumen_path_length(anatomy(i), rot, config.fluoro),
                                             jnp.arange(env.n_anatomies)))()
        self.lumens = jax.device_get(lumens)  # (N, H, W) host array: a constant of the jitted step

    # ------------------------------------------------------------------ sizes
    @property
    def image_shape(self) -> tuple[int, int]:
        return self.fluoro_config.shape

    @property
    def state_size(self) -> int:
        """Entries of the vector part (before the frame)."""
        return self.env.observation_size if self.image_config.tip == "state" else 6

    @property
    def observation_size(self) -> int:
        h, w = self.image_shape
        return self.state_size + h * w

    # ------------------------------------------------------------------ rendering
    def wire_points(self, state: State) -> jax.Array:
        """(n+1, 3) [mm] the simulated wire polyline of one environment's state."""
        if "wire_points_mm" in state.info:
            return state.info["wire_points_mm"]
        env = self.env
        m = env.physics.model
        if env.banked:  # (kinematics depends on the insertion pose only, not on stiffness or friction)
            tree = env.anatomy(state.info["anatomy"])
            m = physics_lib.set_insertion(m, env.wire, tree.insertion_point_mm, tree.insertion_dir)
        return env.physics.readout(m, state.pipeline_state).points_mm

    def render(self, state: State, key: jax.Array) -> jax.Array:
        """(H, W) float32 frame in [0, 1] of one environment's state; `key`: this frame's noise."""
        lumen = jnp.asarray(self.lumens)[state.info["anatomy"]]
        tissue = state.info["render_key"] if self.image_config.fixed_texture else None
        return fluoro.render_with_lumen(lumen, self.wire_points(state), self.env.rot, self.fluoro_config, key,
                                        tissue_key=tissue)

    def _observe(self, state: State, info: dict, frame: jax.Array, first: bool) -> tuple[jax.Array, dict]:
        if self.image_config.tip == "state":
            vector = state.obs
        else:
            from endojax.perception import detector as det

            params, dconf = self.detector
            det_pos, conf = det.detect(params, frame, dconf)
            prev_valid = jnp.zeros((), bool) if first else info["tip_track_valid"] > 0.5
            prev_pos = det_pos if first else info["tip_track_uv"]
            pos, valid = det.track(prev_pos, prev_valid, det_pos, conf, self.image_config.conf_threshold)
            info = {**info, "tip_detect_uv": det_pos, "tip_track_uv": pos, "tip_track_valid": valid.astype(jnp.float32),
                    "tip_confidence": conf}
            env = self.env
            tree = env.anatomy(info["anatomy"])
            origin = info["origin_uv"]
            target_uv = projection.project(tree.target_pos_mm[info["target"]], env.rot)
            s = 1.0 / env.config.obs_scale_mm
            vector = jnp.concatenate([(pos - origin) * s, (target_uv - origin) * s, info["prev_action"]])
        return jnp.concatenate([vector, frame.reshape(-1)]).astype(jnp.float32), info

    # ------------------------------------------------------------------ Brax interface
    def reset(self, rng: jax.Array) -> State:
        k_env, k_tex, k_noise = jax.random.split(rng, 3)
        state = self.env.reset(k_env)
        k_frame, k_next = jax.random.split(k_noise)
        info = {**state.info, "render_key": k_tex, "render_rng": k_next}
        state = state.replace(info=info)
        obs, info = self._observe(state, info, self.render(state, k_frame), first=True)
        return state.replace(obs=obs, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)  # (NavigationEnv.step reads info, not obs; it keeps extra info keys)
        k_frame, k_next = jax.random.split(state.info["render_rng"])
        info = {**state.info, "render_rng": k_next}
        state = state.replace(info=info)
        obs, info = self._observe(state, info, self.render(state, k_frame), first=False)
        return state.replace(obs=obs, info=info)


def split_observation(obs: jax.Array, image_shape: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """`[vector, frame]` observations (..., S + H * W) -> vector (..., S), frame (..., H, W)."""
    h, w = image_shape
    return obs[..., : obs.shape[-1] - h * w], obs[..., obs.shape[-1] - h * w:].reshape(*obs.shape[:-1], h, w)


def make_env(vessel_tree=None, observation: str = "state", image: ImageObsConfig = ImageObsConfig(),
             detector: Optional[tuple[Any, Any]] = None, **overrides):
    """`navigation.make_env(vessel_tree, **overrides)`, with a frame in the observation for "image".

    Args:
      observation: "state" (the plain `NavigationEnv`) or "image" (`ImageObservationWrapper`).
      image, detector: the wrapper's config and detector (used only for "image").
    """
    return navigation.make_env(vessel_tree, observation=observation, image=image, detector=detector, **overrides)
