"""Transitions as TensorDicts and the (uniform) replay buffer.

A transition holds the observation keys of ``crowd_env.observation``
(``agents`` float32, ``visible`` bool, ``robot`` float32), the ``action``
taken and under ``"next"`` the observation reached (the terminal one when the
episode ended), the environment ``reward`` (B, 1) and the ``done`` /
``terminated`` flags (B, 1). ``done`` is terminated or truncated; only
``terminated`` (collision, success) stops bootstrapping, a timeout does not.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

OBS_KEYS = ("agents", "visible", "robot")


def obs_to_tensors(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Numpy observation dict (batched) -> tensors with the learner's dtypes."""
    return {
        "agents": torch.as_tensor(np.asarray(obs["agents"], dtype=np.float32)),
        "visible": torch.as_tensor(np.asarray(obs["visible"]) != 0),
        "robot": torch.as_tensor(np.asarray(obs["robot"], dtype=np.float32)),
    }


def make_transitions(
    obs: dict[str, np.ndarray], actions: np.ndarray, next_obs: dict[str, np.ndarray],
    reward: np.ndarray, terminated: np.ndarray, truncated: np.ndarray,
) -> TensorDict:
    """One TensorDict of B transitions from a batched environment step."""
    B = len(actions)
    terminated_t = torch.as_tensor(np.asarray(terminated, dtype=bool)).reshape(B, 1)
    truncated_t = torch.as_tensor(np.asarray(truncated, dtype=bool)).reshape(B, 1)
    return TensorDict(
        {
            **obs_to_tensors(obs),
            "action": torch.as_tensor(np.asarray(actions, dtype=np.float32)).reshape(B, 2),
            "next": {
                **obs_to_tensors(next_obs),
                "reward": torch.as_tensor(np.asarray(reward, dtype=np.float32)).reshape(B, 1),
                "done": terminated_t | truncated_t,
                "terminated": terminated_t,
            },
        },
        batch_size=[B],
    )


def make_replay_buffer(capacity: int, batch_size: int) -> ReplayBuffer:
    """Uniform replay over a lazily allocated in-memory ring buffer of ``capacity`` transitions."""
    return ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size)
