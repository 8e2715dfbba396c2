"""Checkpoints of the whole training state (orbax), with integrity and compatibility checks.

Layout of one checkpoint, `run_dir/checkpoints/ckpt_<env_steps:012d>/`:

    manifest.json   format version, endojax version, TrainConfig, env sizes, counters,
                    the list of leaves (pytree path, shape, dtype, item) and the SHA-256
                    of every file below; written last, so a checkpoint without it is
                    incomplete (an interrupted save) and is refused.
    state/          orbax item: every leaf of the TrainState except the replay buffer
                    (parameters, optimiser states, PRNG keys, counters, env and
                    collector state, observation statistics).
    replay/         orbax item: the replay buffer (absent with include_replay=False).

Resume semantics: with the replay the restored state equals the saved one leaf for
leaf, so training continues exactly as if never interrupted (bit-identical on CPU).
Without it, the buffer restarts empty (the same shape) and updates resume once it
holds sequences again; the run then diverges from the uninterrupted one (approximate).

The TrainState is stored as a flat list of leaves (keys `leaf_00000`, ...), so any
pytree (Brax State, MJX Data, optax states) round-trips without custom handlers, and a
mismatch can be reported by its readable path (e.g. `.agent.params['q']...`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

CHECKPOINT_FORMAT_VERSION = 1
_PREFIX = "ckpt_"
_REPLAY_PATH = ".replay"
# TrainConfig fields that change array shapes or the meaning of stored arrays.
_STRUCTURAL_FIELDS = (
    "algorithm", "recurrent", "lstm_hidden", "hidden_layers", "num_critics", "num_envs",
    "unroll_length", "burn_in", "episode_length", "replay_capacity_episodes",
    "normalize_observations",
)

# Fields that may change between a run and its resumption without affecting the result.
_BOOKKEEPING_FIELDS = (
    "total_env_steps", "eval_every_chunks", "eval_episodes", "eval_seed",
    "checkpoint_every_chunks", "keep_checkpoints", "checkpoint_replay", "keep_best",
)


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, corrupt or incompatible."""


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("endojax")
    except Exception:  # not installed: fall back to the package attribute
        import endojax

        return getattr(endojax, "__version__", "unknown")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _file_hashes(root: Path, items: list[str]) -> dict:
    out = {}
    for item in items:
        for p in sorted((root / item).rglob("*")):
            if p.is_file():
                out[str(p.relative_to(root))] = {"sha256": _sha256(p), "bytes": p.stat().st_size}
    return out


def _flatten(state) -> tuple[list[str], list[Any], Any]:
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(state)
    paths = [jax.tree_util.keystr(p) for p, _ in leaves_with_path]
    return paths, [x for _, x in leaves_with_path], treedef


def _spec(x) -> tuple[list[int], str]:
    x = np.asarray(x) if not hasattr(x, "shape") else x
    return [int(d) for d in x.shape], str(np.dtype(x.dtype))


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoints (with a manifest) of a run, oldest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    cks = [p for p in d.iterdir() if p.is_dir() and p.name.startswith(_PREFIX)
           and not p.name.endswith(".tmp") and (p / "manifest.json").exists()]
    return sorted(cks, key=lambda p: p.name)


def latest_checkpoint(run_dir: str | Path) -> Optional[Path]:
    cks = list_checkpoints(run_dir)
    return cks[-1] if cks else None


def save_checkpoint(
    run_dir: str | Path,
    state,
    *,
    config,
    env_info: dict,
    include_replay: bool = True,
    keep: int = 3,
    wall_clock_s: float = 0.0,
) -> Path:
    """Save `state` (a TrainState) to `run_dir/checkpoints/ckpt_<env_steps>`; keep the newest `keep`."""
    import orbax.checkpoint as ocp

    env_steps = int(state.env_steps)
    root = Path(run_dir).absolute() / "checkpoints"  # orbax >= 0.12.13 refuses relative paths
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{_PREFIX}{env_steps:012d}"
    tmp = root / (final.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()

    paths, leaves, _ = _flatten(state)
    host = jax.device_get(leaves)
    items = {"state": {}, "replay": {}}
    entries = []
    for i, (path, x) in enumerate(zip(paths, host)):
        item = "replay" if path.startswith(_REPLAY_PATH) else "state"
        key = f"leaf_{i:05d}"
        shape, dtype = _spec(x)
        entries.append({"key": key, "path": path, "shape": shape, "dtype": dtype, "item": item})
        # Zero-size leaves (e.g. MJX's empty constraint arrays) hold no data and orbax refuses
        # them; the manifest keeps their shape and restore takes them from the template.
        if (item == "state" or include_replay) and np.size(x) > 0:
            items[item][key] = np.asarray(x)
    saved_items = [i for i in ["state"] + (["replay"] if include_replay else []) if items[i]]
    ckptr = ocp.StandardCheckpointer()
    for item in saved_items:
        ckptr.save(tmp / item, items[item])
    ckptr.wait_until_finished()
    ckptr.close()
    manifest = {
        "format": "endojax-checkpoint",
        "format_version": CHECKPOINT_FORMAT_VERSION,
        "endojax_version": _version(),
        "env_steps": env_steps,
        "grad_steps": int(state.grad_steps),
        "wall_clock_s": float(wall_clock_s),
        "include_replay": bool(include_replay),
        "train_config": config.to_dict(),
        "env": env_info,
        "leaves": entries,
        "files": _file_hashes(tmp, saved_items),
    }
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def read_manifest(path: str | Path) -> dict:
    """The manifest of a checkpoint directory, checked for presence, parse and format."""
    path = Path(path)
    mf = path / "manifest.json"
    if not path.is_dir():
        raise CheckpointError(f"Checkpoint {path} does not exist or is not a directory.")
    if not mf.exists():
        raise CheckpointError(
            f"Checkpoint {path} has no manifest.json: it is incomplete (probably interrupted "
            "while saving). Delete it and resume from an earlier checkpoint."
        )
    try:
        manifest = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"Checkpoint manifest {mf} is corrupt (not valid JSON: {e}).") from e
    if manifest.get("format") != "endojax-checkpoint":
        raise CheckpointError(f"{mf} is not an endojax checkpoint manifest.")
    if manifest.get("format_version") != CHECKPOINT_FORMAT_VERSION:
        raise CheckpointError(
            f"{mf}: checkpoint format version {manifest.get('format_version')} is not "
            f"supported (this endojax reads version {CHECKPOINT_FORMAT_VERSION}); it was "
            f"written by endojax {manifest.get('endojax_version')}."
        )
    return manifest


def verify_files(path: str | Path, manifest: dict, items: tuple[str, ...] = ("state", "replay")) -> None:
    """Check every recorded file of the given items against its SHA-256; name the bad one."""
    path = Path(path)
    for rel, rec in manifest["files"].items():
        if rel.split("/", 1)[0] not in items:
            continue
        f = path / rel
        if not f.exists():
            raise CheckpointError(f"Checkpoint {path} is corrupt: file {f} is missing.")
        if f.stat().st_size != rec["bytes"] or _sha256(f) != rec["sha256"]:
            raise CheckpointError(
                f"Checkpoint {path} is corrupt: file {f} does not match the checksum in "
                f"manifest.json (size {f.stat().st_size} B, expected {rec['bytes']} B). "
                "Resume from another checkpoint."
            )


def _orbax_restore(path: Path, item: str, entries: list[dict]) -> dict:
    import orbax.checkpoint as ocp

    abstract = {e["key"]: jax.ShapeDtypeStruct(tuple(e["shape"]), np.dtype(e["dtype"])) for e in entries}
    ckptr = ocp.StandardCheckpointer()
    try:
        return ckptr.restore(Path(path).absolute() / item, abstract)
    except Exception as e:  # tensorstore / orbax errors are long; name the item
        raise CheckpointError(f"Checkpoint {path}: could not read item {item}/: {e}") from e
    finally:
        ckptr.close()


def restore_checkpoint(path: str | Path, template, *, config=None, env_info: Optional[dict] = None):
    """Restore a TrainState shaped like `template` from checkpoint directory `path`.

    Refuses (CheckpointError) incomplete, corrupt or incompatible checkpoints, naming the
    file, the mismatched leaves and the configuration fields that differ. Returns
    `(state, manifest)`. If the checkpoint was saved without the replay buffer, the
    template's (empty) buffer is kept and a warning says that resuming is approximate.
    """
    path = Path(path)
    manifest = read_manifest(path)
    problems = []
    if env_info is not None:
        for k in ("observation_size", "action_size"):
            if k in env_info and manifest["env"].get(k) != env_info[k]:
                problems.append(f"env {k}: checkpoint {manifest['env'].get(k)}, now {env_info[k]}")
    if config is not None:
        saved, now = manifest["train_config"], config.to_dict()
        for k in _STRUCTURAL_FIELDS:
            if saved.get(k) != now.get(k):
                problems.append(f"TrainConfig.{k}: checkpoint {saved.get(k)!r}, now {now.get(k)!r}")
    paths, leaves, treedef = _flatten(template)
    stored = manifest["leaves"]
    if [e["path"] for e in stored] != paths:
        missing = sorted(set(paths) - {e["path"] for e in stored})[:5]
        extra = sorted({e["path"] for e in stored} - set(paths))[:5]
        problems.append(
            f"state structure differs ({len(stored)} stored leaves, {len(paths)} expected); "
            f"expected but missing: {missing}; stored but unexpected: {extra}"
        )
    else:
        for e, leaf in zip(stored, leaves):
            shape, dtype = _spec(leaf)
            if e["shape"] != shape or e["dtype"] != dtype:
                problems.append(f"{e['path']}: stored {e['dtype']}{e['shape']}, expected {dtype}{shape}")
    if problems:
        raise CheckpointError(
            f"Checkpoint {path} is incompatible with the current configuration:\n  - "
            + "\n  - ".join(problems[:12])
            + ("\n  ..." if len(problems) > 12 else "")
            + "\nUse the configuration it was trained with, or start a new run directory."
        )
    if config is not None:
        saved, now = manifest["train_config"], config.to_dict()
        changed = [f"{k}: {saved.get(k)!r} -> {now[k]!r}" for k in now
                   if k not in _BOOKKEEPING_FIELDS and saved.get(k) != now[k]]
        if changed:
            warnings.warn(
                f"Resuming {path} with changed settings ({'; '.join(changed)}): training "
                "continues, but not as the uninterrupted run would have.",
                stacklevel=2,
            )
    items = ("state", "replay") if manifest["include_replay"] else ("state",)
    verify_files(path, manifest, items)
    values = {}
    for item in items:
        entries = [e for e in stored if e["item"] == item and int(np.prod(e["shape"])) > 0]
        if entries:
            values.update(_orbax_restore(path, item, entries))
    new_leaves = []
    for e, leaf in zip(stored, leaves):
        if e["key"] in values:
            new_leaves.append(jnp.asarray(values[e["key"]], dtype=leaf.dtype))
        else:
            new_leaves.append(leaf)
    if not manifest["include_replay"]:
        warnings.warn(
            f"Checkpoint {path} was saved without the replay buffer: the buffer restarts "
            "empty, so resuming is approximate (not identical to an uninterrupted run).",
            stacklevel=2,
        )
    return jax.tree_util.tree_unflatten(treedef, new_leaves), manifest


def restore_leaves(path: str | Path, prefixes: tuple[str, ...]) -> tuple[dict, dict]:
    """Leaves of the `state` item whose pytree path starts with one of `prefixes`,
    as `{path: np.ndarray}`, without needing a template (for policy export)."""
    path = Path(path)
    manifest = read_manifest(path)
    verify_files(path, manifest, ("state",))
    # The state item (everything but the replay) is small: read it whole, keep the prefixes.
    entries = [e for e in manifest["leaves"] if e["item"] == "state"]
    values = _orbax_restore(path, "state", [e for e in entries if int(np.prod(e["shape"])) > 0])
    empty = lambda e: np.zeros(e["shape"], np.dtype(e["dtype"]))  # zero-size leaves are not stored
    return {e["path"]: np.asarray(values[e["key"]]) if e["key"] in values else empty(e) for e in entries
            if e["path"].startswith(prefixes)}, manifest
