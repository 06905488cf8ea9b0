"""The encoder registry (networks/encoders.py): a toy encoder added through it trains and acts (docs/extending.md)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from navistar.runners.serial import train
from navistar.training import TrainConfig
from networks.base import ObservationEncoder
from networks.config import EncoderConfig, StarConfig
from networks.encoders import build_encoder, register_encoder, unregister_encoder
from runtime.config import ConfigError


class RobotStateEncoder(ObservationEncoder):
    """A toy encoder: a linear map of the robot state (it ignores the humans); counts its forward passes."""

    calls = 0

    def __init__(self, width: int) -> None:
        super().__init__()
        self.linear = nn.Linear(8, width)
        self.feature_dim = width

    def forward(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        RobotStateEncoder.calls += 1
        return torch.relu(self.linear(robot))


@pytest.fixture
def toy_kind():
    register_encoder("robot_state", lambda cfg, history, agents: RobotStateEncoder(cfg.star.d_model))
    yield "robot_state"
    unregister_encoder("robot_state")


def test_a_registered_encoder_is_valid_and_built_and_an_unknown_one_is_refused_in_one_line(toy_kind):
    encoder = build_encoder(EncoderConfig(kind=toy_kind, star=StarConfig(d_model=12)), history_length=1, num_agents=6)
    assert isinstance(encoder, RobotStateEncoder) and encoder.feature_dim == 12
    with pytest.raises(ConfigError, match=r"^kind: must be one of \['star', 'srnn', 'mlp', 'robot_state', 'cadrl', "
                                          r"'sarl'\], got 'nope'$"):
        EncoderConfig(kind="nope")
    with pytest.raises(ValueError, match="identifier"):
        register_encoder("not a kind", lambda cfg, history, agents: RobotStateEncoder(4))


def test_an_unregistered_kind_is_refused_again():
    with pytest.raises(ConfigError, match="kind: must be one of"):
        EncoderConfig(kind="robot_state")


def test_a_toy_encoder_added_through_the_registry_trains_in_the_serial_placement(tmp_path, toy_kind):
    cfg = TrainConfig.quick().with_overrides([
        f"encoder.kind={toy_kind}", "encoder.d_model=8", "encoder.num_heads=1", "reward.kind=handcrafted",
        "learner.actor_hidden=[8]", "learner.critic_hidden=[8]", "learner.batch_size=16",
        "learner.replay_capacity=512", "num_envs=2", "warmup_steps=32", "total_env_steps=96", "eval_interval=0",
        "test_episodes=0", "cluster.num_actors=1", "cluster.publish_every=5"]).replace(time_budget_s=None)
    RobotStateEncoder.calls = 0
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["exit_code"] == 0 and summary["failure"] is None and summary["updates"] > 0
    # Each update runs it three times (obs, next obs, target); the actors act through their copy too.
    assert RobotStateEncoder.calls > 3 * summary["updates"]
