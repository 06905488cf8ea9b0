"""Process mains and cluster hooks of preference learning (called from navistar.roles / navistar.cluster).

* :func:`run_reward_model`: the reward-model service of a run (state in ``RUN_DIR/reward_model``);
* :func:`run_teacher`: the scripted-teacher source of a run;
* :func:`learner_reward_hook`: installs a :class:`networks.reward.LearnedReward` in the learner's agent and
  returns a function the learner loop calls to pick up newer reward weights;
* :func:`cluster_processes`: the extra role processes ``launch`` starts when ``reward.kind == "learned"``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from protocol import Keys, ZenohConfig

if TYPE_CHECKING:
    from navistar.training import TrainConfig

log = logging.getLogger("navistar.reward_model")


def run_reward_model(cfg: TrainConfig, run_dir: Path, keys: Keys, zenoh_cfg: ZenohConfig,
                     node_id: str = "reward-0") -> int:
    import torch

    from reward_model.server import RewardModelServer

    torch.set_num_threads(1)
    server = RewardModelServer(cfg.reward, keys, zenoh_cfg, run_dir / "reward_model", cfg.env.num_humans + 1,
                               cfg.env.time_step, node_id=node_id)
    log.info("reward model serving with %d stored labels", len(server.model.labels))
    server.serve()
    return 0


def run_teacher(cfg: TrainConfig, keys: Keys, zenoh_cfg: ZenohConfig, source_id: str = "teacher-0") -> int:
    from reward_model.sources import run_scripted_teacher

    counts = run_scripted_teacher(keys, zenoh_cfg, cfg.reward.teacher, source_id)
    log.info("teacher %s done: %s", source_id, counts)
    return 0


def learner_reward_hook(cfg: TrainConfig, agent, node, resumed_version: int = 0) -> Callable[[], bool]:
    """Give ``agent`` a LearnedReward fed from ``weights/reward``; call the result to load newer weights.

    ``resumed_version``: the reward version of the checkpoint the learner resumed (0 = a fresh learner).
    """
    from navistar.transport import ZenohWeightsSource

    reward = cfg.reward.learned_reward(cfg.env.num_humans + 1, resumed_version, cfg.discounted_horizon)
    agent.set_reward_function(reward)
    source = ZenohWeightsSource(node, "reward")

    def refresh() -> bool:
        message = source.latest()
        if message is None:
            return False
        previous = reward.version or resumed_version
        try:
            loaded = reward.load(message)
        except ValueError as err:  # another architecture: keep the current reward
            node.rejections.reject("schema", str(err))
            return False
        if loaded and cfg.reward.resets_critic_on(previous, reward.version):
            agent.reset_critic()
            log.info("first learned reward (v%d) replaces the exploration reward: Q heads re-initialised",
                     reward.version)
        return loaded

    return refresh


def cluster_processes(cfg: TrainConfig, common: list[str], logs: Path) -> list:
    """RoleProcess entries for the reward model (and the scripted teacher) of a learned-reward run."""
    from deploy.supervisor import RoleProcess, role_argv

    if cfg.reward.kind != "learned":
        return []
    processes = [RoleProcess("reward", "reward-0", role_argv("reward-model", *common), restart=True,
                             log_path=logs / "reward-model.log")]
    if cfg.reward.scripted_teacher:
        processes.append(RoleProcess("source", "teacher-0", role_argv("teacher", *common), restart=True,
                                     log_path=logs / "teacher.log"))
    return processes
