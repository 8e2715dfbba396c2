"""Recurrent SAC / DDPG training in the PureJaxRL style.

`make_train(env, config)` returns a `Trainer` whose `chunk(state)` is one jitted
function that, `unrolls_per_chunk` times (a `lax.scan`):

1. collects one unroll of `unroll_length` steps in each of `num_envs` vmapped
   environments (auto-reset with a fresh `env.reset` key on every episode end, LSTM
   carry reset at the start of every episode);
2. inserts the `num_envs` sequences (plus the last `burn_in` steps of the previous
   unroll, and the LSTM carry at the sequence start) into the on-device replay;
3. runs `updates_per_unroll` gradient updates, each on `batch_size` sampled sequences.

Python only runs between chunks (`train`): progress bar, TensorBoard and JSON-lines
logs, evaluation, checkpoints.

What "step" means: `env_steps` counts environment control steps summed over all
parallel environments (one `env.step` of one environment = 1). The learning-rate
schedule, the warm-up, `total_env_steps` and all logs use it. `grad_steps` counts
gradient updates (one update = one batch of sequences, all three SAC losses).

Environment contract (Brax `Env`): `reset(key) -> State`, `step(state, action) -> State`,
flat `obs` of size `observation_size`, actions in [-1, 1]^action_size, `done` in {0, 1},
per-step `metrics` (episode statistics are their values on the step where the episode
ends), and optionally `info['truncation']` (1 when the env ended the episode on a time
limit; such steps bootstrap). Pass the *unwrapped* env (no Brax `VmapWrapper` /
`AutoResetWrapper`: the trainer vmaps and resets itself, because Brax's auto-reset
replaces the final observation the critic needs, and restarts from one cached state).

Image observations: an environment with an `image_shape` attribute (H, W) (e.g.
`endojax.env.image_obs.ImageObservationWrapper`) has flat observations `[state, frame]`, the
frame's H * W pixels last. The networks then encode the frame inside the embedder
(`endojax.agents.networks`), trained with the critic loss (`TrainConfig.image_encoder =
"trained"`) or with the trunk frozen after detector pre-training (`"frozen"`), observation
normalisation (if on) touches the state part only, and the replay stores the frames of `obs`
and `next_obs` (float32: size `replay_capacity_episodes` for the memory, docs/perception.md).

Several devices (`TrainConfig.devices`; default: all visible ones): the same jitted
program runs over a one-axis `Mesh` ("data", see `endojax.agents.distributed`). The
per-environment collector state (env states, LSTM carries) and the replay buffer (its
sequence axis) are sharded over it with `NamedSharding`; parameters, optimiser states,
keys and counters are replicated; each sampled batch is sharded on its sequence axis.
Nothing else changes: the losses are means over the global batch, so XLA's partitioner
turns every batch reduction (the gradients included) into a per-device partial sum and
an all-reduce, i.e. the gradients are averaged across devices inside the jitted chunk.
The sharded run computes the single-device program with the same global `num_envs` and
`batch_size`, up to the summation order of those reductions. With one device no mesh is
built and the program is exactly the unsharded one.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import os
import platform
import time
from pathlib import Path
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from flax import struct

from endojax.agents import ddpg, normalization, replay, sac
from endojax.agents.networks import ActorCriticNetworks, Carry, NetworkConfig
from endojax.compilation import env_functions
from endojax.early_exit import scan_until_done


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run. Defaults: the published configuration.

    Algorithm and networks:
      algorithm: "sac" or "ddpg".
      recurrent: shared LSTM embedder (False: plain MLPs on the observation).
      lstm_hidden, hidden_layers: embedder size (700) and head MLPs (3 x 400).
      num_critics: Q heads; None = 2 for SAC (clipped double-Q), 1 for DDPG.
      log_std_min, log_std_max: Gaussian log-std clip range.
    Image observations (used only when the environment has an `image_shape`):
      image_encoder: "trained" (the whole CNN encoder trains with the critic loss) or "frozen"
        (its trunk is a pre-trained tip detector's, `image_encoder_init`, and gets no gradient;
        only the encoder's Dense/LayerNorm head trains with the critic loss).
      image_features: size of f_img. image_channels: trunk widths (taken from the detector when
        `image_encoder_init` is set).
      image_encoder_init: directory of a detector saved by `perception.detector.save_detector`
        (experiments/train_tip_detector.py) whose trunk initialises the encoder; required by
        "frozen", optional (recommended) for "trained". Its frames must be the env's size.
    Optimisation (Adam for critic+embedder, actor and temperature):
      learning_rate: initial step size (3.22e-4), decayed linearly to
        `lr_end_factor` (0.15) x over `lr_decay_env_steps` (6e6) ENVIRONMENT steps.
      gamma (0.99), tau (0.005), reward_scale (1.0), init_alpha, target_entropy
        (None = -action_size), max_grad_norm (None = no clipping).
      ddpg_exploration_noise: Gaussian action noise std for DDPG collection.
      batch_size: sequences per gradient update (32).
    Collection and replay:
      num_envs: parallel environments.
      unroll_length: environment steps per environment per unroll = stored sequence
        length without burn-in.
      burn_in: steps from the previous unroll prepended to each sequence, used only to
        refresh the stored LSTM carry (no loss on them).
      episode_length: time limit in steps (truncation: bootstraps); also sizes replay.
      replay_capacity_episodes: replay holds this many episodes of `episode_length`
        steps (1e4), rounded up to whole sequences.
      update_to_data: gradient updates per environment step; per unroll
        `max(1, round(update_to_data * num_envs * unroll_length))` updates run.
      learning_starts_env_steps: no updates before this many environment steps.
      random_actions_env_steps: uniform random actions before this many steps.
      normalize_observations: running mean/std normalisation of observations.
      reset_mode: "step": every episode end draws a fresh `env.reset` (exact; the reset
        is evaluated for all envs every step, then selected); "unroll": one fresh reset
        state per environment is drawn at the start of each unroll and used by the
        episodes ending in that unroll (T times fewer resets for environments whose reset
        is expensive; an env ending two episodes in one unroll restarts twice from the
        same state, rare when episodes are much longer than the unroll).
      stagger_episode_starts: start each environment's first episode at a random step of
        its time limit (uniform in [0, episode_length)), so that it ends early by truncation
        (bootstrapped) and the envs' episodes are out of step from the start. Without it
        thousands of envs reset together and each chunk's finished episodes are mostly the
        short (successful) or mostly the long (timed-out) ones: the logged success swung
        between 20% and 95% from chunk to chunk in the first full experiment run (H200).
    Schedule and bookkeeping:
      total_env_steps: length of the run.
      unrolls_per_chunk: unrolls per jitted chunk (Python runs between chunks).
      eval_every_chunks, eval_episodes, eval_seed: deterministic evaluation on the
        fixed seeds `eval_seed` (episode i uses key split(PRNGKey(eval_seed), n)[i]).
      checkpoint_every_chunks, keep_checkpoints, checkpoint_replay: periodic orbax
        checkpoints in `run_dir/checkpoints`; without the replay the checkpoint is
        small but resuming is approximate (the buffer restarts empty).
      keep_best: `train` exports the policy of the best evaluation so far (success rate,
        then return; also across resumes) to `run_dir/best_policy/` with that evaluation
        in `best.json`. Picked on the evaluation episodes it is then scored on, it is
        biased upwards, so when it is not the final policy the summary's "best" entry also
        has both evaluated on held-out episodes (seed eval_seed + 1). Why: a deterministic
        guidewire policy's success flipped from 50/50 to 0/50 between two evaluations
        (session 21, H100).
      seed: PRNG seed of the run.
    Devices:
      devices: data-parallel device count. None = every visible device (all hosts' after
        `endojax.agents.distributed.initialize_distributed`); 1 = one device (the
        unsharded program); k = the first k devices. num_envs, batch_size and the replay
        capacity in sequences must be multiples of it. num_envs and batch_size stay the
        global totals (each device holds num_envs / k environments and trains on
        batch_size / k sequences of every update).
    """

    algorithm: str = "sac"
    recurrent: bool = True
    lstm_hidden: int = 700
    hidden_layers: tuple[int, ...] = (400, 400, 400)
    num_critics: Optional[int] = None
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    image_encoder: str = "trained"
    image_features: int = 64
    image_channels: tuple[int, ...] = (16, 32, 64, 64)
    image_encoder_init: Optional[str] = None

    learning_rate: float = 3.22e-4
    lr_end_factor: float = 0.15
    lr_decay_env_steps: int = 6_000_000
    gamma: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    init_alpha: float = 1.0
    target_entropy: Optional[float] = None
    max_grad_norm: Optional[float] = None
    ddpg_exploration_noise: float = 0.1
    batch_size: int = 32

    num_envs: int = 16
    unroll_length: int = 16
    burn_in: int = 0
    episode_length: int = 1000
    replay_capacity_episodes: int = 10_000
    update_to_data: float = 0.0625
    learning_starts_env_steps: int = 10_000
    random_actions_env_steps: int = 10_000
    normalize_observations: bool = False
    reset_mode: str = "step"
    stagger_episode_starts: bool = False

    total_env_steps: int = 20_000_000
    unrolls_per_chunk: int = 10
    eval_every_chunks: int = 10
    eval_episodes: int = 50
    eval_seed: int = 12345
    checkpoint_every_chunks: int = 50
    keep_checkpoints: int = 3
    checkpoint_replay: bool = True
    keep_best: bool = True
    seed: int = 0

    devices: Optional[int] = None

    def __post_init__(self):
        object.__setattr__(self, "hidden_layers", tuple(int(h) for h in self.hidden_layers))
        object.__setattr__(self, "image_channels", tuple(int(c) for c in self.image_channels))
        if self.image_encoder not in ("trained", "frozen"):
            raise ValueError(f"TrainConfig.image_encoder must be 'trained' or 'frozen', got {self.image_encoder!r}.")
        if self.image_encoder == "frozen" and not self.image_encoder_init:
            raise ValueError(
                "TrainConfig.image_encoder='frozen' needs image_encoder_init: the directory of a "
                "trained tip detector (experiments/train_tip_detector.py) whose trunk is frozen."
            )
        if self.algorithm not in ("sac", "ddpg"):
            raise ValueError(f"TrainConfig.algorithm must be 'sac' or 'ddpg', got {self.algorithm!r}.")
        for name in ("num_envs", "unroll_length", "episode_length", "batch_size",
                     "unrolls_per_chunk", "eval_episodes", "replay_capacity_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}.")
        if self.reset_mode not in ("step", "unroll"):
            raise ValueError(f"TrainConfig.reset_mode must be 'step' or 'unroll', got {self.reset_mode!r}.")
        if self.devices is not None and (isinstance(self.devices, bool) or int(self.devices) < 1):
            raise ValueError(f"TrainConfig.devices must be None (all visible) or an int >= 1, got {self.devices!r}.")
        if self.burn_in < 0:
            raise ValueError(f"TrainConfig.burn_in must be >= 0, got {self.burn_in}.")
        if self.update_to_data <= 0:
            raise ValueError("TrainConfig.update_to_data must be > 0 (updates per env step).")
        if not 0.0 < self.lr_end_factor <= 1.0 or self.lr_decay_env_steps < 1:
            raise ValueError("TrainConfig: need 0 < lr_end_factor <= 1 and lr_decay_env_steps >= 1.")

    # --- derived quantities ---------------------------------------------------------
    @property
    def env_steps_per_unroll(self) -> int:
        return self.num_envs * self.unroll_length

    @property
    def env_steps_per_chunk(self) -> int:
        return self.env_steps_per_unroll * self.unrolls_per_chunk

    @property
    def updates_per_unroll(self) -> int:
        return max(1, round(self.update_to_data * self.env_steps_per_unroll))

    @property
    def sequence_length(self) -> int:
        return self.burn_in + self.unroll_length

    @property
    def replay_capacity_sequences(self) -> int:
        cap = math.ceil(self.replay_capacity_episodes * self.episode_length / self.unroll_length)
        return max(cap, self.num_envs)

    @property
    def critics(self) -> int:
        if self.num_critics is not None:
            return self.num_critics
        return 2 if self.algorithm == "sac" else 1

    def network_config(self, observation_size: int, action_size: int,
                       image_shape: Optional[tuple[int, int]] = None, image_channels=None,
                       image_norm: bool = True) -> NetworkConfig:
        """The networks for an env; `image_shape` (H, W) if its observation ends in a frame."""
        return NetworkConfig(
            image_shape=image_shape,
            image_features=self.image_features,
            image_channels=self.image_channels if image_channels is None else image_channels,
            image_norm=image_norm,
            image_trunk_frozen=image_shape is not None and self.image_encoder == "frozen",
            observation_size=observation_size,
            action_size=action_size,
            recurrent=self.recurrent,
            lstm_hidden=self.lstm_hidden,
            hidden_layers=self.hidden_layers,
            num_critics=self.critics,
            policy_kind="gaussian" if self.algorithm == "sac" else "deterministic",
            log_std_min=self.log_std_min,
            log_std_max=self.log_std_max,
        )

    def learning_rate_at(self, env_steps) -> jax.Array:
        """Linear decay from learning_rate to lr_end_factor * learning_rate over env steps."""
        frac = jnp.minimum(jnp.asarray(env_steps, jnp.float32) / self.lr_decay_env_steps, 1.0)
        return self.learning_rate * (1.0 + (self.lr_end_factor - 1.0) * frac)

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden_layers"] = list(self.hidden_layers)
        d["image_channels"] = list(self.image_channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"TrainConfig: unknown fields {unknown}.")
        return cls(**d)


# Named presets of the training configuration alone (environment presets live with the
# experiment scripts). "paper" is the published configuration.
TRAIN_PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    # Small networks and a short run: learns PointNavigation in about a minute on 2 CPU cores.
    "cpu-toy": TrainConfig(
        lstm_hidden=32,
        hidden_layers=(64, 64),
        num_envs=16,
        unroll_length=16,
        episode_length=50,
        replay_capacity_episodes=2_000,
        batch_size=32,
        learning_rate=1e-3,
        lr_decay_env_steps=200_000,
        update_to_data=1 / 16,
        learning_starts_env_steps=2_048,
        random_actions_env_steps=2_048,
        init_alpha=0.1,
        total_env_steps=60_000,
        unrolls_per_chunk=8,
        eval_every_chunks=3,
        eval_episodes=50,
        checkpoint_every_chunks=10,
    ),
    # Many environments on one GPU: large batches, paper-sized networks. The temperature
    # starts at 0.1 and the step size at 1e-3: with the published alpha_0 = 1 and 3.22e-4
    # the entropy bonus outweighs a sparse unit reward for the few thousand updates a
    # minutes-long run makes (PointNavigation, 256 envs: 0% success after 400k steps vs
    # 72% after 65k; measured on CPU, 2026-12-13).
    "gpu": TrainConfig(
        reset_mode="unroll",
        num_envs=4096,
        unroll_length=16,
        batch_size=512,
        learning_rate=1e-3,
        init_alpha=0.1,
        update_to_data=1 / 256,
        learning_starts_env_steps=200_000,
        random_actions_env_steps=200_000,
        unrolls_per_chunk=4,
        eval_every_chunks=5,
        checkpoint_every_chunks=25,
    ),
}


def train_preset(name: str, **overrides) -> TrainConfig:
    """A named preset with field overrides, e.g. `train_preset("cpu-toy", seed=1)`."""
    if name not in TRAIN_PRESETS:
        raise ValueError(f"Unknown training preset {name!r}; known: {sorted(TRAIN_PRESETS)}.")
    return dataclasses.replace(TRAIN_PRESETS[name], **overrides)


# --------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------
@struct.dataclass
class Collector:
    """Per-environment acting state, leading axis num_envs (N).

    env_state: batched Brax State. carry: LSTM carry (N, H) each. is_first (N,): the
    current observation starts an episode. episode_step (N,) int32, episode_return (N,).
    tail: last `burn_in` transitions of the previous unroll (N, burn_in, ...), and
    tail_carry: the carry before the tail's first step ({} and zeros without burn-in).
    """

    env_state: State
    carry: Carry
    is_first: jax.Array
    episode_step: jax.Array
    episode_return: jax.Array
    tail: dict
    tail_carry: Carry


@struct.dataclass
class TrainState:
    """The whole training state: checkpointing it (with the replay) makes resume exact."""

    agent: Any  # sac.SACState | ddpg.DDPGState
    obs_norm: normalization.ObsNormState
    replay: replay.SequenceReplay
    collector: Collector
    key: jax.Array
    env_steps: jax.Array  # int32 (), environment steps summed over environments
    grad_steps: jax.Array  # int32 (), gradient updates


def _where_tree(cond: jax.Array, a, b):
    """Per-environment select between two batched pytrees; cond (N,)."""

    def sel(x, y):
        c = jnp.reshape(cond, cond.shape + (1,) * (x.ndim - cond.ndim))
        return jnp.where(c, x, y)

    return jax.tree.map(sel, a, b)


def _check_env(env: Env, reset: Callable, step: Callable) -> tuple[int, int]:
    from brax.envs.wrappers import training as brax_training

    e = env
    while True:
        if isinstance(e, (brax_training.AutoResetWrapper, brax_training.VmapWrapper,
                          brax_training.DomainRandomizationVmapWrapper)):
            raise ValueError(
                f"make_train: the environment is wrapped in {type(e).__name__}; pass the "
                "unbatched environment without auto-reset (EpisodeWrapper is fine). The "
                "trainer vmaps and auto-resets itself so that the critic sees the true "
                "final observation of every episode."
            )
        if not hasattr(e, "env"):
            break
        e = e.env
    obs_size, act_size = env.observation_size, env.action_size
    if not isinstance(obs_size, (int, np.integer)):
        raise ValueError(
            f"make_train: {type(env).__name__}.observation_size is {obs_size!r}; the agents "
            "need a flat observation vector (an int size)."
        )
    s0 = jax.eval_shape(reset, jax.random.PRNGKey(0))
    if s0.obs.shape != (obs_size,):
        raise ValueError(
            f"make_train: {type(env).__name__}.reset gives obs of shape {s0.obs.shape}, "
            f"expected ({obs_size},) from observation_size."
        )
    s1 = jax.eval_shape(step, s0, jax.ShapeDtypeStruct((act_size,), jnp.float32))
    t0, t1 = jax.tree.structure(s0), jax.tree.structure(s1)
    if t0 != t1:
        raise ValueError(
            f"make_train: {type(env).__name__}.reset and .step return States of different "
            f"structure (keys of info/metrics must match).\nreset: {t0}\nstep:  {t1}"
        )
    return int(obs_size), int(act_size)


@dataclasses.dataclass(frozen=True)
class Trainer:
    """What `make_train` returns. All functions are pure and jitted.

    init(key) -> TrainState
    chunk(state) -> (state, metrics): one chunk of collection + updates (donates state).
    evaluate(agent_params, obs_norm, seed, random_policy=False) -> per-episode arrays
      (eval_episodes,): 'return', 'length' and each env metric at the episode's end.
    policy_step(agent_params, obs_norm, carry, obs (B, D), is_first (B,)) ->
      (carry, action): the deterministic evaluation policy, one step.
    collect(state) -> (state, episode stats): the collection half of a chunk alone
      (`unrolls_per_chunk` unrolls inserted into the replay, no update; donates state).
    update(state) -> (state, metrics): the update half of a chunk alone
      (`unrolls_per_chunk * updates_per_unroll` updates on the current replay at the
      current learning rate; donates state). These two are for benchmarks.
    mesh: the data-parallel `Mesh`, or None on one device (see TrainConfig.devices).
    state_sharding: the TrainState-shaped tree of `NamedSharding`s (None on one device).
    """

    env: Env
    config: TrainConfig
    network_config: NetworkConfig
    networks: ActorCriticNetworks
    init: Callable
    chunk: Callable
    evaluate: Callable
    policy_step: Callable
    collect: Optional[Callable] = None
    update: Optional[Callable] = None
    mesh: Any = None
    state_sharding: Any = None

    @property
    def env_steps_per_chunk(self) -> int:
        return self.config.env_steps_per_chunk

    @property
    def device_count(self) -> int:
        return 1 if self.mesh is None else int(self.mesh.size)

    def place(self, state: TrainState) -> TrainState:
        """`state` laid out as this trainer's chunk expects (e.g. after restoring a
        checkpoint, which yields host-side arrays). Identity on one device."""
        if self.mesh is None:
            return state

        def put(x, sharding):
            if isinstance(x, jax.Array) and x.sharding == sharding:
                return x
            if jax.process_count() == 1:
                return jax.device_put(x, sharding)
            host = np.asarray(x)  # every process holds the whole value (same files read)
            return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])

        return jax.tree.map(put, state, self.state_sharding)


def _state_shardings(abstract_state: TrainState, mesh) -> TrainState:
    """Collector and replay data sharded on their leading axis, everything else replicated."""
    from jax.sharding import NamedSharding, PartitionSpec

    from endojax.agents.distributed import DATA_AXIS

    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
    out = jax.tree.map(lambda _: replicated, abstract_state)
    return out.replace(
        collector=jax.tree.map(lambda _: split, abstract_state.collector),
        replay=out.replay.replace(data=jax.tree.map(lambda _: split, abstract_state.replay.data)),
    )


def _check_divisible(cfg: TrainConfig, n_dev: int) -> None:
    """num_envs, batch_size and the replay capacity split evenly over the devices."""
    for name in ("num_envs", "batch_size"):
        v = getattr(cfg, name)
        if v % n_dev:
            lo, hi = (v // n_dev) * n_dev, -(-v // n_dev) * n_dev
            raise ValueError(
                f"make_train: TrainConfig.{name}={v} is not a multiple of the {n_dev} devices "
                f"it is sharded over; use {name}={hi}{f' or {lo}' if lo else ''}, or set "
                "TrainConfig.devices to a divisor of it (devices=1: a single device)."
            )
    cap = cfg.replay_capacity_sequences
    if cap % n_dev:
        suggestion = next((e for e in range(cfg.replay_capacity_episodes, cfg.replay_capacity_episodes + 10_000)
                           if cfg.replace(replay_capacity_episodes=e).replay_capacity_sequences % n_dev == 0), None)
        raise ValueError(
            f"make_train: the replay holds {cap} sequences (replay_capacity_episodes="
            f"{cfg.replay_capacity_episodes} x episode_length={cfg.episode_length} / unroll_length="
            f"{cfg.unroll_length}, rounded up), not a multiple of the {n_dev} devices its sequence "
            "axis is sharded over; "
            + (f"use replay_capacity_episodes={suggestion}" if suggestion else "change replay_capacity_episodes")
            + ", or set TrainConfig.devices to a divisor of it."
        )


def _image_setup(env: Env, cfg: TrainConfig, obs_size: int):
    """(image_shape or None, trunk widths, GroupNorm, pre-trained trunk params or None) for `env`."""
    shape = getattr(env, "image_shape", None)  # (Brax wrappers forward attribute look-ups)
    if shape is None:
        return None, None, True, None
    shape = tuple(int(n) for n in shape)
    if len(shape) != 2 or shape[0] * shape[1] >= obs_size:
        raise ValueError(f"make_train: {type(env).__name__}.image_shape={shape} must be (H, W) with "
                         f"H * W < observation_size ({obs_size}): the observation is [state, frame].")
    if not cfg.image_encoder_init:
        return shape, None, True, None
    from endojax.perception import detector as det

    det_params, det_cfg = det.load_detector(cfg.image_encoder_init)
    if tuple(det_cfg.fluoro.shape) != shape:
        raise ValueError(
            f"make_train: the detector in {cfg.image_encoder_init} reads {det_cfg.fluoro.shape} frames, "
            f"the environment renders {shape}: use a detector trained at the env's frame size."
        )
    return shape, det_cfg.channels, det_cfg.norm, det_params["trunk"]


def _with_trunk(agent, trunk):
    """Agent state whose image encoder trunk (online and target) is `trunk`. The optimiser
    states need no change: Adam's initial moments are zeros of the same shapes."""

    def put(params):
        emb = params["embedder"]
        # (a copy each: params and target_params must not share buffers, the chunk donates them)
        image = {"params": {**emb["image"]["params"], "trunk": jax.tree.map(jnp.copy, trunk)}}
        return {**params, "embedder": {**emb, "image": image}}

    return agent.replace(params=put(agent.params), target_params=put(agent.target_params))


def _update_state_norm(obs_norm, obs, state_size: int):
    """Running statistics of the state part of `obs (..., D)` only. A frame after it keeps
    mean 0 and std 1 (m2 = count), so normalising leaves its pixels raw, here and in an
    exported policy (which normalises the whole observation with these statistics)."""
    D = obs_norm.mean.shape[0]
    if state_size == D:
        return normalization.update_obs_norm(obs_norm, obs)
    S = state_size
    sub = normalization.update_obs_norm(
        normalization.ObsNormState(obs_norm.count, obs_norm.mean[:S], obs_norm.m2[:S]), obs[..., :S])
    return normalization.ObsNormState(
        count=sub.count, mean=jnp.zeros((D,), jnp.float32).at[:S].set(sub.mean),
        m2=jnp.full((D,), sub.count, jnp.float32).at[:S].set(sub.m2))


def make_train(env: Env, config: TrainConfig) -> Trainer:
    """Build the jitted training functions for `env` (see the module docstring)."""
    # Traced once per argument shapes (compilation.env_functions): these checks, `init`, the chunk's
    # collection and the evaluation share one trace of the env's reset and step.
    env_reset, env_step = env_functions(env)
    obs_size, act_size = _check_env(env, env_reset, env_step)
    cfg = config
    image_shape, image_channels, image_norm, image_trunk = _image_setup(env, cfg, obs_size)
    net_cfg = cfg.network_config(obs_size, act_size, image_shape, image_channels, image_norm)
    networks = ActorCriticNetworks(net_cfg)
    optimizer = sac.make_optimizer(cfg.max_grad_norm)
    N, T, B = cfg.num_envs, cfg.unroll_length, cfg.burn_in
    n_updates = cfg.updates_per_unroll

    from endojax.agents.distributed import DATA_AXIS, make_data_mesh

    mesh = make_data_mesh(cfg.devices)
    if mesh is None:
        def shard(tree):  # one device: no annotation at all, the unsharded program
            return tree
    else:
        from jax.sharding import NamedSharding, PartitionSpec

        _check_divisible(cfg, mesh.size)
        split = NamedSharding(mesh, PartitionSpec(DATA_AXIS))

        def shard(tree):
            """Lay a pytree out with every leaf's leading axis split over the devices."""
            return jax.lax.with_sharding_constraint(tree, jax.tree.map(lambda _: split, tree))

    if cfg.algorithm == "sac":
        algo_cfg = sac.SACConfig(
            gamma=cfg.gamma, tau=cfg.tau, reward_scale=cfg.reward_scale,
            init_alpha=cfg.init_alpha, target_entropy=cfg.target_entropy,
            burn_in=B, max_grad_norm=cfg.max_grad_norm,
        )
        algo = sac
    else:
        algo_cfg = ddpg.DDPGConfig(
            gamma=cfg.gamma, tau=cfg.tau, reward_scale=cfg.reward_scale, burn_in=B,
            max_grad_norm=cfg.max_grad_norm, exploration_noise=cfg.ddpg_exploration_noise,
        )
        algo = ddpg

    v_reset = jax.vmap(env_reset)
    v_step = jax.vmap(env_step)
    # Env metrics named like the trainer's own episode statistics are left to the trainer.
    metric_names = sorted(set(jax.eval_shape(env_reset, jax.random.PRNGKey(0)).metrics)
                          - {"return", "length", "episodes"})

    def norm_obs(obs_norm, obs):
        if cfg.normalize_observations:
            return normalization.normalize(obs_norm, obs)
        return obs

    def explore_action(params, z, key):
        if cfg.algorithm == "sac":
            return networks.sample_action(params["policy"], z, key)[0]
        mu = networks.deterministic_action(params["policy"], z)
        noise = cfg.ddpg_exploration_noise * jax.random.normal(key, mu.shape)
        return jnp.clip(mu + noise, -1.0, 1.0)

    def policy_step(params, obs_norm, carry, obs, is_first):
        carry, z = networks.embed_step(params["embedder"], carry, norm_obs(obs_norm, obs), is_first)
        return carry, networks.deterministic_action(params["policy"], z)

    # --- init -----------------------------------------------------------------------
    def init(key: jax.Array) -> TrainState:
        k_agent, k_env, k_run = jax.random.split(key, 3)
        agent = algo.init(networks, k_agent, algo_cfg, optimizer)
        if image_trunk is not None:
            agent = _with_trunk(agent, image_trunk)
        env_state = v_reset(jax.random.split(k_env, N))
        spec = replay.sequence_spec(cfg.sequence_length, obs_size, act_size, net_cfg.carry_size)
        tail = {k: jnp.zeros((N, B, *v.shape[1:]), v.dtype) for k, v in spec.items() if k != "carry"}
        collector = Collector(
            env_state=env_state,
            carry=networks.initial_carry((N,)),
            is_first=jnp.ones((N,), jnp.float32),
            episode_step=(jax.random.randint(jax.random.fold_in(k_env, 1), (N,), 0, cfg.episode_length)
                          if cfg.stagger_episode_starts else jnp.zeros((N,), jnp.int32)),
            episode_return=jnp.zeros((N,), jnp.float32),
            tail=tail if B > 0 else {},
            tail_carry=networks.initial_carry((N,)),
        )
        return TrainState(
            agent=agent,
            obs_norm=normalization.init_obs_norm(obs_size),
            replay=replay.init_replay(spec, cfg.replay_capacity_sequences),
            collector=collector,
            key=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
        )

    # --- collection -----------------------------------------------------------------
    def zero_episode_stats():
        z = jnp.zeros((), jnp.float32)
        return {"episodes": z, "return_sum": z, "length_sum": z,
                **{f"{m}_sum": z for m in metric_names}}

    def collect(state: TrainState, key: jax.Array):
        params = state.agent.params
        use_random = state.env_steps < cfg.random_actions_env_steps
        key, k_pool = jax.random.split(key)
        pool = v_reset(jax.random.split(k_pool, N)) if cfg.reset_mode == "unroll" else None

        def step(carry, xs):
            col, saved_carry, stats = carry
            t, k = xs
            k_act, k_rand, k_reset = jax.random.split(k, 3)
            obs = col.env_state.obs
            lstm_carry, z = networks.embed_step(
                params["embedder"], col.carry, norm_obs(state.obs_norm, obs), col.is_first
            )
            action = jnp.where(
                use_random,
                jax.random.uniform(k_rand, (N, act_size), minval=-1.0, maxval=1.0),
                explore_action(params, z, k_act),
            )
            ns = v_step(col.env_state, action)
            ep_step = col.episode_step + 1
            env_done = ns.done > 0.5
            env_trunc = ns.info["truncation"] > 0.5 if "truncation" in ns.info else jnp.zeros_like(env_done)
            done = env_done | (ep_step >= cfg.episode_length)
            terminal = env_done & ~env_trunc
            ep_return = col.episode_return + ns.reward
            d = done.astype(jnp.float32)
            stats = {
                "episodes": stats["episodes"] + jnp.sum(d),
                "return_sum": stats["return_sum"] + jnp.sum(d * ep_return),
                "length_sum": stats["length_sum"] + jnp.sum(d * ep_step),
                **{f"{m}_sum": stats[f"{m}_sum"] + jnp.sum(d * ns.metrics[m]) for m in metric_names},
            }
            transition = {
                "obs": obs,
                "next_obs": ns.obs,
                "action": action,
                "reward": ns.reward.astype(jnp.float32),
                "terminal": terminal.astype(jnp.float32),
                "is_first": col.is_first,
                "mask": jnp.ones((N,), jnp.float32),
            }
            fresh = pool if pool is not None else v_reset(jax.random.split(k_reset, N))
            saved_carry = jax.tree.map(
                lambda s, c: jnp.where(t == T - B, c, s), saved_carry, col.carry
            )
            col = shard(col.replace(
                env_state=_where_tree(done, fresh, ns),
                carry=lstm_carry,
                is_first=d,
                episode_step=jnp.where(done, 0, ep_step),
                episode_return=jnp.where(done, 0.0, ep_return),
            ))
            return (col, shard(saved_carry), stats), transition

        col0 = state.collector
        (col, saved_carry, stats), traj = jax.lax.scan(
            step,
            (col0, col0.tail_carry, zero_episode_stats()),
            (jnp.arange(T), jax.random.split(key, T)),
        )
        traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), traj)  # (N, T, ...)
        if B > 0:
            tail = dict(col0.tail, mask=jnp.zeros_like(col0.tail["mask"]))
            seq = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), tail, traj)
            seq["carry"] = col0.tail_carry
            col = col.replace(tail=jax.tree.map(lambda x: x[:, T - B:], traj), tail_carry=saved_carry)
        else:
            seq = dict(traj, carry=col0.carry)
        return col, shard(seq), stats

    # --- updates --------------------------------------------------------------------
    @jax.jit  # (traced once for the chunk's cond branch, its skip branch's shapes and update_only)
    def run_updates(agent, replay_state, obs_norm, key, learning_rate):
        def one(agent, k):
            k_sample, k_update = jax.random.split(k)
            # (sharded: each device trains on its slice of the batch; the loss means, and so
            # the gradients, are reduced over all devices by the partitioner)
            batch = shard(replay.sample(replay_state, k_sample, cfg.batch_size))
            if cfg.normalize_observations:
                batch = dict(batch, obs=norm_obs(obs_norm, batch["obs"]),
                             next_obs=norm_obs(obs_norm, batch["next_obs"]))
            return algo.update(agent, batch, k_update, learning_rate,
                               networks=networks, config=algo_cfg, optimizer=optimizer)

        agent, metrics = jax.lax.scan(one, agent, jax.random.split(key, n_updates))
        return agent, jax.tree.map(jnp.mean, metrics)

    def collect_and_insert(state: TrainState):
        """One unroll into the replay; returns the state, the episode stats and the
        key of this unroll's updates."""
        key, k_collect, k_update = jax.random.split(state.key, 3)
        col, seq, stats = collect(state, k_collect)
        obs_norm = state.obs_norm
        if cfg.normalize_observations:
            obs_norm = _update_state_norm(obs_norm, seq["obs"][:, B:], net_cfg.state_size)
        state = state.replace(obs_norm=obs_norm, replay=replay.insert(state.replay, seq),
                              collector=col, key=key, env_steps=state.env_steps + N * T)
        return state, stats, k_update

    def unroll_and_update(state: TrainState, _):
        state, stats, k_update = collect_and_insert(state)
        buf, obs_norm, env_steps = state.replay, state.obs_norm, state.env_steps
        lr = cfg.learning_rate_at(env_steps)
        do_update = env_steps >= cfg.learning_starts_env_steps

        def skip(agent, *_):
            _, m = jax.eval_shape(run_updates, agent, buf, obs_norm, k_update, lr)
            return agent, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), m)

        agent, upd = jax.lax.cond(do_update, run_updates, skip, state.agent, buf, obs_norm, k_update, lr)
        new_state = state.replace(
            agent=agent,
            grad_steps=state.grad_steps + jnp.where(do_update, n_updates, 0).astype(jnp.int32),
        )
        upd = dict(upd, updated=do_update.astype(jnp.float32))
        return new_state, (stats, upd)

    def collect_only(state: TrainState):
        def body(s, _):
            s, stats, _ = collect_and_insert(s)
            return s, stats

        state, stats = jax.lax.scan(body, state, None, cfg.unrolls_per_chunk)
        return state, {k: jnp.sum(v) for k, v in stats.items()}

    def update_only(state: TrainState):
        lr = cfg.learning_rate_at(state.env_steps)

        def body(agent, k):
            return run_updates(agent, state.replay, state.obs_norm, k, lr)

        key, k = jax.random.split(state.key)
        agent, m = jax.lax.scan(body, state.agent, jax.random.split(k, cfg.unrolls_per_chunk))
        state = state.replace(agent=agent, key=key,
                              grad_steps=state.grad_steps + n_updates * cfg.unrolls_per_chunk)
        return state, jax.tree.map(jnp.mean, m)

    def chunk(state: TrainState):
        state, (stats, upd) = jax.lax.scan(unroll_and_update, state, None, cfg.unrolls_per_chunk)
        n_upd = jnp.sum(upd["updated"])
        metrics = {k: jnp.sum(v) for k, v in stats.items()}
        for k, v in upd.items():
            if k != "updated":
                metrics[k] = jnp.sum(v * upd["updated"]) / jnp.maximum(n_upd, 1.0)
        metrics["updated_unrolls"] = n_upd
        metrics["env_steps"] = state.env_steps
        metrics["grad_steps"] = state.grad_steps
        metrics["replay_size"] = state.replay.size
        return state, metrics

    # --- evaluation -----------------------------------------------------------------
    E = cfg.eval_episodes
    # (episodes are independent: split them over the devices when they divide evenly)
    shard_eval = shard if mesh is not None and E % mesh.size == 0 else (lambda tree: tree)

    def evaluate(params, obs_norm, seed, random_policy=False):
        base = jax.random.PRNGKey(seed)
        states = shard_eval(v_reset(jax.random.split(base, E)))
        k_random = jax.random.fold_in(base, 1)

        def step(carry, t):
            st, lstm, active, acc = carry
            lstm, action = policy_step(params, obs_norm, lstm, st.obs, (t == 0) * jnp.ones((E,)))
            # (a traced switch, not a static one: the trained and the random evaluation share
            # one compiled program, which matters when the env step takes minutes to compile)
            action = jnp.where(random_policy, jax.random.uniform(
                jax.random.fold_in(k_random, t), (E, act_size), minval=-1.0, maxval=1.0), action)
            ns = v_step(st, action)
            done = (ns.done > 0.5) | (t + 1 >= cfg.episode_length)
            ending = active & done
            acc = {
                "return": acc["return"] + jnp.where(active, ns.reward, 0.0),
                "length": jnp.where(ending, t + 1, acc["length"]),
                **{m: jnp.where(ending, ns.metrics[m], acc[m]) for m in metric_names},
            }
            st = _where_tree(active, ns, st)  # finished episodes stay frozen
            return (st, lstm, active & ~done, acc), None

        acc0 = {"return": jnp.zeros((E,)), "length": jnp.zeros((E,), jnp.int32),
                **{m: jnp.zeros((E,)) for m in metric_names}}
        init_carry = (states, networks.initial_carry((E,)), jnp.ones((E,), bool), acc0)
        (_, _, _, acc), _, _ = scan_until_done(step, init_carry, cfg.episode_length, lambda c: c[2])
        return acc

    if mesh is None:
        jit_init = jax.jit(init)
        jit_chunk = jax.jit(chunk, donate_argnums=0)
        jit_collect = jax.jit(collect_only, donate_argnums=0)
        jit_update = jax.jit(update_only, donate_argnums=0)
        state_sharding = None
    else:
        state_sharding = _state_shardings(jax.eval_shape(init, jax.random.PRNGKey(0)), mesh)
        replicated = NamedSharding(mesh, PartitionSpec())
        jit_init = jax.jit(init, in_shardings=replicated, out_shardings=state_sharding)

        def jit_state_fn(fn):
            return jax.jit(fn, donate_argnums=0, in_shardings=(state_sharding,),
                           out_shardings=(state_sharding, replicated))

        jit_chunk, jit_collect, jit_update = map(jit_state_fn, (chunk, collect_only, update_only))

    return Trainer(
        env=env,
        config=cfg,
        network_config=net_cfg,
        networks=networks,
        init=jit_init,
        chunk=jit_chunk,
        evaluate=jax.jit(evaluate),
        policy_step=jax.jit(policy_step),
        collect=jit_collect,
        update=jit_update,
        mesh=mesh,
        state_sharding=state_sharding,
    )


# --------------------------------------------------------------------------------------
# Host loop
# --------------------------------------------------------------------------------------
def hardware_description() -> dict:
    """Device kind and CPU model, for logs and benchmark records."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = jax.devices()[0]
    return {"device": dev.device_kind, "platform": dev.platform, "device_count": jax.device_count(),
            "process_count": jax.process_count(), "cpu": cpu, "cpu_count": os.cpu_count(),
            "jax": jax.__version__}


def describe_env(env: Env, name: Optional[str] = None) -> dict:
    """Name, sizes, (if the env has `action_limits`) the physical scale of a unit action, and (if the env
    has them as dataclasses) its `config` and `wire` fields as JSON values: checkpoints, run folders and
    exported policies then say which env a policy was trained in (`env_config_differences`)."""
    info = {"name": name or type(env).__name__,
            "observation_size": int(env.observation_size), "action_size": int(env.action_size)}
    limits = getattr(env, "action_limits", None)
    if limits is not None:
        info["action_limits"] = [float(x) for x in np.asarray(limits).ravel()]
    for key in ("config", "wire"):
        value = getattr(env, key, None)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            info[key] = json.loads(json.dumps(dataclasses.asdict(value), default=str))
    return info


def env_config_differences(trained: dict, now: dict) -> dict:
    """{"config.<field>" or "wire.<field>": [trained value, value now]} where two describe_env dicts differ;
    fields only one of them records are left out (older checkpoints record no config)."""
    out = {}
    for key in ("config", "wire"):
        a, b = trained.get(key) or {}, now.get(key) or {}
        for field in sorted(set(a) & set(b)):
            if a[field] != b[field]:
                out[f"{key}.{field}"] = [a[field], b[field]]
    return out


def summarize_episodes(per_episode: dict) -> dict:
    """Means (and std of return/path_ratio) of evaluate()'s per-episode arrays."""
    out = {"episodes": int(np.asarray(per_episode["return"]).shape[0])}
    for k, v in per_episode.items():
        v = np.asarray(v, np.float64)
        out[f"{k}_mean"] = float(v.mean())
        out[f"{k}_std"] = float(v.std())
    if "success" in per_episode:
        out["success_rate"] = out["success_mean"]
    return out


def time_box_allows_next_chunk(wall_s: float, last_chunk_s: float, limit_s: Optional[float]) -> bool:
    """Whether another chunk, expected to take as long as the last one, ends within `limit_s`.

    A run's time box is meant to leave time for its final checkpoint (and, in a shell timeout, for
    nothing to be killed half-written): checking only `wall_s >= limit_s` after a chunk let one more
    chunk start just before the limit and overrun it by nearly a chunk (an H100 per-target run with
    80 s chunks: 504 s against a 450 s box; the timeout then killed its final checkpoints).
    `limit_s=None`: no time box. All in seconds.
    """
    return limit_s is None or wall_s + last_chunk_s < limit_s


def _chunk_record(m: dict, chunk_wall_s: float, steps_per_chunk: int) -> dict:
    n = max(float(m["episodes"]), 1.0)
    rec = {
        "env_steps": int(m["env_steps"]),
        "grad_steps": int(m["grad_steps"]),
        "replay_size": int(m["replay_size"]),
        "episodes": int(m["episodes"]),
        "env_steps_per_s": steps_per_chunk / max(chunk_wall_s, 1e-9),
    }
    if m["episodes"] > 0:
        rec["episode_return"] = float(m["return_sum"]) / n
        rec["episode_length"] = float(m["length_sum"]) / n
        for k, v in m.items():
            if k.endswith("_sum") and k not in ("return_sum", "length_sum"):
                rec[f"episode_{k[:-4]}"] = float(v) / n
    if m["updated_unrolls"] > 0:
        for k in ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean",
                  "target_mean", "learning_rate"):
            if k in m:
                rec[k] = float(m[k])
    return rec


class RunLog:
    """What a run writes into its folder as it goes: `config.json` at the start, one JSON record
    per line in `metrics.jsonl` (flushed per record, so a killed run keeps its curve) and the same
    scalars to TensorBoard, `summary.json` at `close`. `run_dir=None` writes nothing; `log_fn(rec)`, if
    given, sees every record either way."""

    def __init__(self, run_dir: Optional[Path], config: TrainConfig, env_info: dict,
                 network_config: NetworkConfig, log_fn: Optional[Callable[[dict], None]] = None):
        self.run_dir, self.log_fn = run_dir, log_fn
        self.writer = self.jsonl = None
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "config.json").write_text(json.dumps(
                {"train_config": config.to_dict(), "env": env_info, "network": network_config.to_dict()}, indent=2))
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(run_dir / "tensorboard"))
            self.jsonl = open(run_dir / "metrics.jsonl", "a")

    def __call__(self, rec: dict) -> None:
        if self.jsonl is not None:
            self.jsonl.write(json.dumps(rec) + "\n")
            self.jsonl.flush()
            for k, v in rec.items():
                if isinstance(v, (int, float)) and k not in ("env_steps", "seed"):
                    self.writer.add_scalar(f"{rec['kind']}/{k}", v, rec["env_steps"])
        if self.log_fn is not None:
            self.log_fn(rec)

    def close(self, summary: Optional[dict] = None) -> None:
        if self.jsonl is not None:
            if summary is not None:
                (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
            self.writer.close()
            self.jsonl.close()
            self.jsonl = None


@dataclasses.dataclass
class TrainResult:
    state: TrainState
    trainer: Trainer
    run_dir: Optional[Path]
    summary: dict


def train(
    env: Env,
    config: TrainConfig,
    run_dir: Optional[str | os.PathLike] = None,
    *,
    resume: bool = False,
    total_env_steps: Optional[int] = None,
    progress: bool = True,
    env_name: Optional[str] = None,
    log_fn: Optional[Callable[[dict], None]] = None,
    trainer: Optional[Trainer] = None,
    max_wall_clock_s: Optional[float] = None,
) -> TrainResult:
    """Train until `total_env_steps` (default: config.total_env_steps) environment steps.

    With `run_dir`, writes there: `config.json`, `metrics.jsonl` (one JSON record per
    chunk and per evaluation), `tensorboard/`, `checkpoints/` (periodic and final) and
    `summary.json` (the final deterministic evaluation against a uniform-random policy
    on the same seeds). `resume=True` continues from the latest checkpoint in `run_dir`.
    `trainer`: a `make_train(env, config)` result to reuse (saves compiling again).
    `max_wall_clock_s`: also stop (after the current chunk) once the next chunk, expected to take as
    long as the last, would end past this many seconds of the run's wall clock (compilation
    included, summed over resumptions; `time_box_allows_next_chunk`).

    In a job of several processes (`endojax.agents.distributed.initialize_distributed`)
    every process runs this function; only process 0 writes into `run_dir`. Checkpoints
    are not written by several processes yet, so such a job needs
    `checkpoint_every_chunks=0` (no checkpoint, no resume; the result is the returned state).
    """
    from endojax.agents import checkpoint as ckpt

    t_start = time.perf_counter()  # the wall clock includes building and compiling
    total = int(total_env_steps if total_env_steps is not None else config.total_env_steps)
    multi_process = jax.process_count() > 1
    if multi_process and (resume or (run_dir is not None and config.checkpoint_every_chunks > 0)):
        raise ValueError(
            f"train: this is process {jax.process_index()} of {jax.process_count()}; checkpoints "
            "(and so resume) are single-process only for now (endojax.agents.checkpoint gathers "
            "the state on one host). Set checkpoint_every_chunks=0 (--set "
            "checkpoint_every_chunks=0) to train without them, or run one process per job."
        )
    if trainer is None:
        trainer = make_train(env, config)
    elif trainer.config != config or trainer.env is not env:
        raise ValueError("train(trainer=...): the trainer was built for another env or config.")
    env_info = describe_env(env, env_name)
    writes = run_dir is not None and jax.process_index() == 0
    wall_offset = 0.0
    if run_dir is not None:
        run_dir = Path(run_dir)
        existing = ckpt.latest_checkpoint(run_dir)
        if existing is not None and not resume:
            raise FileExistsError(
                f"{run_dir} already holds checkpoints (latest: {existing.name}); pass "
                "resume=True (--resume) to continue it, or choose a new run directory."
            )
        run_dir.mkdir(parents=True, exist_ok=True)
    if resume:
        if run_dir is None:
            raise ValueError("train(resume=True) needs run_dir.")
        existing = ckpt.latest_checkpoint(run_dir)
        if existing is None:
            raise FileNotFoundError(f"--resume: no checkpoint in {run_dir / 'checkpoints'}.")
        template = trainer.init(jax.random.PRNGKey(config.seed))
        state, manifest = ckpt.restore_checkpoint(existing, template, config=config, env_info=env_info)
        state = trainer.place(state)  # (host arrays -> this trainer's device layout)
        wall_offset = float(manifest.get("wall_clock_s", 0.0))
    else:
        state = trainer.init(jax.random.PRNGKey(config.seed))

    # (opened after a successful restore: a refused resume changes nothing)
    log = RunLog(run_dir if writes else None, config, env_info, trainer.network_config, log_fn)

    from tqdm.auto import tqdm

    def run_eval(state, wall):
        per_ep = jax.device_get(trainer.evaluate(state.agent.params, state.obs_norm, config.eval_seed))
        rec = {"kind": "eval", "env_steps": int(state.env_steps), "wall_clock_s": wall,
               **summarize_episodes(per_ep)}
        log(rec)
        if progress and jax.process_index() == 0:  # in the log too, so that a killed run leaves its curve
            tqdm.write(f"eval at {rec['env_steps']} env steps, {wall:.0f} s: success "
                       f"{rec.get('success_rate', float('nan')):.2f}, return {rec.get('return_mean', float('nan')):.3f}, "
                       f"path ratio {rec.get('path_ratio_mean', float('nan')):.3f} ({config.eval_episodes} episodes)")
        return rec

    best_dir = run_dir / "best_policy" if run_dir is not None and config.keep_best and not multi_process else None
    best_score = kept_best_score(best_dir) if resume else None  # (a fresh run replaces a stale best)

    def keep_if_best(state, rec):
        nonlocal best_score
        if best_dir is not None:
            best_score = export_if_best(best_dir, best_score, state, rec, trainer)

    def save(state, wall):
        if run_dir is not None and not multi_process:
            ckpt.save_checkpoint(run_dir, state, config=config, env_info=env_info,
                                 include_replay=config.checkpoint_replay,
                                 keep=config.keep_checkpoints, wall_clock_s=wall)

    per_chunk = config.env_steps_per_chunk
    start_steps = int(state.env_steps)
    bar = tqdm(total=total, initial=start_steps, unit="step", disable=not progress or jax.process_index() > 0,
               dynamic_ncols=True, desc="train")
    recent = collections.deque(maxlen=10)  # (episodes, successes) of recent chunks
    last_eval = None
    try:
        while int(state.env_steps) < total:
            t0 = time.perf_counter()
            state, m = trainer.chunk(state)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            wall = wall_offset + time.perf_counter() - t_start
            rec = {"kind": "train", "wall_clock_s": wall, **_chunk_record(m, dt, per_chunk)}
            log(rec)
            recent.append((float(m["episodes"]), float(m.get("success_sum", 0.0))))
            eps = sum(e for e, _ in recent)
            succ = sum(s for _, s in recent) / eps if eps else float("nan")
            chunk_index = rec["env_steps"] // per_chunk
            if config.eval_every_chunks > 0 and chunk_index % config.eval_every_chunks == 0:
                last_eval = run_eval(state, wall)
                keep_if_best(state, last_eval)
            # success: of the (exploring) training episodes of the last 10 chunks; eval: the last evaluation's.
            bar.set_postfix(steps_s=f"{rec['env_steps_per_s']:.0f}", success=f"{succ:.2f}",
                            ret=f"{rec.get('episode_return', float('nan')):.2f}",
                            eval=f"{last_eval['success_rate']:.2f}" if last_eval and "success_rate" in last_eval else "-",
                            refresh=False)
            bar.update(rec["env_steps"] - bar.n)
            if config.checkpoint_every_chunks > 0 and chunk_index % config.checkpoint_every_chunks == 0:
                save(state, wall)
            if not time_box_allows_next_chunk(wall, dt, max_wall_clock_s):
                break
    finally:
        bar.close()

    wall = wall_offset + time.perf_counter() - t_start
    if last_eval is None or last_eval["env_steps"] != int(state.env_steps):
        last_eval = run_eval(state, wall)
        keep_if_best(state, last_eval)
    save(state, wall)
    rand = summarize_episodes(jax.device_get(
        trainer.evaluate(state.agent.params, state.obs_norm, config.eval_seed, random_policy=True)))
    summary = build_summary(last_eval, rand, config, env_info, int(state.env_steps),
                            int(state.grad_steps), wall)
    if best_dir is not None and best_score is not None:
        summary["best"] = _best_summary(trainer, state, best_dir, config.eval_seed + 1)
    log.close(summary)
    return TrainResult(state=state, trainer=trainer, run_dir=run_dir, summary=summary)


_BEST_KEYS = ("env_steps", "wall_clock_s", "success_rate", "return_mean", "path_ratio_mean", "length_mean")


def kept_best_score(best_dir: Optional[Path]) -> Optional[tuple]:
    """(success rate, return) of the evaluation kept in best_dir/best.json, or None."""
    if best_dir is None or not (best_dir / "best.json").exists():
        return None
    rec = json.loads((best_dir / "best.json").read_text())
    return rec["success_rate"], rec.get("return_mean", -math.inf)


def export_if_best(best_dir: Path, best_score: Optional[tuple], state: TrainState, rec: dict, trainer: Trainer,
                   env_info: Optional[dict] = None) -> Optional[tuple]:
    """`TrainConfig.keep_best`: exports `state`'s policy to best_dir, with best.json (the evaluation record
    `rec` and the observation statistics), when `rec` scores above `best_score` (success rate, then return;
    None: nothing kept yet). Returns the best score after `rec`. env_info: the env description the policy
    records (default: `describe_env(trainer.env)`; a population member passes its own)."""
    if "success_rate" not in rec:
        return best_score
    score = (rec["success_rate"], rec.get("return_mean", -math.inf))
    if best_score is not None and score <= best_score:
        return best_score
    from endojax.agents.policy import export_policy

    export_policy(state, best_dir, trainer=trainer, env_info=env_info)
    # (the statistics themselves, not the exported mean and std: a held-out evaluation of the
    # kept policy then runs exactly as it did when it was picked)
    norm = jax.device_get(state.obs_norm)
    stats = {f: np.asarray(getattr(norm, f)).tolist() for f in ("count", "mean", "m2")}
    (best_dir / "best.json").write_text(json.dumps({**rec, "obs_norm_state": stats}, indent=1))
    return score


def _best_summary(trainer: Trainer, state: TrainState, best_dir: Path, heldout_seed: int) -> dict:
    """The summary's "best" entry: the kept policy's selecting evaluation and, when it is not the final
    policy, it and the final policy on the held-out episodes of `heldout_seed`."""
    from endojax.agents.policy import load_policy

    rec = json.loads((best_dir / "best.json").read_text())
    out = {"policy_dir": str(best_dir), "selected_by": {k: rec[k] for k in _BEST_KEYS if k in rec}}
    if rec["env_steps"] == int(state.env_steps):
        out["is_final"] = True
        return out
    params = jax.device_get(state.agent.params)
    norm = jax.device_get(state.obs_norm)
    kept = load_policy(best_dir).params  # (checksums and shapes checked)
    cast = lambda new, old: np.asarray(new, np.asarray(old).dtype)  # noqa: E731 (the same compiled evaluate)
    best_params = {**params, "embedder": jax.tree.map(cast, kept["embedder"], params["embedder"]),
                   "policy": jax.tree.map(cast, kept["policy"], params["policy"])}
    best_norm = norm.replace(**{f: cast(v, getattr(norm, f)) for f, v in rec["obs_norm_state"].items()})
    on_heldout = lambda p, n: summarize_episodes(  # noqa: E731
        jax.device_get(trainer.evaluate(p, n, heldout_seed)))
    keys = _BEST_KEYS[2:]
    best_h, final_h = on_heldout(best_params, best_norm), on_heldout(params, norm)
    out.update(is_final=False, heldout_seed=heldout_seed,
               heldout={k: best_h[k] for k in keys if k in best_h},
               final_heldout={k: final_h[k] for k in keys if k in final_h})
    return out


def build_summary(trained: dict, random: dict, config: TrainConfig, env_info: dict,
                  env_steps: int, grad_steps: int, wall_clock_s: float) -> dict:
    """Trained (deterministic) vs uniform-random policy on the same evaluation seeds."""
    keys = [k for k in ("success_rate", "path_ratio_mean", "return_mean", "length_mean")
            if k in trained and k in random]
    comparison = {}
    for k in keys:
        better = trained[k] < random[k] if k == "length_mean" else trained[k] > random[k]
        comparison[k] = {"trained": trained[k], "random": random[k], "trained_better": bool(better)}
    return {
        "env": env_info,
        "algorithm": config.algorithm,
        "recurrent": config.recurrent,
        "env_steps": env_steps,
        "grad_steps": grad_steps,
        "wall_clock_s": wall_clock_s,
        "eval_seed": config.eval_seed,
        "eval_episodes": config.eval_episodes,
        "hardware": hardware_description(),
        "trained": {k: v for k, v in trained.items() if k != "kind"},
        "random": random,
        "comparison": comparison,
    }
