"""The value-network baselines of Table I (CADRL, SARL): joint state, lookahead, training through the runner."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from crowd_env.config import EnvConfig
from navistar.builders import load_policy
from navistar.evaluation import evaluate_policy
from navistar.runners.serial import train
from navistar.training import TrainConfig
from networks.value import CadrlValue, SarlValue, holonomic_actions, joint_state, lookahead_values
from runtime.config import ConfigError


def test_the_action_set_is_crowdnavs():
    actions = holonomic_actions(1.0)
    assert actions.shape == (81, 2) and actions[0].tolist() == [0.0, 0.0]
    speeds = torch.linalg.vector_norm(actions, dim=-1)
    assert speeds.max() == pytest.approx(1.0) and speeds[1] == pytest.approx((math.exp(0.2) - 1) / (math.e - 1))
    assert actions[5].tolist() == pytest.approx([1.0, 0.0])  # direction 0, fastest speed


def test_joint_state_is_rotated_toward_the_goal():
    # goal 2 m along +y, robot moving along +y at 0.5; a human 1 m along +y moving toward the robot
    robot = torch.tensor([[0.0, 2.0, 0.0, 0.5, 1.0, 0.3, 1.0, 0.0]])
    humans = torch.tensor([[[0.0, 1.0, 0.0, -1.0, 0.3]]])
    self_state, pairs, mask = joint_state(robot, humans, torch.tensor([[True]]))
    assert self_state[0].tolist() == pytest.approx([2.0, 1.0, 0.0, 0.3, 0.5, 0.0], abs=1e-6)
    assert pairs[0, 0].tolist() == pytest.approx([1.0, 0.0, -1.0, 0.0, 0.3, 1.0, 0.6], abs=1e-6)
    # nobody observed: a phantom stands in behind the robot (and is the only pair counted)
    _, pairs, mask = joint_state(robot, torch.zeros(1, 2, 5), torch.tensor([[False, False]]))
    assert mask[0].tolist() == [True, False] and pairs[0, 0, 5] == pytest.approx(10.0)


def _zero(net):
    for p in net.parameters():
        torch.nn.init.zeros_(p)
    return net


@pytest.mark.parametrize("net", [CadrlValue, SarlValue])
def test_lookahead_goes_for_the_goal_and_not_into_a_human(net):
    """With V = 0 the choice is the foreseen step's reward: full speed at the goal when the way is free,
    anything but that when a human stands right there."""
    env = EnvConfig()
    actions = holonomic_actions(env.robot_v_pref)
    robot = torch.tensor([[4.0, 0.0, 0.0, 0.0, 1.0, 0.3, 1.0, 0.0]])
    agents = torch.zeros(1, 1, 2, 5)
    agents[0, 0, 1] = torch.tensor([0.0, 3.0, 0.0, 0.0, 0.3])  # a human well off to the side
    visible = torch.ones(1, 1, 2, dtype=torch.bool)
    values = lookahead_values(_zero(net()), agents, visible, robot, actions, env.reward, env.time_step, 0.9)
    assert actions[values.argmax()].tolist() == pytest.approx([1.0, 0.0])
    agents[0, 0, 1] = torch.tensor([0.75, 0.0, 0.0, 0.0, 0.3])  # now 0.15 m beyond a full-speed step
    values = lookahead_values(_zero(net()), agents, visible, robot, actions, env.reward, env.time_step, 0.9)
    assert values[0, 5] == pytest.approx(env.reward.collision)
    assert actions[values.argmax()].tolist() != pytest.approx([1.0, 0.0])
    assert values.max() > values[0, 5]


def test_value_baselines_train_on_the_handcrafted_reward_only():
    with pytest.raises(ConfigError, match=r"^reward\.kind: encoder\.kind=sarl"):
        TrainConfig.preset("quick-sarl").with_overrides(["reward.kind=learned"])
    for name, kind in (("quick-sarl", "sarl"), ("quick-cadrl", "cadrl")):
        cfg = TrainConfig.preset(name)
        assert (cfg.encoder.kind, cfg.reward.kind) == (kind, "handcrafted")
        assert cfg.learner.gamma == pytest.approx(0.9 ** (cfg.env.time_step * cfg.env.robot_v_pref))


@pytest.mark.parametrize("kind", ["sarl", "cadrl"])
def test_a_value_baseline_trains_through_the_runner_and_evaluates(tmp_path, kind):
    """The serial placement (the cluster one: the benchmark test below); the checkpoint evaluates."""
    config = TrainConfig.preset(f"quick-{kind}").with_overrides([
        "env.num_humans=3", "env.time_limit=5.0", "num_envs=4", "warmup_steps=64", "total_env_steps=320",
        "updates_per_step=1.0", "eval_interval=0", "test_episodes=0", "learner.batch_size=32",
        "learner.replay_capacity=2000", "cluster.publish_every=10", "cluster.num_actors=1",
        "encoder.epsilon_decay_updates=50", "cluster.warm_spares=0"]).replace(time_budget_s=None)
    summary = train(config, tmp_path / "run", progress=False)
    assert summary["env_steps"] == 320 and summary["updates"] >= 100
    policy, env = load_policy(tmp_path / "run" / "checkpoints" / "last.pt")
    assert env == config.env
    result = evaluate_policy(policy, env, episodes=4, stream="test", progress=False, name=kind)
    assert result.metrics["episodes"] == 4
    actions = policy({k: np.asarray(v) for k, v in _observation(env).items()})
    # every action is one of the 81 (the lookahead's), at most v_pref fast
    speeds = np.linalg.norm(actions, axis=-1)
    assert np.all(speeds <= env.robot_v_pref + 1e-6)
    assert any(np.allclose(actions[0], a, atol=1e-6) for a in holonomic_actions(env.robot_v_pref).numpy())


def _observation(env: EnvConfig) -> dict:
    from crowd_env.cases import Case
    from crowd_env.sim import CrowdSimBatch

    sim = CrowdSimBatch(env, 2, autoreset=False)
    return sim.reset([Case("test", 0), Case("test", 1)])


@pytest.mark.cluster
def test_the_benchmark_trains_a_value_baseline_through_the_cluster_and_fills_its_cell(tmp_path):
    """navistar benchmark --train cadrl: CrowdNav's settings (quick-cadrl's learner) in a Table I setting,
    trained by the local cluster (actors load the value weights over Zenoh), evaluated into table1."""
    import csv

    from navistar.benchmark import run_benchmark

    out = tmp_path / "bench"
    rows = run_benchmark(out, settings=("fov90",), train=("cadrl",), minutes=0.15, episodes=2, num_envs=2,
                         overrides=["num_envs=4", "warmup_steps=64", "learner.batch_size=32",
                                    "learner.replay_capacity=5000", "cluster.publish_every=10",
                                    "cluster.warm_spares=0", "encoder.epsilon_decay_updates=50"], progress=False)
    cell = next(r for r in rows if r["method"] == "CADRL")
    assert cell["setting"] == "fov90" and int(cell["episodes"]) == 2
    run = out / "cells" / "cadrl-fov90-seed0" / "run"  # the cell (method, setting, seed) trains here
    cfg = TrainConfig.load(run / "config.json")
    assert (cfg.encoder.kind, cfg.reward.kind, cfg.learner.batch_size) == ("cadrl", "handcrafted", 32)
    assert cfg.learner.gamma == pytest.approx(0.9 ** 0.25) and cfg.env.fov_deg == 90.0
    with open(run / "cluster_curve.csv") as fh:
        last = list(csv.DictReader(fh))[-1]
    assert float(last["updates"]) > 0 and float(last["policy_lag"]) < float(last["updates"])  # weights arrived
    assert "| CADRL |" in (out / "table1.md").read_text()
