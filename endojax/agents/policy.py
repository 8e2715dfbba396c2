"""Self-contained policy folders: `export_policy` writes one, `load_policy` runs it.

A policy folder holds

    policy.json       format version, endojax version, algorithm, network config,
                      observation and action sizes, observation normalisation,
                      action limits, carry shape, provenance (env, env steps) and the
                      SHA-256 of the parameter file.
    params.msgpack    flax msgpack serialisation of
                      {"embedder": ..., "policy": ..., "obs_norm": {"mean", "std"}}.

`load_policy(folder)` needs only this folder (no checkpoint, no environment, no
training code's state) and returns a `Policy` with a jitted
`act(obs, carry) -> (action, carry)`: deterministic (tanh of the Gaussian mean, or the
DDPG actor) unless loaded with `deterministic=False`, in which case `act` also takes a
PRNG key. Call `initial_carry()` at the start of every episode. Actions are in
[-1, 1]^action_size; the environment rescales them to physical limits (recorded in
`action_limits` when known).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Optional

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from endojax.agents.networks import ActorCriticNetworks, Carry, NetworkConfig
from endojax.agents.normalization import ObsNormState

POLICY_FORMAT_VERSION = 1
_PARAMS_FILE = "params.msgpack"
_CONFIG_FILE = "policy.json"


class PolicyLoadError(RuntimeError):
    """A policy folder is missing, corrupt, of another version or of mismatched shapes."""


def _version() -> str:
    from endojax.agents.checkpoint import _version as v

    return v()


def _major_minor(v: str) -> tuple[str, ...]:
    return tuple(v.split(".")[:2])


def _template(net_cfg: NetworkConfig) -> dict:
    """Parameter structure and shapes (ShapeDtypeStructs: nothing is computed)."""
    params = jax.eval_shape(ActorCriticNetworks(net_cfg).init, jax.random.PRNGKey(0))
    D = net_cfg.observation_size
    return {
        "embedder": params["embedder"],
        "policy": params["policy"],
        "obs_norm": {"mean": np.zeros((D,), np.float32), "std": np.ones((D,), np.float32)},
    }


def _policy_payload_from_checkpoint(path: Path) -> tuple[dict, dict, dict]:
    """(payload, network config dict, provenance) from a checkpoint directory."""
    from endojax.agents import checkpoint as ckpt
    from endojax.agents.train import TrainConfig

    manifest = ckpt.read_manifest(path)
    cfg = TrainConfig.from_dict(manifest["train_config"])
    env = manifest["env"]
    net_cfg = cfg.network_config(env["observation_size"], env["action_size"])
    values, _ = ckpt.restore_leaves(path, (".agent.params", ".obs_norm"))
    template = _template(net_cfg)
    payload = {}
    for part in ("embedder", "policy"):
        flat, treedef = jax.tree_util.tree_flatten_with_path(template[part])
        leaves = []
        for p, leaf in flat:
            key = f".agent.params['{part}']" + jax.tree_util.keystr(p)
            if key not in values:
                raise PolicyLoadError(f"Checkpoint {path} has no parameter {key}.")
            leaves.append(values[key])
        payload[part] = jax.tree_util.tree_unflatten(treedef, leaves)
    # the same arithmetic as at training time (ObsNormState.std), so exports agree bit for bit
    norm = ObsNormState(count=jnp.asarray(values[".obs_norm.count"]),
                        mean=jnp.asarray(values[".obs_norm.mean"]), m2=jnp.asarray(values[".obs_norm.m2"]))
    payload["obs_norm"] = {"mean": np.asarray(norm.mean, np.float32), "std": np.asarray(norm.std, np.float32)}
    provenance = {"checkpoint": str(path), "env": env, "env_steps": manifest["env_steps"],
                  "algorithm": cfg.algorithm, "normalize_observations": cfg.normalize_observations}
    return payload, net_cfg.to_dict(), provenance


def export_policy(
    source,
    out_dir: str | Path,
    *,
    trainer=None,
    action_limits: Optional[dict] = None,
    env_info: Optional[dict] = None,
) -> Path:
    """Write a policy folder to `out_dir` and return its path.

    Args:
      source: a run directory (its latest checkpoint is used), a checkpoint directory,
        or a TrainState (then `trainer`, the `make_train` result it came from, is needed
        for the network configuration).
      out_dir: folder to create (existing policy files in it are overwritten).
      action_limits: optional physical meaning of the [-1, 1] actions, e.g.
        {"v_insert_mm_s": 35.0, "omega_rad_s": 3.14}; recorded as is. By default the
        environment's `action_limits` (physical scale of a unit action), if it has one.
      env_info: with a TrainState, the env description to record (`agents.train.describe_env`;
        default that of `trainer.env`: a population member trained on a variant passes its own).
    """
    from endojax.agents import checkpoint as ckpt

    if isinstance(source, (str, Path)):
        src = Path(source)
        if not (src / "manifest.json").exists():
            latest = ckpt.latest_checkpoint(src)
            if latest is None:
                raise FileNotFoundError(
                    f"export_policy: {src} is neither a checkpoint directory (manifest.json) "
                    f"nor a run directory with checkpoints/."
                )
            src = latest
        payload, net_dict, provenance = _policy_payload_from_checkpoint(src)
    else:
        if trainer is None:
            raise ValueError("export_policy(state, ...) needs trainer= (the make_train result).")
        state = jax.device_get(source)
        params = state.agent.params
        norm = state.obs_norm
        payload = {"embedder": params["embedder"], "policy": params["policy"],
                   "obs_norm": {"mean": np.asarray(norm.mean, np.float32),
                                "std": np.asarray(norm.std, np.float32)}}
        from endojax.agents.train import describe_env

        net_dict = trainer.network_config.to_dict()
        provenance = {"env": env_info if env_info is not None else describe_env(trainer.env),
                      "env_steps": int(state.env_steps), "algorithm": trainer.config.algorithm,
                      "normalize_observations": trainer.config.normalize_observations}
    if action_limits is None and "action_limits" in provenance["env"]:
        action_limits = {"unit_action_scale": provenance["env"]["action_limits"]}
    payload = jax.tree.map(lambda x: np.asarray(x, np.float32), payload)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    blob = flax.serialization.msgpack_serialize(payload)
    (out / _PARAMS_FILE).write_bytes(blob)
    A = net_dict["action_size"]
    meta = {
        "format": "endojax-policy",
        "format_version": POLICY_FORMAT_VERSION,
        "endojax_version": _version(),
        "algorithm": provenance["algorithm"],
        "network": net_dict,
        "observation_size": net_dict["observation_size"],
        "action_size": A,
        "carry_shape": [NetworkConfig.from_dict(net_dict).carry_size],
        "observation_normalization": {
            "enabled": bool(provenance["normalize_observations"]),
            "clip": 10.0,
            "mean": payload["obs_norm"]["mean"].tolist(),
            "std": payload["obs_norm"]["std"].tolist(),
        },
        "action_limits": {"low": [-1.0] * A, "high": [1.0] * A,
                          "physical": action_limits or {},
                          "note": "actions are in [-1, 1]; the environment rescales them"},
        "deterministic_action": "tanh(mean)" if net_dict["policy_kind"] == "gaussian" else "actor",
        "provenance": provenance,
        "params_file": _PARAMS_FILE,
        "params_sha256": hashlib.sha256(blob).hexdigest(),
    }
    (out / _CONFIG_FILE).write_text(json.dumps(meta, indent=2))
    return out


class Policy:
    """A loaded policy. `act(obs, carry[, key]) -> (action, carry)`, jitted.

    obs: (D,) or (B, D). carry: from `initial_carry()` / `initial_carry(B)`.
    action: (A,) or (B, A) in [-1, 1].
    """

    def __init__(self, meta: dict, payload: dict, deterministic: bool):
        self.meta = meta
        self.network_config = NetworkConfig.from_dict(meta["network"])
        self.deterministic = deterministic
        self.observation_size = self.network_config.observation_size
        self.action_size = self.network_config.action_size
        self._networks = ActorCriticNetworks(self.network_config)
        norm = meta["observation_normalization"]
        self._normalize = bool(norm["enabled"])
        self._clip = float(norm.get("clip", 10.0))
        self._params = jax.tree.map(jnp.asarray, payload)
        self._act = jax.jit(self._act_impl)

    @property
    def params(self) -> dict:
        """{"embedder", "policy", "obs_norm": {"mean", "std"}}: the exported arrays."""
        return self._params

    def initial_carry(self, batch_size: Optional[int] = None) -> Carry:
        return self._networks.initial_carry(() if batch_size is None else (batch_size,))

    def _act_impl(self, params, obs, carry, key):
        net = self._networks
        if self._normalize:
            n = params["obs_norm"]
            obs = jnp.clip((obs - n["mean"]) / n["std"], -self._clip, self._clip)
        is_first = jnp.zeros(obs.shape[:-1], jnp.float32)
        carry, z = net.embed_step(params["embedder"], carry, obs, is_first)
        if self.deterministic:
            action = net.deterministic_action(params["policy"], z)
        else:
            action = net.sample_action(params["policy"], z, key)[0]
        return action, carry

    def act(self, obs, carry: Carry, key: Optional[jax.Array] = None):
        obs = jnp.asarray(obs, jnp.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.observation_size:
            raise ValueError(
                f"Policy.act: observation of shape {tuple(obs.shape)}; this policy expects "
                f"({self.observation_size},) or (batch, {self.observation_size})."
            )
        want = (*obs.shape[:-1], self.network_config.carry_size)
        if any(tuple(c.shape) != want for c in carry):
            raise ValueError(
                f"Policy.act: carry shapes {[tuple(c.shape) for c in carry]} do not match "
                f"the observation batch; expected two arrays of shape {want} "
                "(use initial_carry(batch_size))."
            )
        if not self.deterministic and key is None:
            raise ValueError("Policy.act: a stochastic policy (deterministic=False) needs key=.")
        if key is None:
            key = jax.random.PRNGKey(0)
        return self._act(self._params, obs, carry, key)

    __call__ = act


def load_policy(path: str | Path, *, deterministic: bool = True, check_version: bool = True) -> Policy:
    """Load a policy folder written by `export_policy`.

    Raises PolicyLoadError if files are missing or corrupt, if the folder's format
    version is unknown, if it was written by an endojax of another major.minor version
    (pass check_version=False to try anyway), or if a parameter's shape does not match
    the network configuration in policy.json.
    """
    path = Path(path)
    cfg_file, params_file = path / _CONFIG_FILE, path / _PARAMS_FILE
    for f in (cfg_file, params_file):
        if not f.exists():
            raise PolicyLoadError(f"load_policy: {f} is missing; is {path} a policy folder from export_policy?")
    try:
        meta = json.loads(cfg_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyLoadError(f"load_policy: {cfg_file} is not valid JSON ({e}).") from e
    if meta.get("format") != "endojax-policy" or meta.get("format_version") != POLICY_FORMAT_VERSION:
        raise PolicyLoadError(
            f"load_policy: {cfg_file} has format {meta.get('format')!r} version "
            f"{meta.get('format_version')!r}; this endojax reads endojax-policy version "
            f"{POLICY_FORMAT_VERSION}."
        )
    here = _version()
    if check_version and _major_minor(meta.get("endojax_version", "")) != _major_minor(here):
        raise PolicyLoadError(
            f"load_policy: {path} was exported by endojax {meta.get('endojax_version')}, this is "
            f"endojax {here} (major.minor differ). Re-export it with this version, or pass "
            "check_version=False to load it anyway."
        )
    blob = params_file.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("params_sha256"):
        raise PolicyLoadError(f"load_policy: {params_file} does not match the checksum in {cfg_file} (corrupt).")
    try:
        net_cfg = NetworkConfig.from_dict(meta["network"])
    except (KeyError, TypeError, ValueError) as e:
        raise PolicyLoadError(f"load_policy: bad network config in {cfg_file}: {e}") from e
    try:
        raw = flax.serialization.msgpack_restore(blob)
    except Exception as e:
        raise PolicyLoadError(f"load_policy: {params_file} cannot be decoded ({e}).") from e
    template = _template(net_cfg)
    t_flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    r_flat = dict(
        (jax.tree_util.keystr(p), v) for p, v in jax.tree_util.tree_flatten_with_path(raw)[0]
    )
    leaves = []
    for p, t in t_flat:
        k = jax.tree_util.keystr(p)
        if k not in r_flat:
            raise PolicyLoadError(f"load_policy: {params_file} lacks parameter {k} required by the network in {cfg_file}.")
        v = np.asarray(r_flat[k])
        if v.shape != tuple(np.shape(t)):
            raise PolicyLoadError(
                f"load_policy: parameter {k} in {params_file} has shape {v.shape}, but the "
                f"network config in {cfg_file} needs {tuple(np.shape(t))}."
            )
        leaves.append(v)
    extra = sorted(set(r_flat) - {jax.tree_util.keystr(p) for p, _ in t_flat})
    if extra:
        raise PolicyLoadError(f"load_policy: {params_file} has parameters not in the network config: {extra[:5]}.")
    payload = jax.tree_util.tree_unflatten(treedef, leaves)
    return Policy(meta, payload, deterministic)
