"""Process mains of preference learning: ``navistar reward-model`` and ``navistar teacher``.

The reward model's work is :class:`reward_model.server.RewardModelLoop` and the teacher's
:class:`reward_model.sources.TeacherLoop`; here they are served over Zenoh. The serial runner
steps the same loops in one process (:class:`reward_model.sources.InProcessPreferences`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from protocol import Keys
from reward_model.config import RewardModelConfig, TeacherConfig
from runtime.node import Node
from runtime.session import ZenohConfig

log = logging.getLogger("navistar.reward_model")


def run_reward_model(cfg: RewardModelConfig, directory: Path, num_agents: int, time_step: float, keys: Keys,
                     zenoh_cfg: ZenohConfig, node_id: str = "reward-0") -> int:
    """Serve until the supervisor's stop; labels and the last published weights live in ``directory``."""
    import torch

    from reward_model.server import RewardModelServer
    from reward_model.service import RewardModel
    from reward_model.store import LabelStore

    torch.set_num_threads(1)
    model = RewardModel(cfg, num_agents, time_step, LabelStore(directory / "labels.sqlite"))
    model.restore()  # a restarted or resumed service goes on with its labels and serves its last version
    server = RewardModelServer(model, Node("reward", node_id, keys, zenoh_cfg))
    log.info("reward model serving with %d stored labels", len(server.model.labels))
    server.serve()
    return 0


def run_teacher(cfg: TeacherConfig, keys: Keys, zenoh_cfg: ZenohConfig, source_id: str = "teacher-0") -> int:
    """Label queries with the scripted teacher until the supervisor's stop (no torch: it starts in a second)."""
    from reward_model.sources import run_scripted_teacher

    counts = run_scripted_teacher(keys, zenoh_cfg, cfg, source_id)
    log.info("teacher %s done: %s", source_id, counts)
    return 0
