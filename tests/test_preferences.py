"""Preference sources over loopback Zenoh: durable labels across SIGKILL, rejections, a small cluster."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from networks.reward import LearnedReward
from protocol import Keys, encode
from protocol.messages import transitions_message
from reward_model.config import RewardModelConfig
from reward_model.server import RewardModelServer
from reward_model.service import RewardModel
from reward_model.sources import PreferenceClient, run_scripted_teacher
from reward_model.store import LabelStore
from runtime.node import Node
from runtime.session import ZenohConfig, open_session
from runtime.transport import ZenohWeightsSource, poll
from tests.conftest import free_port, rollout

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')

REPO = Path(__file__).resolve().parents[1]
SMALL = RewardModelConfig(kind="learned", segment_length=5, first_round_steps=0, round_every_steps=40,
                          queries_per_round=20, train_every_labels=10, train_epochs=3, hidden=(16, 16),
                          query_timeout_s=5.0)


def publish_transitions(node: Node, actor_id: str, steps: int, seed: int = 0) -> int:
    pub = node.publisher(node.keys.transitions(actor_id))
    for seq, arrays in enumerate(rollout(steps, seed=seed)):
        pub.put(encode(transitions_message(actor_id, seq, arrays)))
    return steps


def fetch_query(client: PreferenceClient, node: Node, timeout: float = 20.0, republish=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        message = client.fetch()
        if message is not None and message.type == "preference_query":
            return message
        if republish is not None:
            republish()
        time.sleep(0.2)
    raise AssertionError("no preference query arrived")


def test_acknowledged_label_survives_sigkill_of_the_reward_model(tmp_path):
    """``navistar reward-model`` as its own process: a label it acknowledged is on disk when it is killed."""
    from navistar.training import TrainConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = tmp_path / "run"
    run.mkdir()
    TrainConfig().replace(reward=SMALL.replace(train_every_labels=1000)).with_overrides(
        ["env.num_humans=3"]).save(run / "config.json")
    state = run / "reward_model"
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,)))
    heard: list[str] = []
    router.declare_subscriber(Keys("durable").status("reward", "*"), lambda sample: heard.append(str(sample.key_expr)))
    proc = subprocess.Popen(
        [sys.executable, "-m", "navistar.cli", "reward-model", "--connect", endpoint, "--run-dir", str(run),
         "--run-id", "durable", "--connect-timeout", "5"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=(tmp_path / "rm.log").open("wb"),
        stderr=subprocess.STDOUT)
    node = None
    try:
        assert poll(lambda: bool(heard), 60, 0.1), (tmp_path / "rm.log").read_text()
        node = Node("source", "human-1", Keys("durable"), ZenohConfig(connect=(endpoint,)))
        client = PreferenceClient(node, "human-1")
        query = fetch_query(client, node, republish=lambda: publish_transitions(node, "a0", 20))
        qid = query.meta["query_id"]
        ack = client.send(qid, "right")
        assert ack is not None and ack.meta["accepted"] and ack.meta["query_id"] == qid
        os.kill(proc.pid, signal.SIGKILL)  # right after the acknowledgement
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if node is not None:
            node.close()
        router.close()
    store = LabelStore(state / "labels.sqlite")
    stored = [(lab.query_id, lab.source, lab.label) for lab in store.labels()]
    assert stored == [(qid, "human-1", "right")]
    restarted = RewardModel(SMALL, 4, 0.25, store)  # a restart reloads every label and refuses a resend
    assert restarted.restore() and len(restarted.labels) == 1
    from protocol.messages import preference_label_message

    again = restarted.submit_label(encode(preference_label_message(qid, "human-1", "right")))
    assert not again.meta["accepted"] and again.meta["reason"] == "duplicate"
    store.close()


def test_cluster_reward_model_teacher_and_learner_reward_version_advances(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("prefs")
    model = RewardModel(SMALL, 4, 0.25, LabelStore(tmp_path / "rm" / "labels.sqlite"))
    server = RewardModelServer(model, Node("reward", "reward-0", keys, ZenohConfig(listen=(endpoint,))),
                               republish_every_s=0.5)
    peer = ZenohConfig(connect=(endpoint,))
    actor = Node("actor", "a0", keys, peer)
    learner = Node("learner", "learner-0", keys, peer)
    human = Node("source", "bad-source", keys, peer)
    serving = threading.Thread(target=server.serve, kwargs={"until": time.monotonic() + 60}, daemon=True)
    serving.start()
    teacher_stop = threading.Event()
    teacher = threading.Thread(target=run_scripted_teacher, args=(keys, peer),
                               kwargs={"max_labels": 60, "stop": teacher_stop}, daemon=True)
    reward = LearnedReward(4, SMALL.members, SMALL.hidden)
    weights = ZenohWeightsSource(learner, "reward")
    versions = []

    def learner_sees_progress() -> bool:
        message = weights.latest()
        if message is not None and reward.load(message):
            versions.append(reward.version)
        return len(versions) >= 2

    try:
        publish_transitions(actor, "a0", 60)
        teacher.start()
        client = PreferenceClient(human, "bad-source")
        # A remote source speaking nonsense gets reasons back and breaks nothing.
        ack = client.send_raw(b"NVST garbage that is not a frame")
        assert ack is not None and not ack.meta["accepted"] and ack.meta["reason"] == "malformed"
        ack = client.send("q-made-up", "left")
        assert ack is not None and ack.meta["reason"] == "unknown"
        for i in range(20):
            if poll(learner_sees_progress, timeout=1.0):
                break
            publish_transitions(actor, "a0", 20, seed=i + 1)
        assert len(versions) >= 2 and versions == sorted(set(versions)), versions
        stats = server.model.stats()
        assert stats["labels"] >= 20 and stats["reward_version"] >= versions[-1]
        assert {lab.source for lab in server.model.labels} == {"teacher-0"}
    finally:
        teacher_stop.set()
        if teacher.is_alive() or teacher.ident is not None:
            teacher.join(timeout=10)
        server.node.stop.set()
        serving.join(timeout=10)
        for n in (actor, learner, human):
            n.close()
    assert not serving.is_alive() and not teacher.is_alive()


@pytest.mark.parametrize("label", ["left", "equal", "skip"])
def test_every_label_kind_is_stored_with_its_source(label):
    model = RewardModel(SMALL, 4, 0.25)
    for arrays in rollout(20):
        model.add_transitions(arrays, "a0")
    model.maybe_start_round()
    query = model.next_query("remote-7")
    from protocol.messages import preference_label_message

    ack = model.submit_label(encode(preference_label_message(query.meta["query_id"], "remote-7", label)))
    assert ack.meta["accepted"]
    assert [(lab.source, lab.label) for lab in model.labels] == [("remote-7", label)]


def test_terminal_labeller_renders_the_pair_and_sends_the_key(tmp_path):
    from reward_model.labeller import run_labeller

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys("human")
    server = RewardModelServer(RewardModel(SMALL.replace(train_every_labels=1000), 4, 0.25),
                               Node("reward", "reward-0", keys, ZenohConfig(listen=(endpoint,))))
    serving = threading.Thread(target=server.serve, kwargs={"until": time.monotonic() + 30}, daemon=True)
    serving.start()
    actor = Node("actor", "a0", keys, ZenohConfig(connect=(endpoint,)))
    answers = iter(["x", "r", "e"])
    lines: list[str] = []
    try:
        publish_transitions(actor, "a0", 30)
        assert poll(lambda: server.model.stats()["ready_queries"] >= 2, timeout=10)
        accepted = run_labeller(keys, ZenohConfig(connect=(endpoint,)), "human-0", tmp_path / "png",
                                read=lambda prompt: next(answers), write=lines.append, max_labels=2, gif=True)
    finally:
        server.node.stop.set()
        serving.join(timeout=10)
        actor.close()
    assert accepted == 2
    assert [(lab.source, lab.label) for lab in server.model.labels] == [("human-0", "right"), ("human-0", "equal")]
    images = sorted((tmp_path / "png").glob("*.png"))
    assert len(images) == 2 and all(p.stat().st_size > 1000 for p in images)
    from PIL import Image

    for gif in sorted((tmp_path / "png").glob("*.gif")):  # one frame per robot position, both sides in sync
        with Image.open(gif) as animation:
            assert animation.n_frames >= 2
    assert len(list((tmp_path / "png").glob("*.gif"))) == 2
    text = "\n".join(lines)
    assert "animation:" in text and "image:" in text and "left:" in text and "right:" in text and "stored" in text


def test_learned_reward_cluster_launch_advances_the_learners_reward_version(tmp_path):
    """navistar train with reward.kind=learned (and PEBBLE pre-training): reward model + scripted teacher join."""
    from learner.checkpoint import load_checkpoint
    from navistar.cluster import launch
    from tests.conftest import processes_mentioning, tiny

    run_dir = tmp_path / "run"
    cfg = tiny(total_env_steps=4000, updates_per_step=0.25).with_overrides([
        "reward.kind=learned", "reward.segment_length=10", "reward.first_round_steps=100",
        "reward.round_every_steps=300", "reward.queries_per_round=20", "reward.train_every_labels=20",
        "reward.train_epochs=5", "reward.hidden=[32,32]", "reward.unsupervised_steps=600"])
    code, _ = launch(cfg, run_dir, run_id="learned", progress=False)
    assert code == 0
    payload = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert payload["reward_version"] >= 1
    store = LabelStore(run_dir / "reward_model" / "labels.sqlite")
    labels = store.labels()
    store.close()
    assert len(labels) >= 20 and {lab.source for lab in labels} == {"teacher-0"}
    assert "reward model" in (run_dir / "logs" / "reward-model.log").read_text()
    learner_log = run_dir / "logs" / "learner.log"
    assert learner_log.read_text().count("Q heads re-initialised") == 1  # PEBBLE phase ended
    assert processes_mentioning(str(run_dir)) == []
    # The diagnostics reach the run's status curve: version, held-out accuracy, teacher agreement, outcomes.
    import csv

    with open(run_dir / "cluster_curve.csv") as fh:
        final = list(csv.DictReader(fh))[-1]
    assert float(final["reward_version"]) >= 1 and 0.0 <= float(final["reward_teacher_agreement"]) <= 1.0, final
    assert float(final["arrival_value"]) > 0 > float(final["collision_value"]), final
    # ...and what SAC gets for them after outcome dominance (the learner's status): at least the bound.
    assert float(final["sac_arrival"]) >= float(final["arrival_value"]) > 0, final
    assert float(final["sac_collision"]) <= float(final["collision_value"]) < 0, final

    # Resume: the reward model reloads its labels and republishes; the learner (trained on r̂ already)
    # neither explores nor resets its critic again, and its reward version keeps counting.
    code, _ = launch(cfg.replace(total_env_steps=5000), run_dir, run_id="learned", resume=True, progress=False)
    assert code == 0
    resumed = load_checkpoint(run_dir / "checkpoints" / "last.pt")
    assert resumed["reward_version"] > payload["reward_version"]
    assert resumed["agent"]["num_updates"] > payload["agent"]["num_updates"]
    assert learner_log.read_text().count("Q heads re-initialised") == 1
    assert "reloaded" in (run_dir / "logs" / "reward-model.log").read_text()
    assert processes_mentioning(str(run_dir)) == []


def test_without_labels_the_learner_explores_then_waits_and_the_actors_pause(tmp_path, capsys):
    """PEBBLE's exploration phase has a fixed length: with no preference source the learner stops at the first
    feedback round instead of exploring on (or finishing) without the method's reward, and the actors pause."""
    from learner.checkpoint import load_checkpoint
    from navistar.cluster import launch
    from tests.conftest import processes_mentioning, tiny

    run_dir = tmp_path / "run"
    cfg = tiny(total_env_steps=1_000_000, updates_per_step=0.25, time_budget_s=40.0).with_overrides([
        "reward.kind=learned", "reward.scripted_teacher=false", "reward.first_round_steps=100",
        "reward.unsupervised_steps=600", "reward.hidden=[32,32]"])
    code, _ = launch(cfg, run_dir, run_id="nolabels", progress=False)
    assert code == 0
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["reward_version"] == 0
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "learner waits for the first learned reward" in learner_log
    assert "never received a learned reward" in capsys.readouterr().err
    with open(run_dir / "cluster_curve.csv") as fh:
        rows = list(csv.DictReader(fh))
    waiting = [row for row in rows if float(row["learner_waiting_for_reward"]) == 1]
    assert len(waiting) >= 2, rows
    # Paused: while the learner waits (no sampling), the replay's ratio holds the actors: over the waiting rows
    # the env steps may grow by what was in flight, plus a trickle far below the actors' unpaused rate (here
    # ~200-500 steps/s, the rate of the first row). Measured under CI load: +484 steps in 30 s (16/s) after a
    # start that overshot the ratio (4,828 steps at 10 s): a start can outrun the replay (issue 12's note);
    # this checks the pause that follows, not the start.
    in_flight = 4 * cfg.num_envs * cfg.cluster.send_every * cfg.cluster.num_actors
    first, last = waiting[0], waiting[-1]
    unpaused = float(first["env_steps"]) / float(first["wall_time_s"])
    grew = float(last["env_steps"]) - float(first["env_steps"])
    assert grew <= in_flight + 0.1 * unpaused * (float(last["wall_time_s"]) - float(first["wall_time_s"])), waiting
    assert processes_mentioning(str(run_dir)) == []
