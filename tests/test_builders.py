"""The method builders (navistar/builders.py): one per method, picked from the run config in one place, and the
public extension point a new method uses (docs/extending.md)."""

from __future__ import annotations

import pytest

from actors.policy import NetworkPolicy, ValuePolicy
from learner.agent import SacAgent
from learner.ppo import PpoAgent
from learner.service import LearnerWorker, OnPolicyWorker
from learner.value import ValueAgent
from navistar.builders import MethodBuilder, SacBuilder, builder_for, registered_method, run_builder
from navistar.runners.hooks import SUMMARY_KEYS, policy_name
from navistar.runners.roles import local_roles, replay_config
from navistar.runners.serial import train
from navistar.training import TrainConfig
from networks.policy import policy_state
from runtime.transport import InProcessHub


def tiny(*overrides: str) -> TrainConfig:
    return TrainConfig.quick().with_overrides([
        "encoder.kind=mlp", "encoder.mlp_width=8", "reward.kind=handcrafted", "learner.actor_hidden=[8]",
        "learner.critic_hidden=[8]", "learner.batch_size=16", "learner.replay_capacity=512", "num_envs=2",
        "warmup_steps=32", "total_env_steps=96", "eval_interval=0", "test_episodes=0", "cluster.num_actors=1",
        *overrides]).replace(time_budget_s=None)


@pytest.mark.parametrize(("overrides", "agent", "worker", "policy", "name"), [
    ((), SacAgent, LearnerWorker, NetworkPolicy, "SAC"),
    (("learner.algorithm=ppo", "learner.ppo.rollout=32"), PpoAgent, OnPolicyWorker, NetworkPolicy, "PPO"),
    (("encoder.kind=sarl",), ValueAgent, LearnerWorker, ValuePolicy, "SARL"),
])
def test_each_method_has_its_builder(tmp_path, overrides, agent, worker, policy, name):
    cfg = tiny(*overrides)
    method = run_builder(cfg)
    made = method.make_agent(cfg.env, cfg.encoder, cfg.learner, cfg.seed)
    assert type(made) is agent and method.agent_class() is agent
    from replay.store import ReplayStore

    hub = InProcessHub(ReplayStore(replay_config(cfg), tmp_path / "replay"))
    assert type(method.make_worker(made, hub, hub, cfg, in_process=True)) is worker
    copy = method.make_policy(cfg.env, cfg.encoder, cfg.learner)
    assert type(copy) is policy and policy_name(cfg) == name
    # The learner's weights and the actor's copy carry the same names (networks.policy spells them once).
    assert set(policy_state(made.policy_modules())) == set(policy_state(copy.policy_modules()))


def test_the_roles_come_from_one_list():
    assert local_roles(tiny()) == [("replay", "replay-0"), ("learner", "learner-0"), ("actor", "actor-0")]
    learned = tiny("reward.kind=learned", "cluster.num_actors=2")
    assert local_roles(learned)[2:] == [("actor", "actor-0"), ("actor", "actor-1"), ("reward", "reward-0"),
                                        ("source", "teacher-0")]


class CountingSac(SacAgent):
    """A toy method's agent: SAC that counts its updates in a class attribute."""

    updates = 0

    def update(self, batch):
        CountingSac.updates += 1
        return super().update(batch)


class CountingPolicy(NetworkPolicy):
    acted = 0

    def act(self, obs, deterministic=False):
        CountingPolicy.acted += 1
        return super().act(obs, deterministic)


class ToyBuilder(MethodBuilder):
    """A toy method through the public extension point: its own agent and actor policy, SAC's worker and replay,
    chosen for runs of the MLP encoder with a 24-unit actor head."""

    name = "toy"

    def selects(self, encoder, learner):
        return encoder.kind == "mlp" and learner.actor_hidden == (24,)

    def agent_class(self):
        return CountingSac

    def make_policy(self, env, encoder, learner, seed=0):
        return CountingPolicy(env, encoder, learner.actor_hidden)


def test_a_toy_method_added_through_the_registry_trains_in_the_serial_placement(tmp_path):
    cfg = tiny("learner.actor_hidden=[24]", "cluster.publish_every=5")  # the actor acts once weights arrive
    assert isinstance(run_builder(cfg), SacBuilder)
    with registered_method(ToyBuilder()) as toy:
        assert run_builder(cfg) is toy and isinstance(builder_for(tiny().encoder, tiny().learner), SacBuilder)
        summary = train(cfg, tmp_path / "run", progress=False)
    assert run_builder(cfg).name == "sac"  # unregistered again
    assert CountingSac.updates == summary["updates"] > 0 and CountingPolicy.acted > 0
    assert tuple(summary) == SUMMARY_KEYS and summary["exit_code"] == 0 and summary["failure"] is None
