"""Batched env steps -> the protocol's ``transitions`` arrays, with episode ids and in-episode steps.

The actor stamps every transition with the episode it belongs to and its step in it, so that a
consumer of the stream (the reward model cutting segments) can follow episodes across messages.
"""

from __future__ import annotations

import numpy as np

REWARD_COMPONENTS = ("success", "collision", "timeout", "discomfort", "progress")


class EpisodeTracker:
    """Episode ids and steps of ``num_envs`` environments; :meth:`arrays` records one batched step."""

    def __init__(self, num_envs: int) -> None:
        self.episode_id = np.arange(num_envs, dtype=np.int64)
        self.step = np.zeros(num_envs, dtype=np.int32)
        self._next = num_envs

    def arrays(self, obs: dict[str, np.ndarray], actions: np.ndarray, result,
               policy_version: int = 0) -> dict[str, np.ndarray]:
        """The transitions of one ``CrowdSimBatch.step`` (``result``) from ``obs`` with ``actions``; environments
        whose episode ended start a new id (the returned arrays still carry the ended one)."""
        rc = result.reward_components
        out = {
            "agents": obs["agents"], "visible": obs["visible"], "robot": obs["robot"],
            "action": np.asarray(actions, np.float32), "reward": np.asarray(result.reward, np.float32),
            "reward_components": np.stack([rc[k] for k in REWARD_COMPONENTS], -1).astype(np.float32),
            "next_agents": result.obs["agents"], "next_visible": result.obs["visible"],
            "next_robot": result.obs["robot"], "terminated": np.asarray(result.terminated, np.uint8),
            "truncated": np.asarray(result.truncated, np.uint8), "episode_id": self.episode_id.copy(),
            "step": self.step.copy(), "policy_version": np.full(len(actions), policy_version, np.int64),
        }
        self.step += 1
        for b, _ in result.episodes:
            self.episode_id[b] = self._next
            self._next += 1
            self.step[b] = 0
        return out
