"""Pluggable reward: what the SAC update uses as ``("next", "reward")``.

Every sampled batch is relabelled by the agent's :class:`RewardFunction`
before the TD target is computed, so swapping the reward (e.g. for a learned
preference model whose weights change during training) needs no change to the
update and no relabelling of the replay buffer: the newest reward applies to
every transition the moment it is installed (``SacAgent.set_reward_function``).

The batch handed to a reward function holds the stored transition:
``agents``, ``visible``, ``robot``, ``action`` and ``("next", key)`` for the
next observation, plus ``("next", "reward")``: the environment's reward as
collected (never overwritten in the replay buffer).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase

ENV_REWARD_KEY = ("next", "reward")


@runtime_checkable
class RewardFunction(Protocol):
    """``reward(batch) -> Tensor (B, 1)``; ``version`` changes whenever its output may change."""

    version: int

    def __call__(self, batch: TensorDictBase) -> torch.Tensor: ...


class EnvironmentReward:
    """The handcrafted environment reward stored with each transition (version 0, never changes)."""

    version: int = 0

    def __call__(self, batch: TensorDictBase) -> torch.Tensor:
        return batch.get(ENV_REWARD_KEY)

    def __repr__(self) -> str:
        return "EnvironmentReward()"


class ConstantReward:
    """Every transition gets ``value``: a sanity check that the update honours the reward swap."""

    def __init__(self, value: float, version: int = 0) -> None:
        self.value = float(value)
        self.version = version

    def __call__(self, batch: TensorDictBase) -> torch.Tensor:
        return torch.full((*batch.batch_size, 1), self.value, dtype=torch.float32)

    def __repr__(self) -> str:
        return f"ConstantReward({self.value})"


def relabel(reward_fn: RewardFunction, batch: TensorDictBase, scale: float = 1.0) -> torch.Tensor:
    """Evaluate ``reward_fn`` on ``batch`` without gradients and check its shape (B, 1)."""
    with torch.no_grad():
        reward = reward_fn(batch)
    expected = (*batch.batch_size, 1)
    if not isinstance(reward, torch.Tensor) or tuple(reward.shape) != expected:
        got = tuple(reward.shape) if isinstance(reward, torch.Tensor) else type(reward).__name__
        raise ValueError(f"reward function {reward_fn!r}: expected a tensor of shape {expected}, got {got}")
    reward = reward.to(torch.float32)
    return reward * scale if scale != 1.0 else reward
