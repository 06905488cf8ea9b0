"""An actor: steps a batch of environments with its newest policy and streams what happened.

Transport-free: experience goes to an :class:`~runtime.interfaces.ExperienceSink`,
weights come from a :class:`~runtime.interfaces.WeightsSource`. Until the first
weights arrive it acts with a warm-up policy (ORCA or uniform random) and
stamps those transitions with policy version 0.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import field
from typing import Literal, Protocol

import numpy as np

from actors.episodes import EpisodeTracker
from crowd_env.cases import CaseCounter
from crowd_env.config import EnvConfig
from crowd_env.orca_policy import OrcaPolicy
from crowd_env.sim import CrowdSimBatch
from protocol.codec import Message
from protocol.messages import episodes_message, transitions_message
from runtime.config import Config, doc
from runtime.interfaces import ExperienceSink, WeightsSource

# Environments one actor steps together (protocol/schemas.py DIM_LIMITS['E'] bounds its episode messages).
MAX_NUM_ENVS = 4096


@dataclasses.dataclass(frozen=True)
class ActorConfig(Config):
    """One actor process."""

    num_envs: int = field(default=8, metadata=doc("environments stepped together by one actor"))
    send_every: int = field(default=4, metadata=doc("env steps per transitions message (num_envs x this each)"))
    warmup_policy: Literal["orca", "random"] = field(
        default="orca", metadata=doc("how to act before the first policy weights arrive")
    )
    torch_threads: int = field(default=1, metadata=doc("torch CPU threads for policy inference"))

    def validate(self) -> None:
        self._require(1 <= self.num_envs <= MAX_NUM_ENVS, "num_envs", f"must be in [1, {MAX_NUM_ENVS}]")
        self._require(1 <= self.send_every <= 1024, "send_every", "must be in [1, 1024]")
        self._require(self.torch_threads >= 1, "torch_threads", "must be >= 1")


class ActorPolicy(Protocol):
    """What an actor needs from a policy network copy."""

    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray: ...

    def load_weights(self, message: Message) -> None: ...


class ActorWorker:
    def __init__(self, actor_id: str, env_config: EnvConfig, config: ActorConfig, policy: ActorPolicy,
                 sink: ExperienceSink, weights: WeightsSource, seed: int = 0) -> None:
        self.actor_id, self.config = actor_id, config
        self.policy, self.sink, self.weights = policy, sink, weights
        self.sim = CrowdSimBatch(env_config, config.num_envs, cases=CaseCounter("train", 0, seed))
        self.sim.reset()
        self._warmup = OrcaPolicy(env_config) if config.warmup_policy == "orca" else None
        self._rng = np.random.default_rng(seed)
        self.policy_version = 0
        self.env_steps = 0
        self.episodes_done = 0
        self.seq = 0
        self.episodes = EpisodeTracker(config.num_envs)
        self._pending: list[dict[str, np.ndarray]] = []
        self._finished: list[dict] = []
        self.recent_outcomes: list[str] = []
        self._started = time.monotonic()

    def _actions(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.policy_version > 0:
            return self.policy.act(obs, deterministic=False)
        if self._warmup is not None:
            return self._warmup(obs)
        v = self.sim.config.robot_v_pref
        return self._rng.uniform(-v, v, (self.sim.num_envs, 2))

    def refresh_weights(self) -> bool:
        message = self.weights.latest()
        if message is None:
            return False
        self.policy.load_weights(message)
        self.policy_version = int(message.meta["version"])
        return True

    def step(self) -> None:
        """One batched environment step; flushes a message every ``send_every`` steps."""
        self.refresh_weights()
        obs = self.sim.obs
        actions = np.asarray(self._actions(obs), dtype=np.float64)
        result = self.sim.step(actions)
        arrays = self.episodes.arrays(obs, actions, result, self.policy_version)
        self._pending.append(arrays)
        self.env_steps += self.sim.num_envs
        for b, summary in result.episodes:
            self._finished.append({
                "episode_id": int(arrays["episode_id"][b]), "outcome": summary.outcome, "length": summary.length,
                "nav_time": summary.nav_time, "episode_return": summary.episode_return,
                "path_length": summary.path_length, "min_separation": summary.min_separation,
                "discomfort_steps": summary.discomfort_steps,
                "discomfort_separation_sum": summary.discomfort_separation_sum,
                "policy_version": self.policy_version,
            })
            self.recent_outcomes = [*self.recent_outcomes[-99:], summary.outcome]
            self.episodes_done += 1
        if len(self._pending) >= self.config.send_every:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            arrays = {k: np.concatenate([p[k] for p in self._pending]) for k in self._pending[0]}
            self.sink.add(transitions_message(self.actor_id, self.seq, arrays))
            self.seq += 1
            self._pending = []
        if self._finished:
            self.sink.add(episodes_message(self.actor_id, self._finished))
            self._finished = []

    def stats(self) -> dict[str, float]:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        recent = self.recent_outcomes
        return {
            "env_steps": float(self.env_steps), "env_steps_per_s": self.env_steps / elapsed,
            "episodes": float(self.episodes_done), "policy_version": float(self.policy_version),
            "success_rate": (recent.count("success") / len(recent)) if recent else 0.0,
        }
