"""Kept for code that imports the cluster launcher from here: it lives in :mod:`navistar.runners.cluster`, the
role slices of the run config in :mod:`navistar.runners.roles`, the cluster config in
:mod:`navistar.runners.cluster_config`."""

from navistar.runners.cluster import (
    check_listen,
    launch,
    prepare,
    provision_run,
    resolve_listen,
    run_members,
    secure_router,
    train,
)
from navistar.runners.cluster_config import ClusterConfig
from navistar.runners.roles import actor_config, learner_loop_config, replay_config, reward_plan

__all__ = ["ClusterConfig", "actor_config", "check_listen", "launch", "learner_loop_config", "prepare",
           "provision_run", "replay_config", "resolve_listen", "reward_plan", "run_members", "secure_router",
           "train"]
