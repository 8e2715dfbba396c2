"""Guidewire-tip detector and image encoder for fluoroscopy frames (Flax), with the tracking rule.

Networks (all share one convolutional trunk, `ConvTrunk`, so a trained detector can initialise
the encoder):

* `ConvTrunk(channels)`: level 0 is one 3x3 conv at full resolution, every further level a stride-2
  3x3 conv and a 3x3 conv (ReLU); level i has stride 2**i. The input frame (B, H, W) in [0, 1] is centred and given two
  coordinate channels (CoordConv), so later layers know where in the field of view they are.
* `TipDetector(config)`: the trunk, a small U-Net decoder up to stride `2**heatmap_level`, and
  two heads: heatmap logits (B, h, w) and a confidence logit (B,). The tip position is the
  soft-argmax of the heatmap (the expected cell centre under its softmax), which is
  differentiable and sub-pixel; the confidence head sees the deepest features and the heatmap's
  peak statistics.
* `ImageEncoder(features)`: the trunk, a spatial softmax over its deepest map (one expected
  (x, y) keypoint per channel) joined with its global mean, then Dense -> LayerNorm -> tanh:
  `f_img` (..., features), for image observations.

Training (`train_step`, optax Adam): a cross-entropy of the heatmap's softmax against a Gaussian
around the true tip, a Huber loss on the soft-argmax position (pixels), both on frames whose tip is
in view, and a binary cross-entropy teaching the confidence to predict "the tip is in view and the
detection is within `conf_error_px` pixels" (the error is not differentiated through).

Tracking (`track`): a detection below the confidence threshold is ignored and the last valid
position is kept, as in the published perception module.

Plugging `f_img` into a policy (the trainer's choice, `docs/perception.md`):
  * frozen: pre-train the detector, copy its trunk into the encoder (`encoder_params_from_detector`)
    and keep the trunk fixed (stop_gradient); only the encoder's Dense/LayerNorm head (or nothing)
    trains, with the critic loss;
  * trained: the whole encoder trains with the critic loss and the actor sees stop_gradient(f_img),
    as the shared LSTM embedder already is in `endojax.agents.networks`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import serialization
from flax.training import train_state

from endojax.perception import fluoro
from endojax.perception.fluoro import FluoroConfig


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    """Tip detector sizes, loss weights and the frame geometry it reads.

    Attributes:
      channels: trunk widths per level (level i at stride 2**i).
      norm: GroupNorm after every trunk convolution.
      heatmap_level: the heatmap is at stride 2**heatmap_level (0 = full resolution).
      conf_hidden: hidden units of the confidence head.
      heatmap_sigma_px: std [input px] of the Gaussian heatmap target.
      conf_error_px: a detection within this error [px] counts as correct for the confidence target
        (2 px = 2.8 mm at the default 128 x 128 frame).
      w_heatmap, w_coord, w_conf: loss weights (heatmap cross-entropy, position Huber in pixels,
        confidence cross-entropy).
      learning_rate: Adam step size.
      fluoro: the frames' geometry (pixel spacing, centre), for pixel <-> mm.
    """

    channels: tuple[int, ...] = (16, 32, 64, 64)
    norm: bool = True
    heatmap_level: int = 1
    conf_hidden: int = 32
    heatmap_sigma_px: float = 1.5
    conf_error_px: float = 2.0
    w_heatmap: float = 1.0
    w_coord: float = 0.1
    w_conf: float = 0.5
    learning_rate: float = 1e-3
    fluoro: FluoroConfig = FluoroConfig()

    def __post_init__(self):
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not self.channels or min(self.channels) < 1:
            raise ValueError(f"DetectorConfig.channels={self.channels}: need at least one level, all >= 1")
        if not 0 <= self.heatmap_level < len(self.channels):
            raise ValueError(f"DetectorConfig.heatmap_level={self.heatmap_level}: must lie in "
                             f"[0, {len(self.channels) - 1}] (one of the trunk's levels)")
        div = 2 ** (len(self.channels) - 1)
        if self.fluoro.height_px % div or self.fluoro.width_px % div:
            raise ValueError(f"DetectorConfig: frame {self.fluoro.shape} must be divisible by {div} "
                             f"(2**(levels-1) for channels={self.channels}); change the size or the levels")

    @property
    def stride(self) -> int:
        return 2 ** self.heatmap_level


def _as_batch(image: jax.Array) -> tuple[jax.Array, tuple[int, ...]]:
    """(..., H, W) -> (B, H, W) and the leading shape."""
    if image.ndim < 2:
        raise ValueError(f"image must have shape (..., H, W), got {image.shape}")
    lead = image.shape[:-2]
    return image.reshape((-1,) + image.shape[-2:]), lead


def _groups(channels: int) -> int:
    """Largest group count <= 4 that divides `channels`."""
    return next(g for g in (4, 3, 2, 1) if channels % g == 0)


class ConvTrunk(nn.Module):
    """(B, H, W) frames -> list of feature maps, level i (B, H / 2**i, W / 2**i, channels[i])."""

    channels: Sequence[int]
    norm: bool = True

    @nn.compact
    def __call__(self, image: jax.Array) -> list[jax.Array]:
        b, h, w = image.shape
        rows = jnp.broadcast_to(jnp.linspace(-1.0, 1.0, h)[None, :, None], (b, h, w))
        cols = jnp.broadcast_to(jnp.linspace(-1.0, 1.0, w)[None, None, :], (b, h, w))
        x = jnp.stack([2.0 * image - 1.0, rows, cols], axis=-1)
        feats = []
        def act(y, name):
            # GroupNorm (stateless, batch-independent) shortens the initial plateau of heatmap training.
            return nn.relu(nn.GroupNorm(num_groups=_groups(y.shape[-1]), name=name)(y) if self.norm else y)

        for i, c in enumerate(self.channels):
            # Level 0 (full resolution, the costliest) gets one conv; deeper levels two.
            x = act(nn.Conv(c, (3, 3), strides=(1, 1) if i == 0 else (2, 2), name=f"down{i}")(x), f"norm_down{i}")
            if i > 0:
                x = act(nn.Conv(c, (3, 3), name=f"conv{i}")(x), f"norm_conv{i}")
            feats.append(x)
        return feats


class TipDetector(nn.Module):
    """(B, H, W) frames -> (heatmap logits (B, H/s, W/s), confidence logit (B,)), s = config.stride."""

    config: DetectorConfig

    @nn.compact
    def __call__(self, image: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.config
        feats = ConvTrunk(cfg.channels, cfg.norm, name="trunk")(image)
        x = feats[-1]
        for lvl in reversed(range(cfg.heatmap_level, len(feats) - 1)):
            x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # nearest-neighbour upsampling
            x = jnp.concatenate([x, feats[lvl]], axis=-1)
            x = nn.relu(nn.Conv(cfg.channels[lvl], (3, 3), name=f"up{lvl}")(x))
        logits = nn.Conv(1, (1, 1), name="heatmap")(x)[..., 0]
        flat = logits.reshape(logits.shape[0], -1)
        lse = jax.nn.logsumexp(flat, axis=-1)
        peak = jnp.max(flat, axis=-1) - lse  # log of the heatmap's peak probability
        pooled = jnp.concatenate([jnp.mean(feats[-1], axis=(1, 2)), jnp.max(feats[-1], axis=(1, 2)),
                                  peak[:, None]], axis=-1)
        hidden = nn.relu(nn.Dense(cfg.conf_hidden, name="conf_hidden")(pooled))
        conf_logit = nn.Dense(1, name="conf")(hidden)[:, 0]
        return logits, conf_logit


class ImageEncoder(nn.Module):
    """(..., H, W) frames -> f_img (..., features) in (-1, 1).

    Attributes:
      features: size of f_img.
      channels, norm: trunk widths and GroupNorm switch (use the detector's to initialise from it).
      freeze_trunk: stop gradients at the trunk's output, so that its parameters (e.g. copied from a
        trained detector by `encoder_params_from_detector`) get exactly zero gradient; the
        Dense/LayerNorm head still trains.
    """

    features: int = 64
    channels: Sequence[int] = (16, 32, 64, 64)
    norm: bool = True
    freeze_trunk: bool = False

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        x, lead = _as_batch(image)
        deep = ConvTrunk(tuple(self.channels), self.norm, name="trunk")(x)[-1]  # (B, h, w, C)
        if self.freeze_trunk:
            deep = jax.lax.stop_gradient(deep)
        b, h, w, c = deep.shape
        attn = jax.nn.softmax(deep.reshape(b, h * w, c), axis=1)  # spatial softmax per channel
        rows, cols = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
        kx = jnp.einsum("bpc,p->bc", attn, cols.reshape(-1))
        ky = jnp.einsum("bpc,p->bc", attn, rows.reshape(-1))
        z = jnp.concatenate([kx, ky, jnp.mean(deep, axis=(1, 2))], axis=-1)
        z = nn.Dense(self.features, name="proj")(z)
        z = jnp.tanh(nn.LayerNorm(name="norm")(z))
        return z.reshape(lead + (self.features,))


# ------------------------------------------------------------------ inference
def init_params(config: DetectorConfig, key: jax.Array) -> Any:
    """Detector parameters for frames of `config.fluoro.shape`."""
    return TipDetector(config).init(key, jnp.zeros((1,) + config.fluoro.shape, jnp.float32))["params"]


def soft_argmax(logits: jax.Array, stride: int) -> jax.Array:
    """(B, h, w) heatmap logits -> (B, 2) expected (col, row) in input pixels (cell centres)."""
    b, h, w = logits.shape
    p = jax.nn.softmax(logits.reshape(b, -1), axis=-1).reshape(b, h, w)
    offset = (stride - 1) / 2.0
    cols = jnp.arange(w, dtype=jnp.float32) * stride + offset
    rows = jnp.arange(h, dtype=jnp.float32) * stride + offset
    return jnp.stack([jnp.einsum("bhw,w->b", p, cols), jnp.einsum("bhw,h->b", p, rows)], axis=-1)


def detect_pixels(params: Any, image: jax.Array, config: DetectorConfig = DetectorConfig()
                  ) -> tuple[jax.Array, jax.Array]:
    """Frames (..., H, W) -> tip pixel (col, row) (..., 2) and confidence in [0, 1] (...)."""
    x, lead = _as_batch(image)
    if x.shape[-2:] != config.fluoro.shape:
        raise ValueError(f"frames are {x.shape[-2:]}, the detector was configured for {config.fluoro.shape}")
    logits, conf_logit = TipDetector(config).apply({"params": params}, x)
    pix = soft_argmax(logits, config.stride)
    return pix.reshape(lead + (2,)), jax.nn.sigmoid(conf_logit).reshape(lead)


def detect(params: Any, image: jax.Array, config: DetectorConfig = DetectorConfig()
           ) -> tuple[jax.Array, jax.Array]:
    """Frames (..., H, W) -> tip image-plane position (u, v) [mm] (..., 2) and confidence (...) in [0, 1].

    The position is in the C-arm frame of `anatomy.projection` (as `NavigationEnv`'s
    `info["tip_state"][:2]`); `config.fluoro` must be the renderer's geometry.
    """
    pix, conf = detect_pixels(params, image, config)
    return fluoro.pixel_to_uv(pix, config.fluoro), conf


def track(prev_pos: jax.Array, prev_valid: jax.Array, det_pos: jax.Array, conf: jax.Array,
          threshold: float | jax.Array) -> tuple[jax.Array, jax.Array]:
    """Temporal consistency: keep the last valid position while the detector is unsure.

    Args:
      prev_pos: (..., 2) last tracked position; prev_valid: (...) bool, whether it came from a
        confident detection; det_pos: (..., 2) this frame's detection; conf: (...) its confidence.
      threshold: confidence below which a detection is ignored.
    Returns:
      pos (..., 2): det_pos if conf >= threshold, else prev_pos (if there is no valid position
        yet, det_pos is the best guess and is used); valid (...): prev_valid | (conf >= threshold).
    """
    confident = conf >= threshold
    use_det = confident | ~jnp.asarray(prev_valid, bool)
    pos = jnp.where(use_det[..., None], det_pos, prev_pos)
    return pos, confident | jnp.asarray(prev_valid, bool)


def encoder_params_from_detector(encoder_params: Any, detector_params: Any) -> Any:
    """Encoder parameters with the trunk replaced by a trained detector's (same `channels`)."""
    enc_shapes = jax.tree_util.tree_map(jnp.shape, encoder_params["trunk"])
    det_shapes = jax.tree_util.tree_map(jnp.shape, detector_params["trunk"])
    if enc_shapes != det_shapes:
        raise ValueError("encoder and detector trunks differ: build ImageEncoder(channels=...) with the "
                         "detector's DetectorConfig.channels")
    return {**encoder_params, "trunk": detector_params["trunk"]}


# -------------------------------------------------------------- persistence
PARAMS_FILE = "params.msgpack"
CONFIG_FILE = "detector_config.json"


def config_to_dict(config: DetectorConfig) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(d: dict) -> DetectorConfig:
    d = dict(d)
    fl = dict(d.pop("fluoro"))
    fl["center_uv_mm"] = tuple(fl["center_uv_mm"])
    return DetectorConfig(**{**d, "channels": tuple(d["channels"]), "fluoro": FluoroConfig(**fl)})


def save_detector(directory: str | Path, params: Any, config: DetectorConfig) -> Path:
    """Writes params (msgpack) and the config (JSON) into `directory`; returns it."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    (out / PARAMS_FILE).write_bytes(serialization.to_bytes(jax.device_get(params)))
    (out / CONFIG_FILE).write_text(json.dumps(config_to_dict(config), indent=2))
    return out


def load_detector(directory: str | Path) -> tuple[Any, DetectorConfig]:
    """(params, config) saved by `save_detector`."""
    d = Path(directory)
    if not (d / PARAMS_FILE).exists() or not (d / CONFIG_FILE).exists():
        raise FileNotFoundError(f"{d} has no {PARAMS_FILE} + {CONFIG_FILE}; train one with "
                                "experiments/train_tip_detector.py")
    config = config_from_dict(json.loads((d / CONFIG_FILE).read_text()))
    params = jax.tree_util.tree_map(jnp.asarray, serialization.msgpack_restore((d / PARAMS_FILE).read_bytes()))
    expected = jax.eval_shape(lambda: init_params(config, jax.random.PRNGKey(0)))  # shapes only, no compile
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(expected) or any(
            a.shape != b.shape for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(expected))):
        raise ValueError(f"{d / PARAMS_FILE} does not match the detector built from {d / CONFIG_FILE} "
                         "(saved by another version of endojax.perception.detector?); retrain it")
    return params, config


# ------------------------------------------------------------------- training
def make_train_state(config: DetectorConfig, key: jax.Array,
                     tx: optax.GradientTransformation | None = None) -> train_state.TrainState:
    """Fresh parameters and an optimiser (default: Adam at `config.learning_rate`)."""
    return train_state.TrainState.create(apply_fn=TipDetector(config).apply, params=init_params(config, key),
                                         tx=tx if tx is not None else optax.adam(config.learning_rate))


def loss_fn(params: Any, images: jax.Array, tip_px: jax.Array, visible: jax.Array,
            config: DetectorConfig) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Detector loss on a batch.

    Args:
      images: (B, H, W) frames; tip_px: (B, 2) true tip (col, row) pixels; visible: (B,) tip in view.
    Returns:
      total loss, and metrics (loss parts, mean/median pixel error over visible frames).
    """
    logits, conf_logit = TipDetector(config).apply({"params": params}, images)
    b, h, w = logits.shape
    s = config.stride
    vis = visible.astype(jnp.float32)
    n_vis = jnp.maximum(jnp.sum(vis), 1.0)
    # Heatmap target: a normalised Gaussian around the tip, in cell coordinates.
    cell = (tip_px - (s - 1) / 2.0) / s
    sig = config.heatmap_sigma_px / s
    rr = jnp.arange(h, dtype=jnp.float32)[None, :, None] - cell[:, 1, None, None]
    cc = jnp.arange(w, dtype=jnp.float32)[None, None, :] - cell[:, 0, None, None]
    target = jnp.exp(-0.5 * (rr * rr + cc * cc) / (sig * sig)).reshape(b, -1)
    target = target / jnp.maximum(jnp.sum(target, axis=-1, keepdims=True), 1e-12)
    logp = jax.nn.log_softmax(logits.reshape(b, -1), axis=-1)
    ce = -jnp.sum(target * logp, axis=-1)
    pred = soft_argmax(logits, s)
    err_px = jnp.linalg.norm(pred - tip_px, axis=-1)
    huber = jnp.sum(optax.huber_loss(pred, tip_px, delta=1.0), axis=-1)
    correct = vis * (jax.lax.stop_gradient(err_px) < config.conf_error_px)
    bce = optax.sigmoid_binary_cross_entropy(conf_logit, correct)
    l_hm = jnp.sum(vis * ce) / n_vis
    l_xy = jnp.sum(vis * huber) / n_vis
    l_conf = jnp.mean(bce)
    total = config.w_heatmap * l_hm + config.w_coord * l_xy + config.w_conf * l_conf
    err_vis = jnp.where(visible, err_px, jnp.nan)
    metrics = {"loss": total, "loss_heatmap": l_hm, "loss_coord": l_xy, "loss_conf": l_conf,
               "err_px_mean": jnp.nanmean(err_vis), "err_px_median": jnp.nanmedian(err_vis)}
    return total, metrics


def train_step(state: train_state.TrainState, images: jax.Array, tip_px: jax.Array, visible: jax.Array,
               config: DetectorConfig) -> tuple[train_state.TrainState, dict[str, jax.Array]]:
    """One Adam step on a batch (see `loss_fn`); jit with `config` static."""
    grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, images, tip_px, visible, config)
    return state.apply_gradients(grads=grads), metrics


# --------------------------------------------------------------- training data
def synthetic_batch(key: jax.Array, bank: Any, lumens: jax.Array, rot: jax.Array, fluoro_config: FluoroConfig,
                    wire_config: Any, batch_size: int, target_ids: jax.Array | None = None
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """A batch of labelled frames: random anatomies of a bank, random targets, random wire shapes.

    Args:
      bank: stacked anatomies (`arch.make_bank`), N of them; lumens: (N, H, W) from `fluoro.lumen_bank`
        for the same `rot` (3, 3) and `fluoro_config`; wire_config: `wire_shapes.WireShapeConfig`.
      target_ids: (T,) target indices to draw from (default: all of the bank's targets).
    Returns:
      images (B, H, W), tip_px (B, 2) true tip pixel (col, row), visible (B,) bool tip inside the frame.
    """
    from endojax.anatomy import vessel
    from endojax.perception import wire_shapes

    n = lumens.shape[0]
    if target_ids is None:
        target_ids = jnp.arange(bank.target_pos_mm.shape[1])

    def one(k):
        k_a, k_t, k_w, k_r = jax.random.split(k, 4)
        i = jax.random.randint(k_a, (), 0, n)
        t = target_ids[jax.random.randint(k_t, (), 0, target_ids.shape[0])]
        wire = wire_shapes.sample_wire(vessel.index_tree(bank, i), t, k_w, wire_config)
        image = fluoro.render_with_lumen(lumens[i], wire, rot, fluoro_config, k_r)
        tip = fluoro.pixel_of(wire[-1], rot, fluoro_config)
        return image, tip, fluoro.in_frame(tip, fluoro_config)

    return jax.vmap(one)(jax.random.split(key, batch_size))
