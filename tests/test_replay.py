"""Replay store logic and the replay service over real loopback Zenoh."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
import zenoh

from protocol import Keys, Message, decode, encode
from replay.server import ReplayServer
from replay.store import ReplayConfig, ReplayStore
from runtime.node import Node
from runtime.transport import ZenohBatchSource, ZenohExperienceSink, ZenohReplayPace, poll
from tests.conftest import transitions

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')


def batch(n: int, first_id: int = 0) -> Message:
    message = transitions(b=n, t=2, a=3, seed=first_id)
    message.arrays["episode_id"] = np.arange(first_id, first_id + n, dtype=np.int64)
    return message


def test_insert_sample_and_rate_limit():
    store = ReplayStore(ReplayConfig(capacity=100, min_size_to_sample=10, samples_per_insert=2.0, error_buffer=0))
    assert store.sample(4).type == "sample_refused"  # empty
    store.insert(batch(8))
    refused = store.sample(4)
    assert refused.type == "sample_refused" and refused.meta["reason"].startswith("min_size")
    store.insert(batch(8, 8))
    got = store.sample(16)
    assert got.type == "sample" and got.arrays["agents"].shape == (16, 2, 3, 5)
    assert set(got.arrays["episode_id"].tolist()) <= set(range(16))
    assert store.sample(16).type == "sample"  # 32 samples = 2 x 16 inserts
    limited = store.sample(1)
    assert limited.type == "sample_refused" and limited.meta["reason"].startswith("rate_limit")
    store.insert(batch(1, 16))
    assert store.sample(1).type == "sample"


def test_capacity_keeps_newest():
    store = ReplayStore(ReplayConfig(capacity=10, min_size_to_sample=1, samples_per_insert=0))
    for i in range(5):
        store.insert(batch(4, 4 * i))
    assert len(store.buffer) == 10
    ids = store.sample(200).arrays["episode_id"]
    assert ids.min() >= 10 and ids.max() == 19


def test_persist_and_reload(tmp_path):
    cfg = ReplayConfig(capacity=12, min_size_to_sample=1, samples_per_insert=0)
    store = ReplayStore(cfg, tmp_path)
    for i in range(4):
        store.insert(batch(4, 4 * i))  # wraps: keeps ids 4..15
    store.sample(3)
    store.save()
    reloaded = ReplayStore(cfg, tmp_path)
    assert len(reloaded.buffer) == 0  # built empty: restoring is explicit
    assert reloaded.restore() and not reloaded.restore()  # once: the folder's state is its own after that
    assert len(reloaded.buffer) == 12 and reloaded.inserts == 16 and reloaded.samples == 3
    assert reloaded.episodes == store.episodes  # the episode count survives too
    assert sorted(set(reloaded.sample(500).arrays["episode_id"].tolist())) == list(range(4, 16))
    reloaded.insert(batch(4, 16))  # evicts the oldest (4..7) first
    assert sorted(set(reloaded.sample(500).arrays["episode_id"].tolist())) == list(range(8, 20))
    assert len(list(tmp_path.glob("storage-*"))) == 1


def test_episode_ends_are_counted_and_reach_the_learner_in_every_sample():
    store = ReplayStore(ReplayConfig(capacity=100, min_size_to_sample=1, samples_per_insert=0))
    message = batch(6)
    message.arrays["terminated"][:] = [1, 0, 0, 0, 1, 0]
    message.arrays["truncated"][:] = [0, 0, 1, 0, 1, 0]  # ended by the time limit; one row has both
    store.insert(message)
    assert store.episodes == 3 and store.stats()["episodes"] == 3.0
    reply = store.sample(2)
    assert reply.meta["episodes"] == 3
    assert decode(encode(reply)).meta["episodes"] == 3  # a field of the sample schema
    del reply.meta["episodes"]  # optional: a replay that does not count episodes still speaks the schema
    assert "episodes" not in decode(encode(reply)).meta


def test_invalid_config_rejected():
    from runtime.config import ConfigError

    with pytest.raises(ConfigError, match="min_size_to_sample"):
        ReplayConfig(capacity=10, min_size_to_sample=11)


@pytest.fixture
def replay_service(zenoh_pair, tmp_path):
    listen, connect = zenoh_pair
    keys = Keys("test")
    store = ReplayStore(ReplayConfig(capacity=1000, min_size_to_sample=8, samples_per_insert=0), tmp_path / "replay")
    server = ReplayServer(store, Node("replay", "replay-0", keys, listen), expected_dims=(2, 3))
    client = Node("learner", "l0", keys, connect)
    yield server, client
    client.close()
    server.close()


def test_transitions_reach_replay_and_batches_come_back(replay_service):
    server, client = replay_service
    time.sleep(0.3)
    sink = ZenohExperienceSink(client, "actor-0")  # the messages name actor-0: the key must too
    for i in range(4):
        sink.add(batch(4, 4 * i))
    assert poll(lambda: len(server.store.buffer) == 16, 5.0)
    source = ZenohBatchSource(client, "l0", batch_size=8, prefetch=2)
    try:
        sample = source.sample(8, timeout=5.0)
        assert sample is not None and sample.arrays["reward"].shape == (8,)
        assert sample.meta["replay_size"] == 16
    finally:
        source.close()


def test_fuzzed_payloads_are_counted_and_service_survives(replay_service):
    server, client = replay_service
    time.sleep(0.3)
    rng = np.random.default_rng(7)
    pub = client.session.declare_publisher(client.keys.transitions("actor-0"),
                                           congestion_control=zenoh.CongestionControl.BLOCK)
    valid = encode(batch(2))
    sent = 0
    for i in range(2000):
        if i % 2:
            payload = rng.bytes(int(rng.integers(0, 300)))
        else:
            raw = bytearray(valid)
            for _ in range(4):
                raw[int(rng.integers(0, len(raw)))] = int(rng.integers(0, 256))
            payload = bytes(raw)
        pub.put(payload)
        sent += 1
    # Wrong (T, A) for this run: valid message, still rejected.
    pub.put(encode(transitions(b=2, t=5, a=3)))
    # Malformed queries: empty, garbage, and a valid message of the wrong type.
    for payload in (b"", b"garbage", valid):
        replies = list(client.session.get(client.keys.replay_sample, payload=payload, timeout=3.0))
        assert replies and decode(replies[0].ok.payload.to_bytes()).type == "sample_refused"
    pub.put(valid)
    assert poll(lambda: server.node.rejections.rejected + server.store.inserts // 2 >= sent + 2, 10.0)
    assert server.node.rejections.counts["shape"] >= 1
    assert server.node.rejections.rejected >= 1000
    # Still serving.
    for _ in range(5):
        pub.put(valid)
    assert poll(lambda: len(server.store.buffer) >= 8, 5.0)
    replies = list(client.session.get(client.keys.replay_sample, timeout=3.0,
                                      payload=encode(Message("sample_request", {"learner_id": "x", "batch_size": 4}))))
    assert decode(replies[0].ok.payload.to_bytes()).type == "sample"


def test_actors_pause_once_the_replay_falls_silent(zenoh_pair, tmp_path):
    """A killed replay's last 'ahead' must not keep actors streaming into a key nobody stores (chaos bench)."""
    listen, connect = zenoh_pair
    keys = Keys("silent")
    store = ReplayStore(ReplayConfig(capacity=1000, min_size_to_sample=8, samples_per_insert=0), tmp_path / "replay")
    server = ReplayServer(store, Node("replay", "replay-0", keys, listen))
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    actor = Node("actor", "actor-0", keys, connect)
    try:
        pace = ZenohReplayPace(actor, stale_after_s=1.0)
        assert poll(lambda: pace.ahead() <= 0, 10.0), "the replay's status never arrived"
        server.node.stop.set()  # the replay stops reporting (as when it is killed)
        serving.join(timeout=10)
        assert poll(lambda: pace.ahead() == float("inf"), 5.0)
    finally:
        actor.close()


def test_status_acknowledges_each_actors_newest_stored_message():
    store = ReplayStore(ReplayConfig(capacity=100, min_size_to_sample=1, samples_per_insert=0))
    for actor_id, seq in (("actor-0", 0), ("actor-1", 0), ("actor-0", 1), ("actor-0", 2)):
        message = batch(2)
        message.meta.update(actor_id=actor_id, seq=seq)
        store.insert(message)
    stats = store.stats()
    assert stats["acked/actor-0"] == 2.0 and stats["acked/actor-1"] == 0.0
    restarted = batch(2)  # an actor's restart starts its seqs at 0 again: the newest stored message counts
    restarted.meta.update(actor_id="actor-0", seq=0)
    store.insert(restarted)
    assert store.stats()["acked/actor-0"] == 0.0
    for i in range(150):  # a status holds at most 128 entries: the most recently heard actors are kept
        message = batch(1)
        message.meta.update(actor_id=f"a{i}", seq=i)
        store.insert(message)
    stats = store.stats()
    acked = [k for k in stats if k.startswith("acked/")]
    assert len(acked) == 100 and "acked/a149" in stats and "acked/a49" not in stats and len(stats) <= 128


def test_sent_ledger_counts_what_the_replay_has_not_stored():
    from runtime.transport import SentLedger

    ledger = SentLedger(lost_after_s=0.5)
    for seq in range(3):
        ledger.record(seq, 10)
    assert ledger.unacknowledged(None) == 30  # the replay has stored none of ours
    assert ledger.unacknowledged(0) == 20
    assert ledger.unacknowledged(2) == 0
    ledger.record(3, 10)
    ledger.record(4, 10)
    assert ledger.unacknowledged(2) == 20
    time.sleep(0.6)  # never acknowledged (lost on the way, or the replay restarted): it does not hold us for ever
    assert ledger.unacknowledged(2) == 0


class SlowStore(ReplayStore):
    """A replay that falls behind its inbox (as one starved of CPU while a cluster starts)."""

    def insert(self, message: Message) -> int:
        time.sleep(0.1)
        return super().insert(message)


def test_actors_keep_the_ratio_while_the_replay_falls_behind(zenoh_pair, tmp_path):
    """What the replay has not stored yet counts against the room its status reports; the actors' shares of
    it add up to the room (a learned run's start once stored 9,544 transitions where 2,000 were due)."""
    listen, connect = zenoh_pair
    keys = Keys("slowreplay")
    store = SlowStore(ReplayConfig(capacity=10_000, min_size_to_sample=200, samples_per_insert=1.0, error_buffer=0))
    # The replay's session routes (as the supervisor's router does in a cluster): the actors hear each other.
    server = ReplayServer(store, Node("replay", "replay-0", keys, dataclasses.replace(listen, mode="router")))
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    actors = [Node("actor", f"actor-{i}", keys, dataclasses.replace(connect, mode="client")) for i in range(2)]
    sinks = [ZenohExperienceSink(node, node.id) for node in actors]
    paces = [ZenohReplayPace(node, sent=sink.sent) for node, sink in zip(actors, sinks, strict=True)]
    sent = [0, 0]
    try:
        def heard_each_other() -> bool:
            for node in actors:
                node.report("running", {}, force=True)
            return all(p.actors() == 2 for p in paces)

        assert poll(heard_each_other, 10.0), "the actors never heard each other"
        deadline = time.monotonic() + 4.0
        while time.monotonic() < deadline:
            for i, (node, sink, pace) in enumerate(zip(actors, sinks, paces, strict=True)):
                if pace.ahead() <= 0:
                    message = batch(10)
                    message.meta.update(actor_id=node.id, seq=sent[i] // 10)
                    sink.add(message)
                    sent[i] += 10
            time.sleep(0.005)
        # The room, plus half of it, plus one message per actor: each actor takes its share of the room that is
        # left, so one whose messages were stored first gets more than half of the whole (CI saw 110 + 120 = 230;
        # a per-actor budget would be exact: issue 12's note). Without the ledger: 8,800.
        assert 200 <= sum(sent) <= 200 + 100 + 2 * 10, sent
        assert poll(lambda: store.inserts == sum(sent), 10.0)
        assert poll(lambda: all(p.ahead() > 0 for p in paces), 5.0)  # all stored, no room: paused
        store.samples = store.inserts + 100  # the learner caught up and beyond: room for 100 more, they go on
        assert poll(lambda: all(p.ahead() <= 0 for p in paces), 5.0)
    finally:
        for node in actors:
            node.close()
        server.node.stop.set()
        serving.join(timeout=10)
