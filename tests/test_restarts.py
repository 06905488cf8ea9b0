"""Restarts that lose nothing and say everything (issue 31): policy versions across a learner restart, a learner
that survives a read-only run folder, resumed accounting."""

from __future__ import annotations

import logging
import time

import pytest
import torch

from crowd_env import EnvConfig
from learner import LearnerConfig, SacAgent
from learner.config import LearnerLoopConfig
from learner.main import LearnerLoop
from learner.service import LearnerWorker
from networks.config import EncoderConfig, MlpConfig
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0)
ENCODER = EncoderConfig(kind="mlp", mlp=MlpConfig(width=8))
LEARNER = LearnerConfig(actor_hidden=(16,), critic_hidden=(16,), batch_size=16, replay_capacity=256)


@pytest.fixture(scope="module")
def hub():
    return random_experience(ENV, 128, seed=3)


def learner_loop(hub, checkpoint, writer=None, publish_every: int = 5) -> LearnerLoop:
    torch.manual_seed(0)
    agent = SacAgent(ENV, ENCODER, LEARNER)
    worker = LearnerWorker(agent, hub, hub, publish_every=publish_every, sample_timeout_s=0.0)
    cfg = LearnerLoopConfig(checkpoint_every_updates=20, checkpoint_every_s=1e9, publish_every=publish_every,
                            log_every_updates=1)
    return LearnerLoop(agent, worker, cfg, checkpoint, report=lambda state, stats: None,
                       reject=lambda kind, text: None, writer=writer)


def steps(loop: LearnerLoop, n: int) -> None:
    for _ in range(n):
        assert loop.step()


def test_policy_versions_never_go_back_across_learner_restarts(hub, tmp_path):
    """A learner killed 15 updates after its checkpoint restarts from it: its weights must still be newer than
    what the actors hold (they ignore a version they have passed), so they act with them at once."""
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    actor_weights = hub.weights_source("policy")  # what an actor keeps: the newest version it has seen
    first = learner_loop(hub, checkpoint)
    steps(first, 35)  # checkpoint at 20; versions 5 ... 35 published
    assert actor_weights.latest().meta["version"] == 35
    del first  # SIGKILL: no final checkpoint

    second = learner_loop(hub, checkpoint)
    assert second.restore() and second.agent.num_updates == 20
    assert second.stats()["policy_version"] == 35  # what the actors hold: no negative policy lag while it catches up
    steps(second, 5)  # the first publication of the restarted learner
    fresh = actor_weights.latest()
    assert fresh is not None and fresh.meta["version"] > 35
    steps(second, 15)  # 40 updates: checkpoint, its version offset kept in it
    version = actor_weights.latest().meta["version"]
    del second

    published = checkpoint.with_name("published.json")
    published.unlink()  # even without the record the checkpoint's offset keeps later versions above its own
    third = learner_loop(hub, checkpoint)
    assert third.restore() and third.agent.num_updates == 40
    steps(third, 5)
    assert actor_weights.latest().meta["version"] > version


def test_a_fresh_learner_restarted_before_its_first_checkpoint_continues_the_versions(hub, tmp_path):
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    first = learner_loop(hub, checkpoint)
    steps(first, 5)
    assert not checkpoint.exists()
    second = learner_loop(hub, checkpoint)
    assert not second.restore()  # nothing to resume from ...
    steps(second, 5)
    assert second.worker.policy_version > 5  # ... but its versions still pass its predecessor's


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the raw writer's thread dies
def test_a_tensorboard_writer_that_fails_costs_curve_points_not_the_learner(hub, tmp_path, caplog):
    """The run folder turns read-only (or full) under TensorBoard's open event file: the learner warns once,
    trains on, and writes TensorBoard again when the disk is back."""
    from torch.utils.tensorboard import SummaryWriter

    from learner.main import GuardedWriter

    tb = tmp_path / "tb"
    raw = SummaryWriter(str(tb))
    raw.add_scalar("x", 1.0, 0)
    raw.flush()
    events = next(tb.glob("events.out.tfevents.*"))
    events.unlink()
    events.mkdir()  # every later flush of this event file fails with an OSError, as on a read-only disk
    raw.add_scalar("x", 2.0, 1)
    with pytest.raises(OSError):
        raw.flush()  # what killed the learner (issue 31)

    broken = SummaryWriter(str(tb))
    broken_events = next(p for p in tb.glob("events.out.tfevents.*") if p != events)
    broken_events.unlink()
    broken_events.mkdir()
    reopened: list[SummaryWriter] = []

    def reopen() -> SummaryWriter:
        reopened.append(SummaryWriter(str(tmp_path / "tb2")))
        return reopened[-1]

    writer = GuardedWriter(broken, reopen=reopen, retry_s=0.0)
    loop = learner_loop(hub, tmp_path / "checkpoints" / "last.pt", writer=writer)
    with caplog.at_level(logging.WARNING, logger="navistar.learner"):
        for _ in range(3):
            assert loop.step()
            writer.flush()
    warnings = [r.getMessage() for r in caplog.records if "TensorBoard write failed" in r.getMessage()]
    assert len(warnings) == 1 and "training continues" in warnings[0], warnings
    assert loop.agent.num_updates == 3 and reopened  # trained on; a new writer replaced the broken one
    writer.close()
    assert any((tmp_path / "tb2").glob("events.out.tfevents.*"))


# ------------------------------------------------------------------ start failures: one line, exit 2, folder as it was
def tree(folder) -> dict[str, bytes]:
    """Every file under ``folder`` and its bytes (what 'left as it was' compares)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()} \
        if folder.exists() else {}


def refused(capsys, argv: list[str]) -> str:
    """Run ``navistar ARGV`` in this process: it must exit 2 with one line on stderr (returned)."""
    from navistar.cli import main

    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, (code, err)
    return err


def test_an_invalid_run_id_is_refused_before_the_run_folder_is_written(tmp_path, capsys):
    run_dir = tmp_path / "run"
    argv = ["train", "--run-id", "bad id!", "--run-dir", str(run_dir), "--no-progress"]
    assert "--run-id: 'bad id!' must be 1-64 characters" in refused(capsys, argv)
    assert not run_dir.exists()
    assert "--run-id" in refused(capsys, argv)  # the same command again: the same answer, not "already holds a run"


@pytest.mark.parametrize("listen", ["busy", "tls/8.8.8.8:7447"])
def test_a_router_endpoint_that_cannot_be_bound_is_refused_before_anything_is_written(tmp_path, capsys, listen):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}" if listen == "busy" else listen
        run_dir = tmp_path / "run"
        run_dir.mkdir()
        (run_dir / "notes.txt").write_text("mine")
        err = refused(capsys, ["train", "--run-dir", str(run_dir), "--no-progress",
                               "--set", f"cluster.listen={endpoint}"])
    assert f"cluster.listen: the router cannot listen on {endpoint}" in err
    assert tree(run_dir) == {"notes.txt": b"mine"}  # no config.json, no secrets/


def star_checkpoint_in_an_mlp_run(run_dir):
    from navistar.builders import make_agent
    from navistar.training import TrainConfig

    star = TrainConfig.quick().with_overrides(["reward.kind=handcrafted"])
    mlp = star.with_overrides(["encoder.kind=mlp"])
    mlp.save(run_dir / "config.json")
    make_agent(star.env, star.encoder, star.learner, 0).save_checkpoint(run_dir / "checkpoints" / "last.pt")
    return run_dir


@pytest.mark.parametrize("placement", ["serial", "cluster"])
def test_resuming_another_runs_checkpoint_is_refused_before_anything_starts(tmp_path, capsys, placement):
    import time

    run_dir = star_checkpoint_in_an_mlp_run(tmp_path / "run")
    before = tree(run_dir)
    started = time.monotonic()
    err = refused(capsys, ["train", "--resume", "--run-dir", str(run_dir), "--no-progress", "--minutes", "9",
                           *(["--serial"] if placement == "serial" else [])])
    assert "another run's, this run cannot continue it: encoder.kind='star' (run: 'mlp')" in err, err
    assert tree(run_dir) == before  # no logs/, no replay/, config.json not rewritten by --minutes
    assert time.monotonic() - started < 10  # refused, not started (the cluster took 12-14 s to refuse it)


def test_a_cluster_resume_of_a_damaged_checkpoint_is_refused_before_anything_starts(tmp_path, capsys):
    run_dir = star_checkpoint_in_an_mlp_run(tmp_path / "run")
    last = run_dir / "checkpoints" / "last.pt"
    raw = bytearray(last.read_bytes())
    raw[len(raw) // 2] ^= 0x01
    last.write_bytes(bytes(raw))
    before = tree(run_dir)
    err = refused(capsys, ["train", "--resume", "--run-dir", str(run_dir), "--no-progress"])
    assert str(last) in err and ("sha256" in err or "not a readable checkpoint" in err), err
    assert tree(run_dir) == before


def test_a_checkpoint_without_its_digest_is_refused_and_a_trusted_one_can_get_it(tmp_path, capsys):
    from learner.checkpoint import CheckpointError, load_checkpoint
    from navistar.cli import main

    torch.manual_seed(0)
    path = SacAgent(ENV, ENCODER, LEARNER).save_checkpoint(tmp_path / "last.pt")
    payload = torch.load(path, weights_only=True)
    del payload["sha256"]
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="it has no sha256 digest"):
        load_checkpoint(path)
    err = refused(capsys, ["evaluate", str(path), "--episodes", "1", "--no-progress"])
    assert "no sha256 digest" in err and f"navistar add-digest {path}" in err
    assert main(["add-digest", str(path)]) == 0
    assert load_checkpoint(path)["agent"]["num_updates"] == 0


@pytest.fixture
def read_only_folder(tmp_path):
    """A read-only tmpfs at tmp_path/ro (skipped where this machine does not let the test mount one)."""
    import subprocess

    mount = tmp_path / "ro"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(mount)], capture_output=True,
                          text=True, timeout=30, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_evaluate_refuses_a_json_path_it_cannot_write_before_the_work(read_only_folder, capsys):
    from navistar.cli import main

    out = read_only_folder / "orca.json"
    assert main(["evaluate", "--policy", "orca", "--episodes", "2", "--no-progress", "--json", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"navistar evaluate: error: --json: read-only file system: cannot write {out}\n"
    assert captured.out == ""  # refused before the evaluation, not after printing its table


def test_a_new_run_folder_on_a_read_only_disk_is_one_line_and_exit_2(read_only_folder, capsys):
    for placement in ([], ["--serial"]):
        err = refused(capsys, ["train", "--run-dir", str(read_only_folder / "run"), "--no-progress", *placement])
        assert "read-only file system" in err and "run" in err, err
    assert tree(read_only_folder) == {}


# ------------------------------------------------------------------ a resumed run continues its curve and its totals
def test_a_resumed_run_continues_its_curve_and_its_totals(tmp_path):
    """The supervisor was killed at 9,288 env steps and 700 updates (the learner's checkpoint at 600) and the run
    resumed: its actors count from 0 again, the learner from its checkpoint; the curve and summary go on."""
    import csv

    from deploy.monitor import RunMonitor

    curve = tmp_path / "cluster_curve.csv"
    first = RunMonitor(curve, curve_every_s=3600.0, progress=False)
    first.record_status("learner", "learner-0", "running", {"updates": 700.0})
    first.record_status("actor", "actor-0", "running", {"env_steps": 9288.0})
    first._started -= 300.0  # five minutes into the run
    first.log_curve()
    with open(curve, "a") as fh:
        fh.write("301,9300,70")  # a row torn by the kill: skipped

    resumed = RunMonitor(curve, curve_every_s=3600.0, progress=False, resumed=True)
    assert resumed.summary()["env_steps"] == 9288.0 and resumed.summary()["updates"] == 700.0
    resumed.record_status("learner", "learner-0", "running", {"updates": 600.0})  # from its checkpoint
    resumed.record_status("actor", "actor-0", "running", {"env_steps": 20224.0})
    s = resumed.summary()
    assert (s["env_steps"], s["updates"], s["learner_updates_lost"]) == (29512.0, 700.0, 100.0)
    resumed.close()
    with open(curve) as fh:
        rows = [r for r in csv.DictReader(fh) if r["updates"] and r.get("learner_updates_lost")]
    assert float(rows[-1]["wall_time_s"]) >= 300.0 and float(rows[-1]["env_steps"]) == 29512.0
    assert float(rows[-1]["updates"]) == 700.0 and float(rows[-1]["learner_updates_lost"]) == 100.0


# ------------------------------------------------------------------ no silent member
@pytest.mark.cluster
def test_a_client_role_says_when_its_router_is_gone_and_when_it_is_back(caplog):
    import time

    from protocol import Keys
    from runtime.node import Node
    from runtime.session import ZenohConfig, open_session
    from runtime.transport import poll
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,)))
    node = Node("actor", "actor-remote-0", Keys("watch"), ZenohConfig(mode="client", connect=(endpoint,)))
    said = lambda text: [r.getMessage() for r in caplog.records if text in r.getMessage()]  # noqa: E731
    try:
        with caplog.at_level(logging.WARNING, logger="runtime.node"):
            time.sleep(1.0)
            assert not said("lost the Zenoh router")  # connected: nothing to say
            router.close()
            assert poll(lambda: said(f"actor/actor-remote-0: lost the Zenoh router at {endpoint}"), 10), caplog.text
            router = open_session(ZenohConfig(mode="router", listen=(endpoint,)))
            assert poll(lambda: said(f"actor/actor-remote-0: rejoined the Zenoh router at {endpoint}"), 30), \
                caplog.text
    finally:
        node.close()
        router.close()


def test_messages_that_never_reached_the_replay_are_counted_across_its_restart(tmp_path):
    from protocol.messages import transitions_message
    from replay.store import ReplayConfig, ReplayStore
    from tests.conftest import transitions

    cfg = ReplayConfig(capacity=100, min_size_to_sample=1, samples_per_insert=0)
    arrays = transitions(b=4, t=2, a=3).arrays
    store = ReplayStore(cfg, tmp_path)
    for seq in (0, 1):
        store.insert(transitions_message("actor-0", seq, arrays))
    store.save()  # the snapshot ...
    store.insert(transitions_message("actor-0", 2, arrays))  # ... and a message stored after it, lost with the kill
    del store  # SIGKILL; the actor's messages 3 and 4 go out while no replay listens
    restarted = ReplayStore(cfg, tmp_path)
    assert restarted.restore() and len(restarted.buffer) == 8
    fifth = transitions_message("actor-0", 5, arrays)
    restarted.insert(fifth)
    assert (restarted.missed_messages, restarted.missed_transitions) == (3, 12)
    assert restarted.stats()["missed_transitions"] == 12.0
    # The actor resends what it held after the acknowledgement the restarted replay restored (seq 1) ...
    for seq in (2, 3):
        assert restarted.insert(transitions_message("actor-0", seq, arrays)) == 4
    assert restarted.insert(fifth) == 0  # ... a copy of one stored meanwhile is dropped
    assert (restarted.missed_messages, restarted.recovered_messages, restarted.duplicates) == (1, 2, 1)
    assert len(restarted.buffer) == 8 + 12 and restarted.stats()["missed_transitions"] == 4.0
    restarted.insert(transitions_message("actor-0", 0, arrays))  # the actor restarted: its numbers start again
    restarted.insert(transitions_message("actor-0", 1, arrays))
    assert restarted.missed_messages == 1


@pytest.mark.cluster
def test_an_actor_holds_its_transitions_while_the_replay_is_silent_and_counts_what_it_sent_into_the_silence(
        zenoh_pair, tmp_path):
    import threading

    from actors.main import ActorLoop
    from actors.policy import NetworkPolicy
    from actors.worker import ActorConfig, ActorWorker
    from protocol import Keys
    from replay.server import ReplayServer
    from replay.store import ReplayConfig, ReplayStore
    from runtime.node import Node
    from runtime.transport import ZenohExperienceSink, ZenohReplayPace, ZenohWeightsSource, poll

    listen, connect = zenoh_pair
    keys = Keys("hold")
    store = ReplayStore(ReplayConfig(capacity=1000, min_size_to_sample=8, samples_per_insert=0), tmp_path / "replay")
    server = ReplayServer(store, Node("replay", "replay-0", keys, listen), expected_dims=(ENV.history_length,
                                                                                           ENV.num_humans + 1))
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    node = Node("actor", "actor-0", keys, connect)
    try:
        sink = ZenohExperienceSink(node, "actor-0")
        pace = ZenohReplayPace(node, stale_after_s=1.0, sent=sink.sent)
        worker = ActorWorker("actor-0", ENV, ActorConfig(num_envs=2, send_every=4, warmup_policy="random"),
                             NetworkPolicy(ENV, ENCODER, (8,)), sink, ZenohWeightsSource(node), seed=0)
        loop = ActorLoop(worker, pace, node.report, node.rejections.reject)
        assert poll(lambda: pace.ahead() <= 0, 10.0), "the replay's status never arrived"
        for _ in range(4):
            assert loop.step()  # one message: 8 transitions
        assert poll(lambda: store.inserts == 8, 10.0)
        server.node.stop.set()  # the replay falls silent (killed)
        serving.join(timeout=10)
        time.sleep(0.2)
        for _ in range(4):
            worker.step()  # sent before the actor could tell: into the silence
        worker.step()  # and one step pending
        assert poll(lambda: not pace.receiving(), 5.0)  # now it knows ...
        assert not loop.step()  # ... throttled ...
        assert len(worker._pending) == 1, "the pending transitions went out to no replay"  # ... holding them
        assert loop.stats()["sent_while_replay_silent"] == 8.0
    finally:
        node.close()


@pytest.mark.cluster
def test_an_actor_whose_every_message_the_router_denies_learns_it(tmp_path):
    """An actor started with another member's credentials: the router's access control drops all it sends, so
    the replay acknowledges none of it; the actor must say so (it ran for ever with an empty log)."""
    import json
    import threading

    from actors.main import ActorLoop
    from actors.policy import NetworkPolicy
    from actors.worker import ActorConfig, ActorWorker
    from deploy.credentials import credentials_path, provision
    from protocol import Keys
    from protocol.access import access_control
    from replay.server import ReplayServer
    from replay.store import ReplayConfig, ReplayStore
    from runtime.node import Node
    from runtime.session import ZenohConfig, open_session
    from runtime.transport import ZenohExperienceSink, ZenohReplayPace, ZenohWeightsSource
    from tests.conftest import free_port

    keys, endpoint = Keys("denied"), f"tcp/127.0.0.1:{free_port()}"
    members = [("replay", "replay-0"), ("actor", "actor-remote-0"), ("actor", "actor-remote-1")]
    users = provision(tmp_path, members)
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,), users_file=str(users),
                                      access_control=json.dumps(access_control(keys, members))))
    client = ZenohConfig(mode="client", connect=(endpoint,))
    # Room for 2,000 transitions before the learner's first sample: both actors may stream.
    store = ReplayStore(ReplayConfig(capacity=2000, min_size_to_sample=2000, samples_per_insert=1.0))
    server = ReplayServer(store, Node("replay", "replay-0", keys, client.with_credentials(
        credentials_path(tmp_path, "replay", "replay-0"))), expected_dims=(ENV.history_length, ENV.num_humans + 1))
    serving = threading.Thread(target=server.serve, daemon=True)
    serving.start()
    actors = []
    try:
        for credentials in ("actor-remote-0", "actor-remote-1"):  # its own file, then another member's
            node = Node("actor", "actor-remote-0" if credentials == "actor-remote-0" else "actor-remote-0b",
                        keys, client.with_credentials(credentials_path(tmp_path, "actor", credentials)))
            sink = ZenohExperienceSink(node, node.id)
            pace = ZenohReplayPace(node, stale_after_s=1.0, sent=sink.sent, denied_after_s=2.0)
            worker = ActorWorker(node.id, ENV, ActorConfig(num_envs=2, send_every=1, warmup_policy="random"),
                                 NetworkPolicy(ENV, ENCODER, (8,)), sink, ZenohWeightsSource(node), seed=0)
            actors.append((node, pace, ActorLoop(worker, pace, node.report, node.rejections.reject)))
        deadline = time.monotonic() + 6.0
        while time.monotonic() < deadline:
            for _, _, loop in actors:
                loop.step()
            time.sleep(0.05)
        (_, own, _), (_, borrowed, _) = actors
        assert own.denied() is None and store.acked.get("actor-remote-0") is not None  # stored: acknowledged
        reason = borrowed.denied()
        assert reason is not None and "stored none of the" in reason, reason
        assert "RUN_DIR/secrets/actor.actor-remote-0b.json" in reason
        assert "actor-remote-0b" not in store.acked
    finally:
        for node, _, _ in actors:
            node.close()
        server.node.stop.set()
        serving.join(timeout=10)
        router.close()


@pytest.mark.cluster
def test_a_replay_killed_and_restarted_loses_nothing_its_actor_sent(tmp_path):
    """SIGKILL of the replay process: what it stored after its last snapshot and what the actor sent while it was
    down come back, because the actor holds every message until a snapshot acknowledges it and resends what a
    restarted replay did not reload (chaos bench: 64 transitions lost)."""
    import json
    import signal
    import subprocess
    import sys

    from actors.main import ActorLoop
    from actors.policy import NetworkPolicy
    from actors.worker import ActorConfig, ActorWorker
    from navistar.training import TrainConfig
    from protocol import Keys
    from runtime.node import Node
    from runtime.session import ZenohConfig, open_session
    from runtime.transport import ZenohExperienceSink, ZenohReplayPace, ZenohWeightsSource, poll
    from tests.conftest import free_port

    run_dir, endpoint = tmp_path / "kill", f"tcp/127.0.0.1:{free_port()}"
    cfg = TrainConfig.quick().with_overrides(["reward.kind=handcrafted", "cluster.security=off",
                                              "learner.replay_capacity=20000", "warmup_steps=10000"])
    cfg.save(run_dir / "config.json")
    argv = [sys.executable, "-m", "navistar.cli", "replay", "--connect", endpoint, "--run-dir", str(run_dir)]
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,)))
    replay = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    node = Node("actor", "actor-0", Keys(run_dir.name), ZenohConfig(mode="client", connect=(endpoint,)))
    try:
        sink = ZenohExperienceSink(node, "actor-0")
        pace = ZenohReplayPace(node, sent=sink.sent)
        worker = ActorWorker("actor-0", cfg.env, ActorConfig(num_envs=2, send_every=2, warmup_policy="random"),
                             NetworkPolicy(cfg.env, ENCODER, (8,)), sink, ZenohWeightsSource(node), seed=0)
        loop = ActorLoop(worker, pace, node.report, node.rejections.reject)

        def run_for(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                loop.step()
                time.sleep(0.01)

        assert poll(lambda: pace.ahead() <= 0, 60.0), "the replay never came up"
        run_for(2.5)
        replay.send_signal(signal.SIGKILL)
        replay.wait()
        run_for(3.0)  # sending into the void, then holding
        replay = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert poll(lambda: pace.receiving(), 60.0), "the replay never came back"
        run_for(2.0)
        worker.flush()
        sent = worker.env_steps
        time.sleep(2.0)
        replay.send_signal(signal.SIGTERM)  # a clean stop: its final snapshot
        assert replay.wait(timeout=30) == 0
    finally:
        if replay.poll() is None:
            replay.kill()
        node.close()
        router.close()
    state = json.loads((run_dir / "replay" / "state.json").read_text())
    assert pace.stats()["resent_messages"] > 0
    assert (state["inserts"], state["missed_transitions"]) == (sent, 0), state
