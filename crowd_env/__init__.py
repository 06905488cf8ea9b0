"""Crowd-navigation environment: ORCA-driven humans, a holonomic robot, FOV-limited observations.

``gymnasium.make("navistar/CrowdNav-v0", config=EnvConfig(...))`` gives the
single environment; :class:`CrowdSimBatch` steps many at once for actors.
"""

import gymnasium as gym

from crowd_env.cases import Case, CaseCounter
from crowd_env.config import PRESETS, EnvConfig, RewardConfig, preset
from crowd_env.env import CrowdNavEnv
from crowd_env.sim import BatchStep, CrowdSimBatch, EpisodeSummary

ENV_ID = "navistar/CrowdNav-v0"
if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="crowd_env.env:CrowdNavEnv")

__all__ = [
    "ENV_ID", "PRESETS", "BatchStep", "Case", "CaseCounter", "CrowdNavEnv", "CrowdSimBatch",
    "EnvConfig", "EpisodeSummary", "RewardConfig", "preset",
]
