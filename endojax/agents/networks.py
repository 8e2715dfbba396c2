"""Actor-critic networks: a shared LSTM embedder feeding a policy head and Q heads (Flax).

Layout of the parameters (a dict, so that each loss can take the part it trains):

    params = {"embedder": ..., "policy": ..., "q": ...}

* `embedder`: an LSTM over the (normalised) observation stream, `z_t = h_t` of size
  `lstm_hidden` (700 in the published configuration). It is shared by the policy and
  the critics; it is trained by the critic loss only (the actor sees `stop_gradient(z)`),
  the usual choice for shared encoders in off-policy actor-critics. With
  `recurrent=False` it is the identity (`z_t = obs_t`) and its carry is a dummy (size 1),
  giving the plain-MLP variant.
* `policy`: MLP (3 x 400 ReLU by default). Gaussian head -> `(mean, log_std)`, log-std
  clipped to `[log_std_min, log_std_max]`, actions `tanh(mean + std * eps)` in [-1, 1];
  or a deterministic head `tanh(MLP(z))` (DDPG).
* `q`: `num_critics` independent MLPs (3 x 400 ReLU) on `concat(z, a)` -> `(..., num_critics)`.

Image observations (`NetworkConfig.image_shape = (H, W)`): the flat observation is
`[state (S,), frame (H * W,)]`, the frame a fluoroscopy image in [0, 1] flattened row-major
(as `endojax.env.image_obs` builds it). The embedder then starts with an image encoder
(`endojax.perception.detector.ImageEncoder`): `x_t = [state_t, f_img(frame_t)]` of size
`S + image_features` feeds the LSTM (or is z itself without it), and its parameters are
`{"image": encoder, "lstm": LSTM ({} if not recurrent)}`. Being part of the embedder, the
encoder is trained by the critic loss only and the actor sees `stop_gradient(z)`; with
`image_trunk_frozen` its convolutional trunk gets no gradient (a pre-trained detector's, see
`endojax.agents.train.TrainConfig.image_encoder`) and only its Dense/LayerNorm head trains.
Over a sequence the encoder runs once on all `B * T` frames, outside the LSTM's time scan.

The LSTM carry is `(c, h)`, each `(..., lstm_hidden)`. The carry is reset to zeros
before an observation that starts an episode (`is_first`), in acting and in training
alike, so a sequence crossing an episode boundary behaves exactly like a fresh episode
after the boundary.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Carry = tuple[jax.Array, jax.Array]


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the actor-critic networks.

    Attributes:
      observation_size: length of the flat observation vector.
      action_size: length of the action vector (actions live in [-1, 1]).
      recurrent: use the shared LSTM embedder (else plain MLPs on the observation).
      lstm_hidden: LSTM hidden size = embedding size (published: 700).
      hidden_layers: hidden layer sizes of the policy and Q MLPs (published: 3 x 400).
      num_critics: number of Q heads (2 for clipped double-Q).
      policy_kind: "gaussian" (SAC) or "deterministic" (DDPG).
      log_std_min / log_std_max: clip range of the Gaussian log standard deviation.
      image_shape: (H, W) if the last H * W observation entries are a frame (see the module
        docstring), else None (a state-only observation).
      image_features: size of f_img; image_channels: the encoder trunk's widths per level;
      image_norm: GroupNorm in the trunk; image_trunk_frozen: no gradient into the trunk.
    """

    observation_size: int
    action_size: int
    recurrent: bool = True
    lstm_hidden: int = 700
    hidden_layers: tuple[int, ...] = (400, 400, 400)
    num_critics: int = 2
    policy_kind: str = "gaussian"
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    image_shape: Optional[tuple[int, int]] = None
    image_features: int = 64
    image_channels: tuple[int, ...] = (16, 32, 64, 64)
    image_norm: bool = True
    image_trunk_frozen: bool = False

    def __post_init__(self):
        object.__setattr__(self, "image_channels", tuple(int(c) for c in self.image_channels))
        if self.image_shape is not None:
            shape = tuple(int(n) for n in self.image_shape)
            object.__setattr__(self, "image_shape", shape)
            if len(shape) != 2 or min(shape) < 1 or self.image_features < 1 or not self.image_channels:
                raise ValueError(
                    f"NetworkConfig: image_shape={self.image_shape} must be (H, W) >= 1, with "
                    f"image_features ({self.image_features}) >= 1 and image_channels non-empty."
                )
            if shape[0] * shape[1] >= self.observation_size:
                raise ValueError(
                    f"NetworkConfig: observation_size {self.observation_size} must exceed the frame's "
                    f"{shape[0]} x {shape[1]} entries (the observation is [state, frame])."
                )
        if self.observation_size < 1 or self.action_size < 1:
            raise ValueError(
                f"NetworkConfig: observation_size ({self.observation_size}) and action_size "
                f"({self.action_size}) must be >= 1."
            )
        if self.policy_kind not in ("gaussian", "deterministic"):
            raise ValueError(
                f"NetworkConfig.policy_kind must be 'gaussian' or 'deterministic', "
                f"got {self.policy_kind!r}."
            )
        if self.recurrent and self.lstm_hidden < 1:
            raise ValueError("NetworkConfig.lstm_hidden must be >= 1 when recurrent=True.")
        if self.num_critics < 1:
            raise ValueError("NetworkConfig.num_critics must be >= 1.")
        object.__setattr__(self, "hidden_layers", tuple(int(h) for h in self.hidden_layers))

    @property
    def image_size(self) -> int:
        """Entries of the flattened frame at the end of the observation (0: no image)."""
        return 0 if self.image_shape is None else self.image_shape[0] * self.image_shape[1]

    @property
    def state_size(self) -> int:
        """Entries of the observation before the frame (all of it without an image)."""
        return self.observation_size - self.image_size

    @property
    def input_size(self) -> int:
        """Size of the LSTM's input x_t: the observation, its frame replaced by f_img."""
        return self.state_size + (self.image_features if self.image_shape is not None else 0)

    @property
    def embedding_size(self) -> int:
        return self.lstm_hidden if self.recurrent else self.input_size

    @property
    def carry_size(self) -> int:
        # The plain-MLP variant keeps a dummy carry so that every code path is the same.
        return self.lstm_hidden if self.recurrent else 1

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden_layers"] = list(self.hidden_layers)
        d["image_channels"] = list(self.image_channels)
        if self.image_shape is not None:
            d["image_shape"] = list(self.image_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"NetworkConfig: unknown fields {sorted(unknown)}.")
        d = dict(d)
        d["hidden_layers"] = tuple(d.get("hidden_layers", (400, 400, 400)))
        if d.get("image_shape") is not None:
            d["image_shape"] = tuple(d["image_shape"])
        return cls(**d)


class MLP(nn.Module):
    """ReLU MLP; the last layer is linear."""

    layer_sizes: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.layer_sizes):
            x = nn.Dense(size, name=f"dense_{i}")(x)
            if i < len(self.layer_sizes) - 1:
                x = nn.relu(x)
        return x


class LSTMEmbedder(nn.Module):
    """One LSTM step: `(carry, obs (..., D)) -> (carry, z (..., H))`."""

    hidden: int

    @nn.compact
    def __call__(self, carry: Carry, obs: jax.Array) -> tuple[Carry, jax.Array]:
        return nn.OptimizedLSTMCell(self.hidden, name="lstm")(carry, obs)


class GaussianPolicyHead(nn.Module):
    """`z (..., Z) -> (mean, log_std)`, each `(..., A)`, log-std clipped."""

    hidden_layers: Sequence[int]
    action_size: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP((*self.hidden_layers, 2 * self.action_size), name="mlp")(z)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class DeterministicPolicyHead(nn.Module):
    """`z (..., Z) -> tanh(MLP(z)) (..., A)`."""

    hidden_layers: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        return jnp.tanh(MLP((*self.hidden_layers, self.action_size), name="mlp")(z))


class QHeads(nn.Module):
    """`(z (..., Z), a (..., A)) -> Q (..., num_critics)`, independent MLPs."""

    hidden_layers: Sequence[int]
    num_critics: int

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([z, action], axis=-1)
        qs = [
            MLP((*self.hidden_layers, 1), name=f"critic_{i}")(x)[..., 0]
            for i in range(self.num_critics)
        ]
        return jnp.stack(qs, axis=-1)


def squashed_gaussian(
    mean: jax.Array, log_std: jax.Array, noise: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample and its log-density.

    Args:
      mean, log_std, noise: (..., A); `noise` is standard normal.
    Returns:
      action (..., A) = tanh(mean + exp(log_std) * noise) and log_prob (...,), the
      density of the squashed action (change of variables through tanh).
    """
    std = jnp.exp(log_std)
    u = mean + std * noise
    gauss_logp = -0.5 * noise**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    log_det = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gauss_logp - log_det, axis=-1)


@dataclasses.dataclass(frozen=True)
class ActorCriticNetworks:
    """Pure functions over the parameter dict described in the module docstring."""

    config: NetworkConfig

    # --- modules ------------------------------------------------------------------
    @property
    def _embedder(self) -> LSTMEmbedder:
        return LSTMEmbedder(self.config.lstm_hidden)

    @property
    def _policy(self) -> nn.Module:
        c = self.config
        if c.policy_kind == "gaussian":
            return GaussianPolicyHead(c.hidden_layers, c.action_size, c.log_std_min, c.log_std_max)
        return DeterministicPolicyHead(c.hidden_layers, c.action_size)

    @property
    def _q(self) -> QHeads:
        return QHeads(self.config.hidden_layers, self.config.num_critics)

    @property
    def _encoder(self) -> nn.Module:
        from endojax.perception.detector import ImageEncoder  # (only image observations need it)

        c = self.config
        return ImageEncoder(c.image_features, c.image_channels, c.image_norm, freeze_trunk=c.image_trunk_frozen)

    # --- construction ---------------------------------------------------------------
    def init(self, key: jax.Array) -> dict:
        """Fresh parameters `{"embedder", "policy", "q"}` (embedder `{}` if not recurrent)."""
        c = self.config
        k_emb, k_pi, k_q = jax.random.split(key, 3)
        x = jnp.zeros((1, c.input_size))
        z = jnp.zeros((1, c.embedding_size))
        a = jnp.zeros((1, c.action_size))
        emb = (
            self._embedder.init(k_emb, self.initial_carry((1,)), x) if c.recurrent else {}
        )
        if c.image_shape is not None:
            k_img = jax.random.fold_in(k_emb, 1)
            emb = {"image": self._encoder.init(k_img, jnp.zeros((1, *c.image_shape))), "lstm": emb}
        return {
            "embedder": emb,
            "policy": self._policy.init(k_pi, z),
            "q": self._q.init(k_q, z, a),
        }

    def initial_carry(self, batch_shape: tuple[int, ...] = ()) -> Carry:
        """Zero carry `(c, h)`, each `(*batch_shape, carry_size)`."""
        zeros = jnp.zeros((*batch_shape, self.config.carry_size), jnp.float32)
        return (zeros, zeros)

    # --- embedder -------------------------------------------------------------------
    def features(self, emb_params, obs: jax.Array) -> jax.Array:
        """The LSTM's input: obs (..., D) -> (..., input_size); the frame (if any) -> f_img."""
        c = self.config
        if c.image_shape is None:
            return obs
        state, frame = obs[..., : c.state_size], obs[..., c.state_size :]
        frame = frame.reshape(*obs.shape[:-1], *c.image_shape)
        return jnp.concatenate([state, self._encoder.apply(emb_params["image"], frame)], axis=-1)

    def _lstm_params(self, emb_params):
        return emb_params["lstm"] if self.config.image_shape is not None else emb_params

    def _step_features(self, emb_params, carry: Carry, x: jax.Array, is_first: jax.Array):
        """embed_step on features x (B, input_size) already computed."""
        keep = 1.0 - is_first.astype(jnp.float32)[..., None]
        carry = jax.tree.map(lambda c: c * keep, carry)
        if not self.config.recurrent:
            return carry, x
        return self._embedder.apply(self._lstm_params(emb_params), carry, x)

    def embed_step(
        self, emb_params, carry: Carry, obs: jax.Array, is_first: jax.Array
    ) -> tuple[Carry, jax.Array]:
        """One step. obs (B, D), is_first (B,) -> carry, z (B, Z). Resets carry on is_first."""
        return self._step_features(emb_params, carry, self.features(emb_params, obs), is_first)

    def embed_sequence(
        self, emb_params, carry: Carry, obs: jax.Array, is_first: jax.Array
    ) -> tuple[jax.Array, Carry]:
        """Unroll over time.

        Args:
          carry: (B, H) each, the carry before `obs[:, 0]`.
          obs: (B, T, D); is_first: (B, T).
        Returns:
          z (B, T, Z) and the carries after each step, (B, T, H) each.
        """

        def step(c, xs):
            x, f = xs
            c, z = self._step_features(emb_params, c, x, f)
            return c, (z, c)

        # The image encoder (if any) runs once on all B * T frames, outside the time scan: one
        # large batched convolution, rather than T small ones (XLA:CPU is also ~20x slower on
        # convolutions inside a scan body, docs/perception.md).
        x = self.features(emb_params, obs)
        xs = (jnp.swapaxes(x, 0, 1), jnp.swapaxes(is_first, 0, 1))
        _, (z, carries) = jax.lax.scan(step, carry, xs)
        swap = lambda x: jnp.swapaxes(x, 0, 1)
        return swap(z), jax.tree.map(swap, carries)

    def embed_next(self, emb_params, carries: Carry, next_obs: jax.Array) -> jax.Array:
        """Embedding of the successor observations.

        `next_obs[:, t]` continues the episode of `obs[:, t]` (it is the true successor,
        also at episode ends), so it is fed to the carry after step t, without reset.
        Args: carries (B, T, H) each; next_obs (B, T, D). Returns (B, T, Z).
        """
        x = self.features(emb_params, next_obs)
        if not self.config.recurrent:
            return x
        _, z = self._embedder.apply(self._lstm_params(emb_params), carries, x)
        return z

    # --- heads ----------------------------------------------------------------------
    def policy_outputs(self, policy_params, z: jax.Array):
        """Gaussian: `(mean, log_std)`; deterministic: the action (..., A)."""
        return self._policy.apply(policy_params, z)

    def sample_action(
        self, policy_params, z: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Gaussian policy sample: action (..., A), log_prob (...,)."""
        mean, log_std = self.policy_outputs(policy_params, z)
        return squashed_gaussian(mean, log_std, jax.random.normal(key, mean.shape))

    def deterministic_action(self, policy_params, z: jax.Array) -> jax.Array:
        """Evaluation action: tanh(mean) (Gaussian) or the actor's output (deterministic)."""
        out = self.policy_outputs(policy_params, z)
        if self.config.policy_kind == "gaussian":
            return jnp.tanh(out[0])
        return out

    def q_values(self, q_params, z: jax.Array, action: jax.Array) -> jax.Array:
        """(..., Z), (..., A) -> (..., num_critics)."""
        return self._q.apply(q_params, z, action)
