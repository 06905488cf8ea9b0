"""Preference learning in one process: the reward model and a scripted teacher, no Zenoh.

The serial training loop calls :meth:`SerialPreferences.observe` after every
batched env step and :meth:`SerialPreferences.tick` now and then; the learned
reward (:attr:`SerialPreferences.reward_fn`, a :class:`networks.reward.LearnedReward`)
picks up every new version. Queries and labels still go through the wire
messages (encoded and decoded), so this exercises the same code paths as the
distributed service with its sources.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from protocol.codec import decode, encode
from protocol.messages import preference_label_message
from reward_model.config import RewardModelConfig
from reward_model.service import RewardModel
from reward_model.store import LabelStore
from reward_model.teacher import ScriptedTeacher


class EpisodeTracker:
    """Turns ``(obs, actions, BatchStep)`` of a batched env into ``transitions`` arrays with episode ids."""

    def __init__(self, num_envs: int) -> None:
        self.episode_id = np.arange(num_envs, dtype=np.int64)
        self.step = np.zeros(num_envs, dtype=np.int32)
        self._next = num_envs

    def arrays(self, obs: dict[str, np.ndarray], actions: np.ndarray, result) -> dict[str, np.ndarray]:
        rc = result.reward_components
        out = {
            "agents": obs["agents"], "visible": obs["visible"], "robot": obs["robot"],
            "action": np.asarray(actions, np.float32), "reward": np.asarray(result.reward, np.float32),
            "reward_components": np.stack([rc[k] for k in ("success", "collision", "timeout", "discomfort",
                                                           "progress")], -1).astype(np.float32),
            "next_agents": result.obs["agents"], "next_visible": result.obs["visible"],
            "next_robot": result.obs["robot"], "terminated": np.asarray(result.terminated, np.uint8),
            "truncated": np.asarray(result.truncated, np.uint8), "episode_id": self.episode_id.copy(),
            "step": self.step.copy(), "policy_version": np.zeros(len(actions), np.int64),
        }
        self.step += 1
        for b, _ in result.episodes:
            self.episode_id[b] = self._next
            self._next += 1
            self.step[b] = 0
        return out


class SerialPreferences:
    """Reward model + in-process scripted teacher, driven by the serial training loop."""

    def __init__(self, cfg: RewardModelConfig, num_agents: int, time_step: float, num_envs: int,
                 directory: str | Path | None = None, discounted_horizon: float | None = None) -> None:
        store = LabelStore(Path(directory) / "labels.sqlite" if directory is not None else None)
        self.model = RewardModel(cfg, num_agents, time_step, store)
        self.teacher = ScriptedTeacher(cfg.teacher)
        self.tracker = EpisodeTracker(num_envs)
        self.reward_fn = cfg.learned_reward(num_agents, discounted_horizon=discounted_horizon)
        self.resumed_version = 0  # the reward version of a resumed checkpoint (set by the training loop)
        self.source_id = "teacher-serial"

    def observe(self, obs: dict[str, np.ndarray], actions: np.ndarray, result) -> None:
        self.model.add_transitions(self.tracker.arrays(obs, actions, result), "serial")

    def answer_all(self) -> int:
        """Let the teacher answer every ready query (through encoded messages); returns labels accepted."""
        accepted = 0
        while True:
            query = self.model.next_query(self.source_id)
            if query.type != "preference_query":
                return accepted
            query = decode(encode(query))
            label = self.teacher.label(query.arrays)
            ack = self.model.submit_label(encode(preference_label_message(query.meta["query_id"], self.source_id,
                                                                          label)))
            accepted += int(ack.meta["accepted"])

    def tick(self) -> bool:
        """Run a due round, label it, train if due; True when :attr:`reward_fn` got a new version."""
        if self.model.maybe_start_round():
            self.answer_all()
        weights = self.model.maybe_train()
        if weights is None:
            return False
        return self.reward_fn.load(weights)

    def stats(self) -> dict[str, float]:
        return self.model.stats()
