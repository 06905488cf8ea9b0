"""One builder per method: what a run's method makes for each role, asked the same way by both placements.

A :class:`MethodBuilder` says, for one way of learning a policy (Acme's ``ActorLearnerBuilder``):

* the agent the learner trains (:meth:`~MethodBuilder.agent_class`, :meth:`~MethodBuilder.make_agent`);
* the learner's worker: off-policy (:class:`learner.service.LearnerWorker`, uniform batches from the replay) or
  on-policy (:class:`learner.service.OnPolicyWorker`, rollouts of the current policy), in one process
  (:meth:`~MethodBuilder.make_worker`) or over Zenoh (:meth:`~MethodBuilder.make_cluster_worker`);
* the actors' copy of the policy (:meth:`~MethodBuilder.make_policy`; its weight names: :mod:`networks.policy`);
* the replay's settings (:meth:`~MethodBuilder.replay_config`);
* whether the run needs the reward model and its teacher (:meth:`~MethodBuilder.uses_reward_model`);
* what the tables call the trained policy (:meth:`~MethodBuilder.policy_name`).

The serial runner (navistar.runners.serial), the cluster's role processes (navistar.runners.role_process) and evaluation
(:func:`load_policy`) ask :func:`builder_for` for the run's builder and never branch on the method themselves.
Three are registered: SAC (the NaviSTAR method and its encoder variants), PPO and the CADRL / SARL value-network
baselines. A new method registers its own with :func:`register_method` (docs/extending.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from actors.worker import ActorPolicy
    from crowd_env.config import EnvConfig
    from learner.agent import AgentBase, Policy
    from learner.config import LearnerConfig
    from learner.rewards import RewardFunction
    from learner.service import LearnerWorker, OnPolicyWorker
    from navistar.training import TrainConfig
    from networks.config import EncoderConfig
    from replay.store import ReplayConfig
    from runtime.node import Node

    Worker = LearnerWorker | OnPolicyWorker


class MethodBuilder:
    """An off-policy method over an observation encoder and the tanh-normal actor head (SAC's shape).

    Subclasses override what differs; :meth:`selects` says which run configs are theirs."""

    name = "sac"

    def selects(self, encoder: EncoderConfig, learner: LearnerConfig) -> bool:
        """Whether a run with these encoder and learner configs uses this method."""
        return learner.algorithm == self.name and not encoder.is_value_network

    # -- the learner --------------------------------------------------------------------------------------------
    def agent_class(self) -> type[AgentBase]:
        from learner.agent import SacAgent

        return SacAgent

    def make_agent(self, env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig, seed: int) -> AgentBase:
        """The run's agent, its initial weights drawn from ``seed``."""
        import torch

        torch.manual_seed(seed)
        return self.agent_class()(env, encoder, learner)

    def make_worker(self, agent: AgentBase, source: Any, weights: Any, cfg: TrainConfig,
                    in_process: bool = False) -> Worker:
        """The learner's worker over ``source`` (a BatchSource; an on-policy method's: a RolloutSource) and
        ``weights`` (a WeightsSink). ``in_process``: the serial runner's (the actors step between its calls)."""
        from learner.service import LearnerWorker

        return LearnerWorker(agent, source, weights, publish_every=cfg.cluster.publish_every)

    def make_cluster_worker(self, agent: AgentBase, node: Node, cfg: TrainConfig) -> tuple[Worker, Any]:
        """The worker of a cluster's learner on ``node`` and the Zenoh source it reads (closed at the end)."""
        from runtime.transport import ZenohBatchSource, ZenohWeightsSink

        source = ZenohBatchSource(node, node.id, cfg.learner.batch_size, prefetch=cfg.cluster.prefetch)
        return self.make_worker(agent, source, ZenohWeightsSink(node), cfg), source

    # -- the actors ---------------------------------------------------------------------------------------------
    def make_policy(self, env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig,
                    seed: int = 0) -> ActorPolicy:
        """An actor's copy of the policy (loads the learner's ``weights`` messages)."""
        from actors.policy import NetworkPolicy

        return NetworkPolicy(env, encoder, learner.actor_hidden)

    # -- the replay and the run ---------------------------------------------------------------------------------
    def replay_config(self, cfg: TrainConfig) -> ReplayConfig:
        """Uniform sampling once ``warmup_steps`` are stored, ``updates_per_step`` batches per insert."""
        from replay.store import ReplayConfig

        batch = cfg.learner.batch_size
        return ReplayConfig(
            capacity=cfg.learner.replay_capacity,
            min_size_to_sample=min(max(batch, cfg.warmup_steps), cfg.learner.replay_capacity),
            samples_per_insert=cfg.updates_per_step * batch,
            error_buffer=cfg.cluster.error_buffer_batches * batch,
            snapshot_interval_s=cfg.cluster.snapshot_interval_s,
        )

    def uses_reward_model(self, cfg: TrainConfig) -> bool:
        """Whether the run has a reward model (and, unless people label, its scripted teacher) beside the learner."""
        return cfg.reward.kind == "learned"

    def policy_name(self, cfg: TrainConfig) -> str:
        """What the tables call the trained policy."""
        return self.name.upper()


class SacBuilder(MethodBuilder):
    """Soft actor-critic over STAR, SRNN or MLP features (learner.agent.SacAgent), with either reward."""


class PpoBuilder(MethodBuilder):
    """PPO over an encoder (learner.ppo): on-policy rollouts, the handcrafted reward."""

    name = "ppo"

    def agent_class(self) -> type[AgentBase]:
        from learner.ppo import PpoAgent

        return PpoAgent

    def make_worker(self, agent: AgentBase, source: Any, weights: Any, cfg: TrainConfig,
                    in_process: bool = False) -> Worker:
        from learner.service import OnPolicyWorker

        # In one process a read must not wait: the actors that fill the rollout step between the learner's calls.
        return OnPolicyWorker(agent, source, weights, **({"read_timeout_s": 0.0} if in_process else {}))

    def make_cluster_worker(self, agent: AgentBase, node: Node, cfg: TrainConfig) -> tuple[Worker, Any]:
        from runtime.transport import ZenohRolloutSource, ZenohWeightsSink

        source = ZenohRolloutSource(node, node.id)
        return self.make_worker(agent, source, ZenohWeightsSink(node), cfg), source

    def replay_config(self, cfg: TrainConfig) -> ReplayConfig:
        """On-policy: what the learner reads counts as consumed (ReplayStore.recent), and the actors may run two
        messages each past it, so that they pause soon while it trains on a rollout (what they would collect
        then is of the old version, dropped)."""
        from replay.store import ReplayConfig

        return ReplayConfig(
            capacity=cfg.learner.replay_capacity, min_size_to_sample=1, samples_per_insert=1.0,
            error_buffer=2.0 * cfg.num_envs * cfg.cluster.send_every * max(cfg.cluster.num_actors, 1),
            snapshot_interval_s=cfg.cluster.snapshot_interval_s,
        )


class ValueNetworkBuilder(MethodBuilder):
    """CrowdNav's CADRL / SARL (``encoder.kind``): a value network by TD(0) (learner.value), acting by lookahead."""

    name = "value"

    def selects(self, encoder: EncoderConfig, learner: LearnerConfig) -> bool:
        return encoder.is_value_network

    def agent_class(self) -> type[AgentBase]:
        from learner.value import ValueAgent

        return ValueAgent

    def make_policy(self, env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig,
                    seed: int = 0) -> ActorPolicy:
        from actors.policy import ValuePolicy

        return ValuePolicy(env, encoder, learner.gamma, seed=seed)

    def policy_name(self, cfg: TrainConfig) -> str:
        return cfg.encoder.kind.upper()


# Later registrations are asked first: a method registered by an extension takes the configs it selects.
_REGISTRY: list[MethodBuilder] = [SacBuilder(), PpoBuilder(), ValueNetworkBuilder()]


def register_method(builder: MethodBuilder) -> MethodBuilder:
    """Add ``builder``: from now on it builds every run whose configs it :meth:`~MethodBuilder.selects`."""
    _REGISTRY.append(builder)
    return builder


def unregister_method(builder: MethodBuilder) -> None:
    _REGISTRY.remove(builder)


@contextmanager
def registered_method(builder: MethodBuilder) -> Iterator[MethodBuilder]:
    """``builder`` registered for the ``with`` block only (e.g. a test's toy method)."""
    register_method(builder)
    try:
        yield builder
    finally:
        unregister_method(builder)


def builder_for(encoder: EncoderConfig, learner: LearnerConfig | None = None) -> MethodBuilder:
    """The builder of the method that trains these configs (``learner`` None: the default LearnerConfig)."""
    if learner is None:
        from learner.config import LearnerConfig

        learner = LearnerConfig()
    for builder in reversed(_REGISTRY):
        if builder.selects(encoder, learner):
            return builder
    raise LookupError(f"no method builder selects encoder.kind={encoder.kind!r} with "
                      f"learner.algorithm={learner.algorithm!r}")


def run_builder(cfg: TrainConfig) -> MethodBuilder:
    """The builder of the run ``cfg`` describes."""
    return builder_for(cfg.encoder, cfg.learner)


# -- shortcuts over the registry -------------------------------------------------------------------------------
def agent_class(encoder: EncoderConfig, learner: LearnerConfig | None = None) -> type[AgentBase]:
    """The agent class that trains these configs."""
    return builder_for(encoder, learner).agent_class()


def make_agent(env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig, seed: int) -> AgentBase:
    """The run's agent, its initial weights drawn from ``seed``."""
    return builder_for(encoder, learner).make_agent(env, encoder, learner, seed)


def build_policy(env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig, seed: int = 0) -> ActorPolicy:
    """An actor's copy of the policy these configs train."""
    return builder_for(encoder, learner).make_policy(env, encoder, learner, seed)


def agent_from_checkpoint(path: str | Path, reward_fn: RewardFunction | None = None,
                          device: str | None = None) -> tuple[AgentBase, dict[str, Any]]:
    """Rebuild the agent of any method from its checkpoint; returns ``(agent, extra)`` (AgentBase.from_checkpoint)."""
    from learner.checkpoint import load_checkpoint
    from learner.config import LearnerConfig
    from networks.config import EncoderConfig

    payload = load_checkpoint(path)
    cls = agent_class(EncoderConfig.from_dict(payload["encoder_config"]),
                      LearnerConfig.from_dict(payload["learner_config"]))
    return cls.from_checkpoint(path, reward_fn=reward_fn, device=device)


def load_policy(checkpoint: str | Path, deterministic: bool = True) -> tuple[Policy, EnvConfig]:
    """``(policy, env_config)`` from a checkpoint of any method: a batched obs -> actions callable, CPU, eval mode."""
    agent, _ = agent_from_checkpoint(checkpoint, device="cpu")
    return agent.policy(deterministic=deterministic), agent.env_config
