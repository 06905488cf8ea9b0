"""learner.replicas: data-parallel SAC over Zenoh. A learner and a replica (two Zenoh sessions on loopback, one
thread each) take the update one learner takes on the whole batch; a replica that joins late gets the learner's
state and stays bit-equal to it; the shares, the state and the averaging on constructed inputs."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch
import torch.distributions.normal as normal_module

from crowd_env import EnvConfig
from learner import LearnerConfig, SacAgent, batch_from_message
from learner.replicas import (
    ReplicaFollower,
    ReplicaLeader,
    load_state_arrays,
    share_arrays,
    share_from_message,
    share_sizes,
    state_arrays,
    state_digest,
    weighted_average,
)
from networks.config import EncoderConfig, StarConfig
from protocol import Keys, Message, decode, encode
from runtime.node import Node
from runtime.transport import poll
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0, history_length=2, num_humans=3)
ENCODER = EncoderConfig(kind="star", star=StarConfig(d_model=16, num_heads=2, ff_dim=32))
LEARNER = LearnerConfig(actor_hidden=(32,), critic_hidden=(32,), batch_size=30, max_grad_norm=0.5)
BATCH = 30


class ThreadNoise:
    """``torch.distributions.normal._standard_normal`` for threads that each update on some rows of a batch: the
    n-th call of a thread returns its rows of the n-th noise tensor drawn for the whole batch, so every share gets
    the noise the one learner draws for those transitions."""

    def __init__(self, noise: list[torch.Tensor]) -> None:
        self.noise, self.rows, self.calls = noise, {}, {}

    def give(self, rows: slice) -> None:
        self.rows[threading.get_ident()], self.calls[threading.get_ident()] = rows, 0

    def __call__(self, shape, dtype=None, device=None):
        me = threading.get_ident()
        out = self.noise[self.calls[me]][self.rows[me]]
        self.calls[me] += 1
        assert tuple(shape) == tuple(out.shape), (threading.current_thread().name, shape, out.shape, self.calls[me])
        return out.to(dtype=dtype, device=device).clone()


LOSS_LOCK = threading.Lock()


def one_loss_at_a_time(agent: SacAgent) -> SacAgent:
    """TorchRL's SAC loss switches tensordict's ``composite_lp_aggregate`` mode, a process-wide setting, while it
    samples actions, so two agents in two threads of one process (this test's learner and replica; in a run they
    are two processes) must not compute their losses, or build one, at the same time."""
    for name in ("_critic_graph", "_actor_graph", "reset_critic"):
        inner = getattr(agent, name)

        def locked(*args, _inner=inner, **kwargs):
            with LOSS_LOCK:
                return _inner(*args, **kwargs)

        setattr(agent, name, locked)
    return agent


def _weights(agent: SacAgent) -> list[torch.Tensor]:
    return [t.detach().clone() for t in (*agent.encoder.parameters(), *agent.loss.parameters(),
                                         *agent.target_encoder.parameters())]


def test_shares_split_a_batch_and_travel_as_a_valid_message():
    assert share_sizes(30, 1) == [15, 15] and share_sizes(32, 2) == [11, 11, 10] and share_sizes(5, 0) == [5]
    batch = batch_from_message(random_experience(ENV, 64, seed=3).sample(12))
    reward = torch.arange(12, dtype=torch.float32).reshape(12, 1)
    message = decode(encode(Message("replica_batch", {"epoch": "learner-0.ab", "update": 3, "state": 0},
                                    share_arrays(batch, reward, 4, 9))))
    share, got = share_from_message(message)
    assert torch.equal(got, reward[4:9])
    for key in ("agents", "visible", "robot", "action", ("next", "agents"), ("next", "done"),
                ("next", "terminated")):
        assert torch.equal(share.get(key), batch[4:9].get(key)), key
    parts = [(3, torch.tensor([1.0, 2.0])), (1, torch.tensor([5.0, -2.0]))]
    assert torch.allclose(weighted_average(parts), torch.tensor([2.0, 1.0]))


def test_the_learner_state_travels_whole_and_refuses_another_architecture():
    hub = random_experience(ENV, 128, seed=1)
    torch.manual_seed(0)
    trained = SacAgent(ENV, ENCODER, LEARNER)
    for _ in range(3):
        trained.update(batch_from_message(hub.sample(BATCH)))
    torch.manual_seed(1)
    fresh = SacAgent(ENV, ENCODER, LEARNER)
    assert state_digest(fresh) != state_digest(trained)
    message = decode(encode(Message("learner_state", {"epoch": "learner-0.ab", "version": 3}, state_arrays(trained))))
    load_state_arrays(fresh, message.arrays, message.meta["version"])
    assert state_digest(fresh) == state_digest(trained) and fresh.num_updates == 3
    # ...and the next update of both is the same update (Adam moments and steps came along).
    batch = batch_from_message(hub.sample(BATCH))
    torch.manual_seed(5)
    trained.update(batch)
    torch.manual_seed(5)
    fresh.update(batch)
    assert state_digest(fresh) == state_digest(trained)
    other = SacAgent(ENV, EncoderConfig(kind="star", star=StarConfig(d_model=8, num_heads=2, ff_dim=16)), LEARNER)
    with pytest.raises(ValueError, match=r"learner_state: .* is .*this agent's"):
        load_state_arrays(other, message.arrays, 3)
    with pytest.raises(ValueError, match="missing"):
        load_state_arrays(fresh, {k: v for k, v in message.arrays.items() if not k.startswith("loss.")}, 3)


def test_a_learner_and_a_replica_take_one_learners_update_and_a_late_replica_catches_up(zenoh_pair, monkeypatch):
    listen, connect = zenoh_pair
    hub = random_experience(ENV, 256, seed=1)
    batches = [batch_from_message(hub.sample(BATCH)) for _ in range(5)]
    gen = torch.Generator().manual_seed(7)
    noise = [torch.randn(BATCH, 2, generator=gen) for _ in range(4 * len(batches))]  # 2 draws per update
    shared = ThreadNoise(noise)
    monkeypatch.setattr(normal_module, "_standard_normal", shared)
    keys = Keys("dp")

    # The one learner, on the whole batches.
    shared.give(slice(0, BATCH))
    torch.manual_seed(0)
    one = SacAgent(ENV, ENCODER, LEARNER)
    for batch in batches:
        one.update(batch.clone())
    reference = _weights(one)

    torch.manual_seed(0)
    learner = one_loss_at_a_time(SacAgent(ENV, ENCODER, LEARNER))
    torch.manual_seed(1)  # other initial weights: the replica must be sent the learner's
    replica = one_loss_at_a_time(SacAgent(ENV, ENCODER, LEARNER))
    leader_node = Node("learner", "learner-0", keys, listen)
    replica_node = Node("replica", "replica-1", keys, connect)
    try:
        leader = ReplicaLeader(leader_node, learner, timeout_s=20.0, state_every_s=0.0)
        follower = ReplicaFollower(replica_node, replica, timeout_s=20.0)
        follower.report(force=True)  # listening: asks for the learner's state
        stop = threading.Event()

        def follow() -> None:
            shared.give(slice(BATCH // 2, BATCH))
            while not stop.is_set():
                follower.step(wait_s=0.1)
                follower.report()

        thread = threading.Thread(target=follow, daemon=True)
        thread.start()
        assert poll(lambda: "replica-1" in leader.asking, 20), "the learner never heard the replica ask for its state"
        shared.give(slice(0, BATCH // 2))
        for batch in batches:
            learner.update(batch.clone())
        assert poll(lambda: replica.num_updates == len(batches), 20), replica.num_updates
        assert leader.stats["replica_updates"] == len(batches) and leader.stats["replica_shares_missed"] == 0
        assert leader.stats["replica_states_sent"] == 1 and follower.updates == len(batches)
        # Bit-equal to each other; the one learner's update up to float rounding (sums in another order).
        assert state_digest(replica) == state_digest(learner)
        for mine, ref in zip(_weights(learner), reference, strict=True):
            torch.testing.assert_close(mine, ref, rtol=1e-4, atol=1e-5)

        # PEBBLE's critic reset draws new Q heads on the learner: the replica, in step, must take them too.
        learner.reset_critic()
        learner.update(batches[0].clone())
        assert poll(lambda: replica.num_updates == learner.num_updates, 20), replica.num_updates
        assert leader.stats["replica_states_sent"] == 2 and state_digest(replica) == state_digest(learner)
        stop.set()
        thread.join(timeout=10)

        # Alone (the replica stopped stepping), the learner misses its share once, leaves it out and goes on.
        leader.timeout_s = 0.5
        started = time.monotonic()
        shared.give(slice(0, BATCH // 2))
        learner.update(batches[0].clone())
        shared.give(slice(0, BATCH))
        learner.update(batches[1].clone())
        learner.update(batches[2].clone())
        assert leader.stats["replica_shares_missed"] == 1 and time.monotonic() - started < 5
        assert leader.members == []  # the later updates: on the whole batch, nobody waited for
        # Back, the replica takes the share it had (update 5: its averages are out) and then sees from the
        # learner's status that it was left behind: it asks, is sent the state, and both are equal again.
        leader_node.report("running", {"updates": float(learner.num_updates)}, force=True)
        leader.left_out.clear()
        leader.timeout_s = 20.0
        stop.clear()
        thread = threading.Thread(target=follow, daemon=True)
        thread.start()
        assert poll(lambda: "replica-1" in leader.asking, 20), (replica.num_updates, follower.learner_updates)
        shared.give(slice(0, BATCH // 2))
        for batch in batches[3:5]:
            learner.update(batch.clone())
        assert poll(lambda: replica.num_updates == learner.num_updates, 20), (replica.num_updates, learner.num_updates)
        stop.set()
        thread.join(timeout=10)
        assert state_digest(replica) == state_digest(learner)
        assert leader.stats["replica_states_sent"] == 3
    finally:
        replica_node.close()
        leader_node.close()


def test_a_gradient_on_another_replicas_key_is_refused(zenoh_pair):
    listen, connect = zenoh_pair
    keys = Keys("dpkey")
    torch.manual_seed(0)
    learner = SacAgent(ENV, ENCODER, LEARNER)
    leader_node = Node("learner", "learner-0", keys, listen)
    other = Node("replica", "replica-2", keys, connect)
    try:
        leader = ReplicaLeader(leader_node, learner)
        leader.update_index, leader.members = 0, ["replica-2"]  # as in an update shared with replica-2

        def gradient(sender: str, update: int = 0) -> bytes:
            return encode(Message("gradient", {"epoch": leader.epoch, "update": update, "phase": 0,
                                               "sender": sender, "count": 4}, {"flat": np.zeros(8, np.float32)}))

        other.session.put(keys.replica_gradient("replica-2"), gradient("replica-1"))  # on replica-2's key
        assert poll(lambda: leader_node.rejections.counts["key"] == 1, 10)
        other.session.put(keys.replica_gradient("replica-2"), gradient("replica-2", update=10**9))  # not this one
        other.session.put(keys.replica_gradient("replica-2"), gradient("replica-2"))  # its own: kept
        assert poll(lambda: "replica-2" in leader._grads.get((0, 0), {}), 10)
        assert list(leader._grads) == [(0, 0)] and leader_node.rejections.rejected == 1
    finally:
        other.close()
        leader_node.close()


def _digests(text: str, pattern: str) -> list[tuple[int, str]]:
    import re

    return [(int(u), d) for u, d in re.findall(pattern, text)]


def test_navistar_train_with_a_replica_that_is_killed_ends_in_step_with_the_learner(tmp_path):
    """The cluster starts a replica beside the learner; SIGKILLed mid-run it is restarted, is sent the learner's
    state and takes shares again; at the end the learner and the replica hold the same state, and the run
    tests like any other. The serial placement refuses replicas in one line."""
    from navistar.cluster import launch
    from navistar.runners.serial import train as train_serial
    from runtime.config import ConfigError
    from tests.conftest import processes_mentioning, sigkill_role, tiny

    run_dir = tmp_path / "run"
    # A time budget, not env steps: the restarted replica must find the run still going on a fast machine too.
    cfg = tiny(total_env_steps=10**6, updates_per_step=0.25, time_budget_s=30.0).with_overrides(
        ["cluster.learner_replicas=1", "cluster.warm_spares=0"])
    with pytest.raises(ConfigError, match=r"cluster\.learner_replicas: data-parallel replicas are processes"):
        train_serial(cfg, tmp_path / "serial", progress=False)
    killed: list[int] = []

    def killer() -> None:
        log = run_dir / "logs" / "replica-1.log"
        if poll(lambda: log.exists() and "holds the learner's state" in log.read_text(), 120):
            time.sleep(2.0)  # a few shares in
            killed.extend(sigkill_role(run_dir, "dp", "replica --connect"))

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="dp", progress=False)
    thread.join(timeout=5)
    assert code == 0 and killed, (code, killed)
    assert summary["restarts"] >= 1
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    replica_log = (run_dir / "logs" / "replica-1.log").read_text()
    (learner_end,) = _digests(learner_log, r"learner at update (\d+): state digest (\w+)")
    ends = _digests(replica_log, r"stopped at update (\d+) \(\d+ shares of its own\): state digest (\w+)")
    assert ends and ends[-1] == learner_end, (ends, learner_end)  # the restarted replica, in step at the end
    assert replica_log.count("holds the learner's state") >= 2  # joined, then rejoined after the kill
    shares = [int(n) for n in __import__("re").findall(r"\((\d+) shares of its own\)", replica_log)]
    assert shares[-1] > 0, replica_log[-2000:]
    import csv

    with open(run_dir / "cluster_curve.csv") as fh:  # the run's status curve says how many replicas shared
        assert any(row["replicas"] == "1" for row in csv.DictReader(fh))
    assert processes_mentioning(str(run_dir)) == []


def test_replicas_are_refused_where_no_sac_update_can_be_shared():
    from navistar.training import TrainConfig
    from runtime.config import ConfigError

    for preset in ("quick-ppo", "quick-cadrl"):
        with pytest.raises(ConfigError, match=r"cluster\.learner_replicas: data-parallel replicas split SAC"):
            TrainConfig.preset(preset).with_overrides(["cluster.remote_replicas=2"])
    with pytest.raises(ConfigError, match=r"cluster\.learner_replicas: must be in \[0, 64\]"):
        TrainConfig.quick().with_overrides(["cluster.learner_replicas=-1"])
    assert TrainConfig.quick().with_overrides(["cluster.learner_replicas=2"]).cluster.data_parallel


def test_every_replica_needs_a_share_of_the_batch():
    from navistar.training import TrainConfig
    from runtime.config import ConfigError

    with pytest.raises(ConfigError, match=r"learner\.batch_size: must exceed the 4 replicas"):
        TrainConfig.quick().with_overrides(["cluster.learner_replicas=1", "cluster.remote_replicas=3",
                                            "learner.batch_size=4"])
