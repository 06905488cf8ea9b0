"""A run's roles and each one's slice of the run config, for both placements.

Every knob exists once: actors take ``num_envs`` and ``warmup_policy`` from the run config, the replay its
capacity from ``learner.replay_capacity`` and the rest of its settings from the run's method builder
(navistar.builders: SAC's samples-per-insert limit ``updates_per_step * learner.batch_size`` after
``warmup_steps``, PPO's on-policy reads). The serial runner builds these roles in one process, the cluster
launcher starts one process each (``navistar <role>``); both take the list from :func:`local_roles`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from navistar.builders import run_builder

if TYPE_CHECKING:
    from actors.worker import ActorConfig
    from learner.config import LearnerLoopConfig
    from learner.main import RewardPlan
    from navistar.training import TrainConfig
    from replay.store import ReplayConfig


def local_roles(cfg: TrainConfig) -> list[tuple[str, str]]:
    """The (protocol role, id) of every role a placement runs for ``cfg``: the replay, the learner, its
    ``cluster.learner_replicas`` data-parallel replicas (cluster only), ``cluster.num_actors`` actors and, when the
    method uses one, the reward model with (unless people label) its scripted teacher."""
    roles = [("replay", "replay-0"), ("learner", "learner-0")]
    roles += [("replica", f"replica-{i + 1}") for i in range(cfg.cluster.learner_replicas)]
    roles += [("actor", f"actor-{i}") for i in range(cfg.cluster.num_actors)]
    if run_builder(cfg).uses_reward_model(cfg):
        roles.append(("reward", "reward-0"))
        if cfg.reward.scripted_teacher:
            roles.append(("source", "teacher-0"))
    return roles


def learner_loop_config(cfg: TrainConfig) -> LearnerLoopConfig:
    from learner.config import LearnerLoopConfig

    return LearnerLoopConfig(seed=cfg.seed, total_env_steps=cfg.total_env_steps, total_episodes=cfg.total_episodes,
                             time_budget_s=cfg.time_budget_s,
                             publish_every=cfg.cluster.publish_every,
                             checkpoint_every_updates=cfg.cluster.checkpoint_every_updates,
                             checkpoint_every_s=cfg.cluster.checkpoint_every_s)


def reward_plan(cfg: TrainConfig) -> RewardPlan | None:
    """The learner's learned reward (None: the environment's handcrafted one)."""
    from learner.main import RewardPlan

    if not run_builder(cfg).uses_reward_model(cfg):
        return None
    num_agents, horizon = cfg.env.num_humans + 1, cfg.discounted_horizon
    return RewardPlan(make=lambda resumed: cfg.reward.learned_reward(num_agents, resumed, horizon),
                      first_round_due=cfg.reward.first_round_due,
                      reset_critic=cfg.reward.resets_critic_on(0, 1))


def actor_config(cfg: TrainConfig) -> ActorConfig:
    from actors.worker import ActorConfig

    return ActorConfig(num_envs=cfg.num_envs, send_every=cfg.cluster.send_every, warmup_policy=cfg.warmup_policy,
                       torch_threads=cfg.cluster.actor_torch_threads)


def actor_waits_for(cfg: TrainConfig) -> tuple[str, ...]:
    """Roles an actor waits for before streaming (the reward model cuts its segments from the same stream)."""
    return ("reward",) if run_builder(cfg).uses_reward_model(cfg) else ()


def replay_config(cfg: TrainConfig) -> ReplayConfig:
    """The replay's settings: the run's method builder's."""
    return run_builder(cfg).replay_config(cfg)
