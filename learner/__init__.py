"""The SAC learner: agent (shared encoder, twin Q, tanh-normal actor), pluggable reward, checkpoints."""

import importlib
from typing import Any

__all__ = [
    "ConstantReward", "EnvironmentReward", "LearnerConfig", "Policy", "PpoConfig", "RewardFunction", "SacAgent",
    "SacConfig",
    "batch_from_message", "load_checkpoint", "obs_to_tensors", "save_checkpoint",
]

# Lazy: learner.config is read by every role's CLI (the run config); the rest needs torch and TorchRL, which
# take seconds to import, and a restarted teacher or a config check should not wait for them.
_HOMES = {"Policy": "learner.agent", "SacAgent": "learner.agent",
          "batch_from_message": "learner.batches", "obs_to_tensors": "learner.batches",
          "load_checkpoint": "learner.checkpoint", "save_checkpoint": "learner.checkpoint",
          "LearnerConfig": "learner.config", "SacConfig": "learner.config", "PpoConfig": "learner.config",
          "ConstantReward": "learner.rewards",
          "EnvironmentReward": "learner.rewards", "RewardFunction": "learner.rewards"}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'learner' has no attribute {name!r}")
