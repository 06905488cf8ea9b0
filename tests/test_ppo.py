"""The STAR+PPO baseline: GAE and episode chaining on hand-computed cases, the replay's on-policy reads, the
agent's ratio and log-probabilities, the worker's versions, the configs, and a run through the serial runner."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from actors.worker import ActorConfig, ActorWorker
from learner.batches import batch_from_message
from learner.ppo import PpoAgent, gae, successors
from learner.service import OnPolicyWorker
from navistar.builders import agent_from_checkpoint, build_policy, load_policy
from navistar.evaluation import evaluate_policy
from navistar.runners.serial import train
from navistar.training import TrainConfig
from protocol import ProtocolError, decode, encode
from protocol.codec import Message
from protocol.messages import transitions_message
from replay.store import ReplayConfig, ReplayStore
from runtime.config import ConfigError
from runtime.transport import InProcessHub

T, A = 1, 4


def _arrays(n: int, version: int = 1, episode: int = 0, first_step: int = 0, seed: int = 0) -> dict[str, np.ndarray]:
    """``n`` consecutive transitions of one episode whose observations chain (next obs = the following obs)."""
    rng = np.random.default_rng(seed)
    agents = rng.normal(size=(n + 1, T, A, 5)).astype(np.float32)
    robot = rng.normal(size=(n + 1, 8)).astype(np.float32)
    return {
        "agents": agents[:-1], "visible": np.ones((n, T, A), np.uint8), "robot": robot[:-1],
        "action": rng.uniform(-0.5, 0.5, (n, 2)).astype(np.float32), "reward": rng.normal(size=n).astype(np.float32),
        "reward_components": np.zeros((n, 5), np.float32), "next_agents": agents[1:],
        "next_visible": np.ones((n, T, A), np.uint8), "next_robot": robot[1:],
        "terminated": np.zeros(n, np.uint8), "truncated": np.zeros(n, np.uint8),
        "episode_id": np.full(n, episode, np.int64), "step": np.arange(first_step, first_step + n, dtype=np.int32),
        "policy_version": np.full(n, version, np.int64),
    }


def _concat(*parts: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_gae_follows_each_episode_through_a_shuffled_rollout():
    """Two actors' episodes with the same id and steps, interleaved and shuffled: each transition chains to its
    own successor only; the hand-computed advantages hold (gamma 0.9, lambda 0.5)."""
    a, b = _arrays(3, seed=1), _arrays(2, seed=2)  # actor 1: steps 0-2 (then a collision); actor 2: steps 0-1
    a["terminated"][2] = 1
    b["truncated"][1] = 1  # a timeout: its estimate stops at V(s')
    rollout = _concat(a, b)
    order = np.array([4, 0, 3, 2, 1])
    shuffled = {k: v[order] for k, v in rollout.items()}
    succ = successors(shuffled)
    # rows (after shuffling): 0 = b1, 1 = a0, 2 = b0, 3 = a2, 4 = a1
    assert succ.tolist() == [-1, 4, 0, -1, 3]
    r = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    v = np.array([0.5, 0.1, 0.2, 0.3, 0.4])
    nv = np.array([2.0, 0.4, 0.5, 9.0, 0.3])
    adv = gae(r, v.copy(), nv, shuffled["terminated"].astype(float), shuffled["truncated"].astype(float),
              shuffled["step"], succ, 0.9, 0.5)
    d = r + 0.9 * nv * (1 - shuffled["terminated"]) - v
    a2 = d[3]  # collision: r - V(s), no bootstrap
    assert d[3] == pytest.approx(4.0 - 0.3)
    a1 = d[4] + 0.45 * a2
    a0 = d[1] + 0.45 * a1
    b1 = d[0]  # timeout: r + gamma V(s') - V(s)
    b0 = d[2] + 0.45 * b1
    assert adv == pytest.approx(np.array([b1, a0, b0, a2, a1]))


def test_a_transition_whose_successor_is_not_in_the_rollout_stops_at_its_next_value():
    part = _arrays(2, first_step=5)
    succ = successors(part)
    assert succ.tolist() == [1, -1]
    adv = gae(np.ones(2), np.zeros(2), np.ones(2), np.zeros(2), np.zeros(2), part["step"], succ, 0.5, 1.0)
    assert adv.tolist() == pytest.approx([1.5 + 0.5 * 1.5, 1.5])


def _store(capacity: int = 100) -> ReplayStore:
    return ReplayStore(ReplayConfig(capacity=capacity, min_size_to_sample=1, samples_per_insert=1.0,
                                    error_buffer=4.0, memory_mapped=False))


def test_recent_reads_return_the_fresh_transitions_in_order_once_and_consume_what_they_scan():
    store = _store()
    store.insert(transitions_message("a", 0, _arrays(6, version=0)))  # warm-up: never on-policy
    store.insert(transitions_message("a", 1, _arrays(5, version=3, episode=1)))
    store.insert(transitions_message("b", 0, _arrays(4, version=2, episode=2)))  # an older policy's
    store.insert(transitions_message("b", 1, _arrays(4, version=3, episode=3)))
    first = store.recent(0, 3, 7)
    assert first.type == "sample" and first.meta["cursor"] == 17  # 6 + 5 + 4 + the first 2 of the last 4
    assert first.arrays["episode_id"].tolist() == [1] * 5 + [3] * 2
    assert first.arrays["step"].tolist() == [0, 1, 2, 3, 4, 0, 1]
    assert store.samples == 17 and store.ahead() == 19 - 17 - 4  # actors may run error_buffer past the reads
    second = store.recent(first.meta["cursor"], 3, 7)
    assert second.arrays["step"].tolist() == [2, 3] and second.meta["cursor"] == 19
    refused = store.recent(19, 3, 7)
    assert refused.type == "sample_refused" and refused.meta["reason"].startswith("no_recent")
    assert store.recent(0, 4, 7).type == "sample_refused" and store.samples == 19  # all scanned: consumed


def test_recent_reads_skip_what_the_ring_overwrote_and_survive_a_reload(tmp_path):
    store = ReplayStore(ReplayConfig(capacity=10, min_size_to_sample=1, samples_per_insert=1.0, error_buffer=0.0),
                        tmp_path)
    for i in range(4):  # 16 inserts into 10 slots: the first 6 are gone
        store.insert(transitions_message("a", i, _arrays(4, version=i + 1, episode=i)))
    reply = store.recent(0, 1, 100)
    assert reply.meta["cursor"] == 16 and reply.arrays["episode_id"].tolist() == [1, 1, 2, 2, 2, 2, 3, 3, 3, 3]
    store.save()
    reloaded = ReplayStore(store.config, tmp_path)
    assert reloaded.restore()
    assert reloaded.recent(13, 4, 100).arrays["step"].tolist() == [1, 2, 3]  # inserts 13-15 (0-based numbers)
    reloaded.insert(transitions_message("a", 9, _arrays(2, version=7, episode=9)))
    reply = reloaded.recent(0, 7, 100)
    assert reply.arrays["episode_id"].tolist() == [9, 9] and reply.meta["cursor"] == 18


def test_the_on_policy_request_fields_are_validated():
    ok = Message("sample_request", {"learner_id": "learner-0", "batch_size": 8, "after": 12, "min_version": 3})
    assert decode(encode(ok)).meta["after"] == 12
    for field, bad in (("after", -1), ("min_version", -5), ("after", 1.5)):
        with pytest.raises(ProtocolError):
            encode(Message("sample_request", {"learner_id": "learner-0", "batch_size": 8, field: bad}))


def _ppo_config(**learner) -> TrainConfig:
    return TrainConfig.preset("quick-ppo").with_overrides([
        "env.num_humans=3", "env.time_limit=5.0", "num_envs=4", "learner.batch_size=32", "learner.ppo.rollout=64",
        "learner.ppo.epochs=2", "learner.replay_capacity=2000", "cluster.num_actors=1", "cluster.warm_spares=0",
        "eval_interval=0", "test_episodes=0", *[f"learner.{k}={v}" for k, v in learner.items()]])


def test_the_first_minibatch_of_a_rollout_has_ratio_one_and_saturated_actions_score_finitely():
    cfg = _ppo_config()
    agent = PpoAgent(cfg.env, cfg.encoder, cfg.learner)
    arrays = _arrays(32)
    arrays["agents"] = np.zeros((32, T, cfg.env.num_humans + 1, 5), np.float32)
    arrays["next_agents"] = arrays["agents"].copy()
    arrays["visible"] = arrays["next_visible"] = np.ones((32, T, cfg.env.num_humans + 1), np.uint8)
    arrays["action"][:4] = cfg.env.robot_v_pref  # on the bound, where a float32 tanh sample can land
    rollout = agent.prepare(batch_from_message(Message("sample", {}, arrays)), arrays)
    assert torch.isfinite(rollout.get("action_log_prob")).all()
    stats = agent.update(rollout)
    assert abs(stats["kl_approx"]) < 1e-5 and stats["clip_fraction"] == 0.0  # same weights: ratio 1
    assert agent.num_updates == 1


def test_the_worker_learns_only_from_the_current_policys_transitions():
    cfg = _ppo_config()
    agent = PpoAgent(cfg.env, cfg.encoder, cfg.learner)
    store = _store(2000)
    hub = InProcessHub(store)
    worker = OnPolicyWorker(agent, hub, hub, read_timeout_s=0.0)
    actor = ActorWorker("actor-0", cfg.env, ActorConfig(num_envs=4, send_every=4),
                        build_policy(cfg.env, cfg.encoder, cfg.learner, seed=1), hub,
                        hub.weights_source("policy"), seed=1)
    for _ in range(8):  # 8 steps of 4 envs: warm-up transitions (version 0), before any weights reach the actor
        actor.step()
    read: list[np.ndarray] = []
    original = hub.recent
    hub.recent = lambda *args: read.append(args[1]) or original(*args)  # the versions asked for
    sizes = set()
    while agent.num_updates < 8:
        actor.step()
        if worker.step() and worker._rollout is not None:
            sizes.add(int(worker._rollout.get("action_log_prob").shape[0]))
    # one rollout of 64 = 2 epochs x 2 minibatches per version: 4 updates per version, then the next is published
    assert worker.policy_version == 9 and set(read) == {1, 5}
    assert worker.dropped >= 8 * 4 and sizes == {64}  # at least the warm-up steps
    assert worker.stats()["sample_age"] == 0.0


def test_ppo_configs_are_checked():
    cfg = TrainConfig.preset("quick-ppo")
    assert (cfg.learner.algorithm, cfg.encoder.kind, cfg.reward.kind) == ("ppo", "star", "handcrafted")
    with pytest.raises(ConfigError, match=r"^reward\.kind: learner\.algorithm=ppo"):
        cfg.with_overrides(["reward.kind=learned"])
    with pytest.raises(ConfigError, match=r"^learner\.algorithm: ppo"):
        cfg.with_overrides(["encoder.kind=sarl"])
    with pytest.raises(ConfigError, match=r"^learner\.ppo\.rollout: must be >= batch_size 256"):
        cfg.with_overrides(["learner.ppo.rollout=100"])  # below batch_size 256
    with pytest.raises(ConfigError, match=r"^learner\.ppo\.gae_lambda: must be in \[0, 1\]"):
        cfg.with_overrides(["learner.ppo.gae_lambda=1.5"])
    assert TrainConfig.quick().with_overrides(["learner.batch_size=4096"]).learner.ppo.rollout == 2048  # sac


@pytest.mark.parametrize("encoder", ["star", "srnn"])
def test_ppo_trains_through_the_serial_runner_and_its_checkpoint_evaluates(tmp_path, encoder):
    config = _ppo_config().with_overrides([f"encoder.kind={encoder}", "total_env_steps=400"]).replace(
        time_budget_s=None)
    summary = train(config, tmp_path / "run", progress=False)
    assert summary["env_steps"] >= 400 and summary["updates"] >= 4
    agent, extra = agent_from_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert isinstance(agent, PpoAgent) and extra["policy_version"] == agent.num_updates + 1
    policy, env = load_policy(tmp_path / "run" / "checkpoints" / "last.pt")
    result = evaluate_policy(policy, env, episodes=4, stream="test", progress=False, name="ppo")
    assert result.metrics["episodes"] == 4


@pytest.mark.cluster
def test_the_benchmark_trains_srnn_with_ppo_through_the_cluster_into_the_papers_srnn_row(tmp_path):
    """navistar benchmark --train srnn-ppo: DSRNN's SRNN trained by PPO (quick-ppo's learner) in the local
    cluster (the learner reads rollouts over Zenoh), evaluated into Table I's SRNN row."""
    import csv

    from navistar.benchmark import run_benchmark

    out = tmp_path / "bench"
    rows = run_benchmark(out, settings=("fov90",), train=("srnn-ppo",), minutes=0.15, episodes=2, num_envs=2,
                         overrides=["num_envs=4", "learner.batch_size=32", "learner.ppo.rollout=64",
                                    "learner.ppo.epochs=2", "learner.replay_capacity=5000", "cluster.warm_spares=0"],
                         progress=False)
    cell = next(r for r in rows if r["method"] == "SRNN")
    assert cell["setting"] == "fov90" and int(cell["episodes"]) == 2 and cell["paper_social_score"]
    run = out / "cells" / "srnn-ppo-fov90-seed0" / "run"
    cfg = TrainConfig.load(run / "config.json")
    assert (cfg.learner.algorithm, cfg.encoder.kind, cfg.reward.kind, cfg.warmup_steps) == ("ppo", "srnn",
                                                                                            "handcrafted", 0)
    with open(run / "cluster_curve.csv") as fh:
        last = list(csv.DictReader(fh))[-1]
    assert float(last["updates"]) >= 4  # at least one rollout was read over Zenoh and trained on
    assert "| SRNN |" in (out / "table1.md").read_text()
