"""The learner's tensors: observations, and sampled transitions in the protocol's layout.

Every transition a learner sees comes through a ``sample`` message (protocol/README.md), in either
placement. As a TensorDict it holds the observation keys of ``crowd_env.observation`` (``agents``
float32, ``visible`` bool, ``robot`` float32), the ``action`` taken, ``reward_components`` and under
``"next"`` the observation reached (the terminal one when the episode ended), the environment
``reward`` (B, 1) and the ``done`` / ``terminated`` flags (B, 1). ``done`` is terminated or
truncated; only ``terminated`` (collision, success) stops bootstrapping, a timeout does not.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from protocol.codec import Message

OBS_KEYS = ("agents", "visible", "robot")


def obs_to_tensors(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """Numpy observation dict (batched) -> tensors with the learner's dtypes."""
    return {
        "agents": torch.as_tensor(np.asarray(obs["agents"], dtype=np.float32)),
        "visible": torch.as_tensor(np.asarray(obs["visible"]) != 0),
        "robot": torch.as_tensor(np.asarray(obs["robot"], dtype=np.float32)),
    }


def observation_tensors(arrays: dict[str, np.ndarray], prefix: str = "") -> dict[str, torch.Tensor]:
    """The observation (``prefix`` "next_": the next one) of a message's transition arrays, as learner tensors."""
    return {
        "agents": torch.from_numpy(np.array(arrays[f"{prefix}agents"], dtype=np.float32)),
        "visible": torch.from_numpy(np.asarray(arrays[f"{prefix}visible"]) != 0),
        "robot": torch.from_numpy(np.array(arrays[f"{prefix}robot"], dtype=np.float32)),
    }


def batch_from_message(message: Message) -> TensorDict:
    """A ``sample`` message (the protocol's transition layout) -> the learner's transition TensorDict."""
    a = message.arrays
    B = len(a["reward"])

    terminated = torch.from_numpy(np.asarray(a["terminated"]) != 0).reshape(B, 1)
    truncated = torch.from_numpy(np.asarray(a["truncated"]) != 0).reshape(B, 1)
    return TensorDict(
        {
            **observation_tensors(a),
            "action": torch.from_numpy(np.array(a["action"], dtype=np.float32)),
            "reward_components": torch.from_numpy(np.array(a["reward_components"], dtype=np.float32)),
            "next": {
                **observation_tensors(a, "next_"),
                "reward": torch.from_numpy(np.array(a["reward"], dtype=np.float32)).reshape(B, 1),
                "done": terminated | truncated,
                "terminated": terminated,
            },
        },
        batch_size=[B],
    )
