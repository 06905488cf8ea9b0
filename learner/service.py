"""The learner role: SAC updates on batches from a BatchSource (PPO: on rollouts from a RolloutSource),
versioned weights to a WeightsSink.

Transport-free like the other roles; :func:`learner.main.run_learner` runs it over Zenoh
and the serial runner in-process; which worker a run's method uses is its builder's choice (navistar.builders).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import torch

from learner.agent import AgentBase
from learner.batches import batch_from_message
from networks.policy import policy_state
from protocol.codec import Message
from protocol.messages import weights_message
from protocol.schemas import max_transitions
from runtime.interfaces import BatchSource, RolloutSource, WeightsSink


def policy_parameters(agent: AgentBase) -> dict[str, np.ndarray]:
    """The parameters an actor needs, by the names of :mod:`networks.policy` (SAC's / PPO's encoder + actor head,
    or a value-network baseline's network)."""
    return {k: v.detach().cpu().numpy().astype(np.float32, copy=False)
            for k, v in policy_state(agent.policy_modules()).items()}


class _Worker:
    """What both workers count: updates and their rate, time waiting for data, the run's progress."""

    def __init__(self, agent: AgentBase) -> None:
        self.agent = agent
        self.policy_version = 0
        # Published versions are the update count plus this offset: a learner restarted from a checkpoint older
        # than the versions its predecessor published continues above them (actors ignore a version they have).
        self.version_offset = 0
        # Called with each version before its weights go out (the learner loop records it on disk).
        self.before_publish: Callable[[int], None] | None = None
        self.env_steps = 0  # transitions the replay service has received (from sample replies)
        self.episodes = 0  # episodes the replay service has received the end of (idem)
        self.last_stats: dict[str, float] = {}
        self.wait_s = 0.0
        self._started = time.monotonic()
        self._updates_at_start = agent.num_updates

    def version_of(self, updates: int) -> int:
        """The policy version of the weights after ``updates`` updates."""
        return updates + self.version_offset

    def continue_versions_after(self, published: int, offset: int = 0) -> None:
        """After a restore: every later version exceeds ``published``, the highest one a predecessor published
        (``offset``: the checkpoint's own offset, kept when larger)."""
        self.version_offset = max(self.version_offset, offset, published - self.agent.num_updates)
        self.policy_version = max(self.policy_version, published)

    def _announce(self, version: int) -> None:
        if self.before_publish is not None:
            self.before_publish(version)
        self.policy_version = version

    def count_rate_from_now(self) -> None:
        """updates_per_s counts from here (after the agent was restored from a checkpoint)."""
        self._started, self._updates_at_start = time.monotonic(), self.agent.num_updates

    def _stats(self, sample_age: float) -> dict[str, float]:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        return {
            **{k: float(v) for k, v in self.last_stats.items()},
            "updates": float(self.agent.num_updates),
            "updates_per_s": (self.agent.num_updates - self._updates_at_start) / elapsed,
            "wait_fraction": self.wait_s / elapsed,
            "policy_version": float(self.policy_version),
            "sample_age": sample_age,
            "env_steps": float(self.env_steps),
            "episodes": float(self.episodes),
            # The reward-model version the learner relabels batches with (0: none yet / handcrafted reward).
            "reward_version": float(getattr(self.agent.reward_fn, "version", 0)),
        }


class LearnerWorker(_Worker):
    """Pulls batches, updates the agent, publishes policy weights every ``publish_every`` updates."""

    def __init__(self, agent: AgentBase, source: BatchSource, weights: WeightsSink, publish_every: int = 50,
                 sample_timeout_s: float = 1.0) -> None:
        super().__init__(agent)
        self.source, self.weights = source, weights
        self.publish_every = publish_every
        self.sample_timeout_s = sample_timeout_s
        self._age: list[float] = []

    def step(self) -> bool:
        """One update if a batch arrives within the timeout; returns whether it updated."""
        start = time.monotonic()
        message = self.source.sample(self.agent.config.batch_size, self.sample_timeout_s)
        self.wait_s += time.monotonic() - start
        if message is None:
            return False
        self.env_steps = max(self.env_steps, int(message.meta["inserts"]))
        self.episodes = max(self.episodes, int(message.meta.get("episodes", 0)))
        versions = np.asarray(message.arrays["policy_version"])
        acted = versions[versions > 0]
        if acted.size:  # how many updates old the (uniformly sampled) experience is
            self._age = [*self._age[-99:], float(self.version_of(self.agent.num_updates) - acted.mean())]
        self.last_stats = self.agent.update(batch_from_message(message))
        if self.agent.num_updates % self.publish_every == 0:
            self.publish()
        return True

    def publish(self) -> None:
        self._announce(self.version_of(self.agent.num_updates))
        self.weights.publish(weights_message("policy", self.policy_version, policy_parameters(self.agent)))

    def stats(self) -> dict[str, float]:
        return {**self._stats(float(np.mean(self._age)) if self._age else 0.0), **self._outcome_stats()}

    def _outcome_stats(self) -> dict[str, float]:
        # What SAC is paid for arriving / colliding under the current learned reward (after outcome
        # dominance, before sac_scale); the reward model's own values are its status' arrival/collision_value.
        outcome_values = getattr(self.agent.reward_fn, "outcome_values", None)
        values = outcome_values() if outcome_values is not None else None
        if values is None:
            return {}
        return {"sac_arrival": float(values[0]), "sac_collision": float(values[1])}


class OnPolicyWorker(_Worker):
    """PPO's side of the learner role (learner.ppo): collects a rollout of the current policy's transitions, then
    steps through its minibatches; the same interface as :class:`LearnerWorker` (one update per :meth:`step`).

    Versions: the policy after n updates is version n + 1, published before the first rollout (version 0 is the
    actors' warm-up policy). While a rollout is collected the current weights are re-sent every
    ``republish_s``, so an actor that joins (or restarts) then gets them; receivers ignore a version they have.
    """

    def __init__(self, agent: AgentBase, source: RolloutSource, weights: WeightsSink, read_timeout_s: float = 0.5,
                 republish_s: float = 2.0) -> None:
        super().__init__(agent)
        self.source, self.weights = source, weights
        self.read_timeout_s, self.republish_s = read_timeout_s, republish_s
        cfg, env = agent.config, agent.env_config
        self.rollout_size = cfg.ppo.rollout
        self.max_read = max_transitions("sample", env.history_length, env.num_humans + 1)
        self.dropped = 0  # transitions the reads skipped: made by an older policy (or the warm-up) than the current
        self._cursor = 0
        self._parts: list[dict[str, np.ndarray]] = []
        self._collected = 0
        self._minibatches: list | None = None
        self._rollout = None
        self._published_at = float("-inf")

    def step(self) -> bool:
        """One minibatch update if a rollout is ready; otherwise read more of it (False: no update)."""
        if self._minibatches is None:
            if self.policy_version != self.version_of(self.agent.num_updates + 1) \
                    or time.monotonic() - self._published_at >= self.republish_s:
                self.publish()
            if not self._read():
                return False
        index = self._minibatches.pop()
        self.last_stats = self.agent.update(self._rollout[index])
        if not self._minibatches:  # the rollout is spent: the next policy collects the next one
            self._minibatches = self._rollout = None
            self.publish()
        return True

    def _read(self) -> bool:
        """Read what the actors made with the current version; True once the rollout is complete and prepared."""
        start = time.monotonic()
        message = self.source.recent(self._cursor, self.policy_version, min(self.max_read,
                                     self.rollout_size - self._collected), self.read_timeout_s)
        self.wait_s += time.monotonic() - start
        if message is None:
            return False
        meta = message.meta
        self.env_steps = max(self.env_steps, int(meta["inserts"]))
        self.episodes = max(self.episodes, int(meta.get("episodes", 0)))
        got = len(message.arrays["reward"])
        self.dropped += max(0, int(meta.get("cursor", self._cursor + got)) - self._cursor - got)
        self._cursor = int(meta.get("cursor", self._cursor + got))
        self._parts.append(message.arrays)
        self._collected += got
        if self._collected < self.rollout_size:
            return False
        arrays = {name: np.concatenate([part[name] for part in self._parts]) for name in self._parts[0]}
        self._parts, self._collected = [], 0
        self._rollout = self.agent.prepare(batch_from_message(Message("sample", {}, arrays)), arrays)
        size, batch = len(arrays["reward"]), self.agent.config.batch_size
        order = [torch.randperm(size) for _ in range(self.agent.config.ppo.epochs)]
        # popped from the end: epoch by epoch, minibatches of batch_size (a last partial one is left out)
        self._minibatches = [perm[i:i + batch] for perm in order for i in range(0, size - batch + 1, batch)][::-1]
        return True

    def publish(self) -> None:
        self._announce(self.version_of(self.agent.num_updates + 1))
        self._published_at = time.monotonic()
        self.weights.publish(weights_message("policy", self.policy_version, policy_parameters(self.agent)))

    def stats(self) -> dict[str, float]:
        # sample age 0: every transition learned from was made by the policy being updated
        return {**self._stats(0.0), "offpolicy_dropped": float(self.dropped),
                "rollout_collected": float(self._collected)}
