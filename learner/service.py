"""The learner role: SAC updates on batches from a BatchSource, versioned weights to a WeightsSink.

Transport-free like the other roles; :mod:`learner.process` runs it over Zenoh
and the serial runner in-process.
"""

from __future__ import annotations

import time

import numpy as np

from learner.agent import AgentBase
from learner.batches import batch_from_message
from protocol.messages import weights_message
from runtime.interfaces import BatchSource, WeightsSink


def policy_parameters(agent: AgentBase) -> dict[str, np.ndarray]:
    """The parameters an actor needs: SAC's encoder + actor head (``encoder.*`` / ``actor.*``), or a
    value-network baseline's network (``value.*``)."""
    if agent.encoder_config.is_value_network:
        params = {f"value.{k}": v for k, v in agent.value.state_dict().items()}
    else:
        params = {f"encoder.{k}": v for k, v in agent.encoder.state_dict().items()}
        params.update({f"actor.{k}": v for k, v in agent.actor.state_dict().items()})
    return {k: v.detach().cpu().numpy().astype(np.float32, copy=False) for k, v in params.items()
            if v.dtype.is_floating_point}


class LearnerWorker:
    """Pulls batches, updates the agent, publishes policy weights every ``publish_every`` updates."""

    def __init__(self, agent: AgentBase, source: BatchSource, weights: WeightsSink, publish_every: int = 50,
                 sample_timeout_s: float = 1.0) -> None:
        self.agent, self.source, self.weights = agent, source, weights
        self.publish_every = publish_every
        self.sample_timeout_s = sample_timeout_s
        self.policy_version = 0
        self.env_steps = 0  # transitions the replay service has received (from sample replies)
        self.episodes = 0  # episodes the replay service has received the end of (idem)
        self.last_stats: dict[str, float] = {}
        self.wait_s = 0.0
        self._age: list[float] = []
        self._started = time.monotonic()
        self._updates_at_start = agent.num_updates

    def count_rate_from_now(self) -> None:
        """updates_per_s counts from here (after the agent was restored from a checkpoint)."""
        self._started, self._updates_at_start = time.monotonic(), self.agent.num_updates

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
            self._age = [*self._age[-99:], float(self.agent.num_updates - acted.mean())]
        self.last_stats = self.agent.update(batch_from_message(message))
        if self.agent.num_updates % self.publish_every == 0:
            self.publish()
        return True

    def publish(self) -> None:
        self.policy_version = self.agent.num_updates
        self.weights.publish(weights_message("policy", self.policy_version, policy_parameters(self.agent)))

    def stats(self) -> dict[str, float]:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        return {
            **{k: float(v) for k, v in self.last_stats.items()},
            "updates": float(self.agent.num_updates),
            "updates_per_s": (self.agent.num_updates - self._updates_at_start) / elapsed,
            "wait_fraction": self.wait_s / elapsed,
            "policy_version": float(self.policy_version),
            "sample_age": float(np.mean(self._age)) if self._age else 0.0,
            "env_steps": float(self.env_steps),
            "episodes": float(self.episodes),
            # The reward-model version the learner relabels batches with (0: none yet / handcrafted reward).
            "reward_version": float(getattr(self.agent.reward_fn, "version", 0)),
            **self._outcome_stats(),
        }

    def _outcome_stats(self) -> dict[str, float]:
        # What SAC is paid for arriving / colliding under the current learned reward (after outcome
        # dominance, before sac_scale); the reward model's own values are its status' arrival/collision_value.
        outcome_values = getattr(self.agent.reward_fn, "outcome_values", None)
        values = outcome_values() if outcome_values is not None else None
        if values is None:
            return {}
        return {"sac_arrival": float(values[0]), "sac_collision": float(values[1])}
