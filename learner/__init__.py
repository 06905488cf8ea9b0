"""The SAC learner: agent (shared encoder, twin Q, tanh-normal actor), pluggable reward, checkpoints."""

from learner.agent import Policy, SacAgent, load_policy
from learner.batches import batch_from_message, obs_to_tensors
from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.config import LearnerConfig
from learner.rewards import ConstantReward, EnvironmentReward, RewardFunction

__all__ = [
    "ConstantReward", "EnvironmentReward", "LearnerConfig", "Policy", "RewardFunction", "SacAgent",
    "batch_from_message", "load_checkpoint", "load_policy", "obs_to_tensors", "save_checkpoint",
]
