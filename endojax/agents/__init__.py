"""endojax.agents: recurrent SAC / DDPG in pure JAX, replay, checkpoints and policy export.

    from endojax.agents import make_train, train, train_preset, load_policy, export_policy
    from endojax.agents import train_seeds  # several seeds vmapped in one program

See docs/training.md for the algorithm, the replay design, what a "step" counts, resume
semantics and the presets.
"""

import endojax.sim  # noqa: F401  (first: it imports MJX without Warp's import-time print; brax, below, imports MJX)
from endojax.agents.checkpoint import (
    CheckpointError,
    latest_checkpoint,
    restore_checkpoint,
    save_checkpoint,
)
from endojax.agents.networks import ActorCriticNetworks, NetworkConfig
from endojax.agents.policy import Policy, PolicyLoadError, export_policy, load_policy
from endojax.agents.seeds import SeedsResult, SeedTrainer, make_seed_train, make_variant_train, train_seeds
from endojax.agents.train import (
    TRAIN_PRESETS,
    TrainConfig,
    Trainer,
    TrainResult,
    TrainState,
    make_train,
    train,
    train_preset,
)

__all__ = [
    "ActorCriticNetworks",
    "CheckpointError",
    "NetworkConfig",
    "Policy",
    "PolicyLoadError",
    "SeedTrainer",
    "SeedsResult",
    "TRAIN_PRESETS",
    "TrainConfig",
    "TrainResult",
    "TrainState",
    "Trainer",
    "export_policy",
    "latest_checkpoint",
    "load_policy",
    "make_seed_train",
    "make_variant_train",
    "make_train",
    "restore_checkpoint",
    "save_checkpoint",
    "train",
    "train_preset",
    "train_seeds",
]
