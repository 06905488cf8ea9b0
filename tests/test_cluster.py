"""The distributed runtime: roles in one process, a real local cluster, SIGKILL, shutdown, fuzzing every key."""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from actors.policy import NetworkPolicy
from actors.worker import ActorWorker
from deploy.monitor import RunMonitor
from deploy.supervisor import Supervisor
from learner.agent import SacAgent
from learner.service import LearnerWorker, policy_parameters
from navistar.cluster import actor_config, launch, replay_config
from protocol import Keys, Message, decode, encode
from protocol.messages import weights_message
from replay.store import ReplayStore
from runtime.node import Node
from runtime.session import ZenohConfig, open_session
from runtime.transport import InProcessHub, ZenohReplayPace, ZenohWeightsSource, poll
from tests.conftest import TINY, free_port, processes_mentioning, sigkill_role, tiny

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')

def test_roles_run_in_one_process_and_weights_reach_the_actor():
    cfg = tiny()
    hub = InProcessHub(ReplayStore(replay_config(cfg)))
    policy = NetworkPolicy(cfg.env, cfg.encoder, cfg.learner.actor_hidden)
    actor = ActorWorker("a0", cfg.env, actor_config(cfg), policy, hub, hub.weights_source(), seed=0)
    agent = SacAgent(cfg.env, cfg.encoder, cfg.learner)
    learner = LearnerWorker(agent, hub, hub, publish_every=10, sample_timeout_s=0.0)
    for _ in range(120):
        if hub.ahead() <= 0:
            actor.step()
        learner.step()
    assert agent.num_updates >= 10 and learner.policy_version >= 10
    actor.step()  # acts with the newest published weights
    assert actor.policy_version == learner.policy_version
    learner.publish()
    actor.refresh_weights()
    assert actor.policy_version == agent.num_updates
    obs = actor.sim.obs
    assert np.allclose(policy.act(obs, deterministic=True), agent.act(obs, deterministic=True), atol=1e-6)
    versions = hub.store.sample(256).arrays["policy_version"]
    assert versions.max() > 0 and versions.min() == 0  # warm-up (ORCA) and policy transitions both stamped
    assert learner.stats()["sample_age"] >= 0
    assert hub.drain_episodes()


def test_fingerprint_mismatch_is_refused():
    cfg = tiny()
    policy = NetworkPolicy(cfg.env, cfg.encoder, cfg.learner.actor_hidden)
    other = SacAgent(cfg.env, cfg.encoder, cfg.learner.replace(actor_hidden=(16,)))
    with pytest.raises(ValueError, match="fingerprint"):
        policy.load_weights(weights_message("policy", 5, policy_parameters(other)))
    assert policy.version == 0


def test_local_cluster_trains_survives_sigkill_and_leaves_nothing_behind(tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny(total_env_steps=4000, updates_per_step=0.25)
    seen: dict[str, object] = {}

    actor0 = f"{run_dir} --run-id cl --connect-timeout 5 --id actor-0"  # launch's command line of actor-0

    def killer():
        if not poll(lambda: len(processes_mentioning(actor0)) == 1, 60, 0.2):
            return
        # Wait until the actor is really working, then kill it hard.
        time.sleep(4.0)
        victims = processes_mentioning(actor0)
        seen["killed"] = victims[0]
        os.kill(victims[0], signal.SIGKILL)
        killed_at = time.monotonic()
        if poll(lambda: any(p != victims[0] for p in processes_mentioning(actor0)), 15, 0.1):
            seen["restart_s"] = time.monotonic() - killed_at

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="cl", progress=False)
    thread.join(timeout=5)
    assert code == 0
    assert "killed" in seen and seen.get("restart_s", 99) < 10, seen
    assert summary["restarts"] >= 1
    assert summary["updates"] > 0 and summary["actor_policy_version"] > 0
    assert 0.0 < summary["learner_cpu"] <= 2.5 and summary["actors_cpu"] > 0.0  # cores, from status reports
    assert (run_dir / "checkpoints" / "last.pt").is_file()
    assert (run_dir / "replay" / "state.json").is_file()
    assert list((run_dir / "tb").glob("events.*"))
    assert "learner done" in (run_dir / "logs" / "learner.log").read_text()
    assert processes_mentioning(str(run_dir)) == []
    steps = [float(r["env_steps"]) for r in csv.DictReader((run_dir / "cluster_curve.csv").open())]
    assert steps == sorted(steps), steps  # the killed actor's steps are kept: the counter never goes backwards


def test_a_killed_learner_is_restarted_from_its_checkpoint_and_the_run_finishes(tmp_path):
    run_dir = tmp_path / "run"
    cfg = tiny(total_env_steps=3000, updates_per_step=0.25).with_overrides(["cluster.checkpoint_every_updates=20"])
    seen: dict[str, object] = {}

    def killer():
        learner = "learner --connect"
        if not poll(lambda: (run_dir / "checkpoints" / "last.pt").exists(), 90, 0.2):
            return
        seen["killed"] = sigkill_role(run_dir, "kl", learner)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="kl", progress=False)
    thread.join(timeout=5)
    assert seen.get("killed"), "the learner was not found to kill"
    assert code == 0 and summary["restarts"] >= 1
    log = (run_dir / "logs" / "learner.log").read_text()
    assert "learner resumed from" in log and "learner done" in log
    assert processes_mentioning(str(run_dir)) == []


def test_a_warm_spare_becomes_the_restarted_role_at_once_and_spares_leave_with_the_run(tmp_path):
    """SparePool: the spare imports torch, TorchRL and the roles' code ahead; a role handed to it runs under
    the spare's pid and writes to the role's own log."""
    from deploy.supervisor import RoleProcess, SparePool, role_argv

    logs = tmp_path / "logs"
    pool = SparePool(role_argv("spare", "--run-dir", str(tmp_path)), 1, logs / "spare.log", idle_after_s=0.0)
    pool.tick()
    (spare,) = pool.ready
    assert poll(lambda: f"spare {spare.pid} ready" in (logs / "spare.log").read_text(), 120, 0.2)
    proc = RoleProcess("replay", "replay-0", role_argv("config", "--json"), restart=True,
                       log_path=logs / "role.log")
    proc.start(pool.take())
    assert proc.process is spare and proc.process.wait(timeout=30) == 0
    assert '"warm_spares": 1' in (logs / "role.log").read_text()  # the command's output went to the role's log
    assert pool.ready == [] and pool.take() is None
    pool.tick()  # a new spare; closing the pool ends it (EOF), no orphan
    assert len(pool.ready) == 1
    pool.close()
    assert processes_mentioning(f"spare --run-dir {tmp_path}") == []


def test_ctrl_c_stops_the_cluster_cleanly(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--run-dir", str(run_dir), "--no-progress",
           *[a for s in TINY for a in ("--set", s)], "--set", "total_env_steps=1000000000"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # replay, learner and two actors up (their argv, unlike the supervisor's, has --run-dir DIR --run-id)
        assert poll(lambda: len(processes_mentioning(f"--run-dir {run_dir} --run-id")) == 4, 60, 0.2)
        time.sleep(8.0)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130 and "interrupted: final checkpoint" in out, out
    assert (run_dir / "checkpoints" / "last.pt").is_file(), out
    assert not (run_dir / "test.json").exists()  # no final test after Ctrl-C
    assert processes_mentioning(str(run_dir)) == []


def test_every_key_survives_fuzzing(zenoh_pair, tmp_path):
    """Random and mutated payloads on every subscribed key: counted as rejections, receivers keep working."""
    from replay.server import ReplayServer
    from tests.conftest import transitions

    listen, connect = zenoh_pair
    # As in a cluster: a router (the supervisor's role) and every participant a client of it.
    router = open_session(listen.replace(mode="router"))
    client = connect.replace(mode="client")
    keys = Keys("fuzz")
    cfg = tiny()
    server = ReplayServer(ReplayStore(replay_config(cfg).replace(min_size_to_sample=1)), Node("replay", "replay-0",
                                                                                           keys, client))
    actor_node = Node("actor", "a0", keys, client)
    weights = ZenohWeightsSource(actor_node)
    pace = ZenohReplayPace(actor_node)
    attacker = open_session(client)
    try:
        time.sleep(0.5)
        valid = {
            keys.transitions("actor-0"): encode(transitions(b=2, t=2, a=3)),
            keys.weights("policy"): encode(weights_message("policy", 3, {"w": np.ones(4, np.float32)})),
            keys.status("replay", "evil"): encode(Message("status", {"role": "replay", "id": "evil",
                                                                      "state": "ok", "stats": {"ahead": 1.0}})),
            keys.control: encode(Message("control", {"command": "stop"})),
        }
        rng = np.random.default_rng(0)
        for i in range(4000):
            key = list(valid)[i % len(valid)]
            raw = bytearray(valid[key])
            if i % 3 == 0:
                raw = bytearray(rng.bytes(int(rng.integers(0, 200))))
            else:
                for _ in range(int(rng.integers(1, 6))):
                    raw[int(rng.integers(0, len(raw)))] = int(rng.integers(0, 256))
            attacker.put(key, bytes(raw), congestion_control=zenoh.CongestionControl.BLOCK)
        assert poll(lambda: server.node.rejections.rejected > 500 and actor_node.rejections.rejected > 1000, 20), (
            server.node.rejections.counts, actor_node.rejections.counts)
        # Everyone still works: valid weights are taken, valid status read, a valid stop obeyed.
        attacker.put(keys.weights("policy"), valid[keys.weights("policy")])
        assert poll(lambda: (m := weights.latest()) is not None and m.meta["version"] == 3, 5)
        attacker.put(keys.status("replay", "evil"), valid[keys.status("replay", "evil")])
        assert poll(lambda: pace.ahead() == 1.0, 5)
        attacker.put(keys.transitions("actor-0"), valid[keys.transitions("actor-0")])
        assert poll(lambda: server.store.inserts >= 2, 5)
        attacker.put(keys.control, valid[keys.control])
        assert poll(lambda: actor_node.stop.is_set() and server.node.stop.is_set(), 5)
    finally:
        attacker.close()
        actor_node.close()
        server.close()
        router.close()


def test_a_failing_answer_gets_an_error_reply_not_a_timeout(zenoh_pair, caplog):
    """A bug inside a service's answer reaches the client at once, with a reason; the service keeps serving."""
    listen, connect = zenoh_pair
    keys = Keys("errors")
    server = Node("replay", "r0", keys, listen)
    client = open_session(connect)
    calls = []

    def answer(payload: bytes) -> Message:
        calls.append(payload)
        if len(calls) == 1:
            raise RuntimeError("boom")
        return Message("no_query", {"reason": "empty", "retry_after": 1.0})

    server.serve(keys.replay_sample, answer)
    try:
        time.sleep(0.5)  # let the peers connect
        started = time.monotonic()
        replies = list(client.get(keys.replay_sample, payload=b"x", timeout=10.0))
        assert time.monotonic() - started < 5.0
        assert [r.ok for r in replies] == [None]
        assert replies[0].err.payload.to_bytes() == b"internal error: RuntimeError: boom"
        replies = list(client.get(keys.replay_sample, payload=b"x", timeout=10.0))
        assert replies[0].ok is not None  # still serving
    finally:
        client.close()
        server.close()
    assert "failed to answer" in caplog.text


def test_supervisor_curve_reports_outcome_rates_and_keeps_a_resumed_files_columns(tmp_path):
    fresh, resumed = tmp_path / "fresh.csv", tmp_path / "resumed.csv"
    resumed.write_text("wall_time_s,env_steps,success_rate\n1,2,0.5\n")  # written by an older version
    for path in (fresh, resumed):
        sup = Supervisor(Keys("curve"), f"tcp/127.0.0.1:{free_port()}", [], progress=False, curve_path=path,
                         curve_every_s=0.0)
        try:
            sup.monitor.view.outcomes.extend([1, 1, 2, 3, 1])  # success, success, collision, timeout, success
            sup.monitor.log_curve()
        finally:
            sup.shutdown()
    rows = list(csv.DictReader(fresh.open()))
    assert len(rows) == 2 and tuple(rows[0]) == RunMonitor.CURVE_COLUMNS  # the row logged, and the final one
    assert [float(rows[0][k]) for k in ("success_rate", "collision_rate", "timeout_rate")] == [0.6, 0.2, 0.2]
    lines = resumed.read_text().splitlines()
    assert lines[0] == "wall_time_s,env_steps,success_rate" and len(lines) == 4
    assert lines[2].split(",")[1:] == ["0", "0.6"] == lines[3].split(",")[1:]


def test_supervisor_run_gives_back_the_signal_handlers_it_took():
    """run() handles SIGINT/SIGTERM while the cluster runs, then restores the caller's handlers: a handler
    left behind made `navistar benchmark` (which evaluates after training) ignore SIGTERM."""
    def callers(*_) -> None:
        pass

    signals = (signal.SIGINT, signal.SIGTERM)
    before = {sig: signal.signal(sig, callers) for sig in signals}
    try:
        sup = Supervisor(Keys("signals"), f"tcp/127.0.0.1:{free_port()}", [], progress=False)
        sup.stop_requested.set()  # nothing to supervise: run() goes straight to its shutdown
        sup.run()
        assert [signal.getsignal(sig) for sig in signals] == [callers, callers]
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def test_status_reports_the_process_cpu_share(zenoh_pair):
    """Node.report adds the cores the process used since its previous report: busy ~1, idle ~0."""
    listen, connect = zenoh_pair
    keys = Keys("cpu")
    heard: list[float] = []
    with open_session(listen) as session:
        session.declare_subscriber(
            keys.status(), lambda sample: heard.append(decode(sample.payload.to_bytes()).meta["stats"]["cpu_share"]))
        node = Node("learner", "l0", keys, connect)
        try:
            time.sleep(0.5)
            node.report("idle", {}, force=True)  # since the node opened: mostly asleep
            wall0, cpu0 = time.monotonic(), time.process_time()
            while time.process_time() - cpu0 < 0.3 and time.monotonic() - wall0 < 20:
                pass  # 0.3 s of CPU, however long a loaded machine takes to give it
            node.report("busy", {}, force=True)
            expected = (time.process_time() - cpu0) / (time.monotonic() - wall0)
            assert poll(lambda: len(heard) >= 2, 5, 0.05), heard
        finally:
            node.close()
    idle, busy = heard[:2]
    # busy is ~1 on an idle machine and whatever share the spin got on a loaded one: it must say that share.
    assert idle < 0.2 and abs(busy - expected) < 0.2 * expected + 0.05, (heard, expected)


def test_learner_without_a_replay_service_backs_off(zenoh_pair):
    """Nobody answers the sample queries: the prefetch thread waits between them instead of spinning."""
    from runtime.transport import ZenohBatchSource

    listen, connect = zenoh_pair
    with open_session(listen):
        node = Node("learner", "l0", Keys("idle"), connect)
        source = ZenohBatchSource(node, "l0", batch_size=8)
        try:
            time.sleep(0.5)  # let it reach its back-off
            cpu, wall = time.process_time(), time.monotonic()
            assert source.sample(8, timeout=1.5) is None
            share = (time.process_time() - cpu) / (time.monotonic() - wall)
        finally:
            source.close()
            node.close()
    assert source.unanswered >= 2
    assert share < 0.2, f"an idle learner used {share:.2f} of a core"


def test_a_second_holder_of_a_role_id_is_refused():
    """Two processes with one actor id would interleave sequence numbers and episode ids: the second is refused."""
    from runtime.config import ConfigError

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohConfig(mode="router", listen=(endpoint,))
    client = ZenohConfig(mode="client", connect=(endpoint,))
    with open_session(router):
        first = Node("actor", "actor-0", Keys("dup"), client)
        try:
            started = time.monotonic()
            with pytest.raises(ConfigError, match="actor id 'actor-0' is already held by a running process in run "
                                                  "'dup'; give every actor its own --id"):
                Node("actor", "actor-0", Keys("dup"), client).close()  # (closed if it were wrongly accepted)
            assert time.monotonic() - started < 6
            Node("actor", "actor-1", Keys("dup"), client).close()  # another id is fine
        finally:
            first.close()
        Node("actor", "actor-0", Keys("dup"), client).close()  # the id is free once its holder is gone


def test_supervisor_shows_the_learned_reward_and_warns_on_a_wrong_sign(tmp_path, caplog):
    sup = Supervisor(Keys("rw"), f"tcp/127.0.0.1:{free_port()}", [], progress=False,
                     curve_path=tmp_path / "curve.csv", curve_every_s=0.0, tb_dir=tmp_path / "tb")
    try:
        assert sup.monitor.reward_text(sup.monitor.summary()) == ""  # handcrafted reward: nothing to show
        with sup.monitor.view.lock:  # what a reward model's status carries (reward_model/service.py stats)
            sup.monitor.view.status["reward/rm-0"] = {"reward_version": 2.0, "holdout_accuracy": 0.8, "labels": 180.0,
                                              "arrival_value": 2.5, "collision_value": 0.9,
                                              "teacher_agreement": 0.64}
        assert sup.monitor.reward_text(sup.monitor.summary()) == " r̂ v2 acc 0.80 agr 0.64 arr +2.5 col +0.9"
        sup.monitor.check_reward_signs()
        sup.monitor.check_reward_signs()  # once per version
        with sup.monitor.view.lock:
            sup.monitor.view.status["reward/rm-0"].update(reward_version=3.0, collision_value=-1.5)
        sup.monitor.check_reward_signs()  # right signs: quiet
        sup.monitor.log_curve()
    finally:
        sup.shutdown()
    warnings = [r.getMessage() for r in caplog.records if "disagrees with the teacher" in r.getMessage()]
    assert warnings == ["[supervisor] warning: learned reward v2 pays colliding +0.9 std of a step: its sign "
                        "disagrees with the teacher on terminal outcomes (SAC is being paid for the wrong thing)"]
    row = next(csv.DictReader((tmp_path / "curve.csv").open()))
    assert float(row["reward_version"]) == 3 and float(row["collision_value"]) == -1.5
    assert float(row["reward_teacher_agreement"]) == 0.64
    assert list((tmp_path / "tb").glob("events.*"))  # the same columns in TensorBoard


def test_a_stop_the_supervisor_did_not_send_ends_the_run_without_restarts(tmp_path):
    """A peer's stop message: the roles obey it; the supervisor must not restart them as crashed ones."""
    run_dir = tmp_path / "run"
    cfg = tiny(total_env_steps=100_000)
    listen_port = free_port()
    # Unsecured: in a secured run (the default) only the supervisor may send control (tests/test_security.py).
    cfg = cfg.with_overrides([f"cluster.listen=tcp/127.0.0.1:{listen_port}", "cluster.security=off"])
    sent: dict[str, float] = {}

    def forge():
        if not poll(lambda: len(processes_mentioning(str(run_dir))) >= 4, 60, 0.2):
            return
        stepped: list[float] = []

        def on_status(sample: zenoh.Sample) -> None:
            meta = decode(sample.payload.to_bytes()).meta
            if meta["role"] == "actor":
                stepped.append(float(meta["stats"].get("env_steps", 0.0)))

        client = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{listen_port}",))
        with open_session(client) as session:
            session.declare_subscriber(Keys("fs").status(), on_status)
            # Training under way: an actor has reported steps (a fixed sleep was too short on a loaded CI host).
            if not poll(lambda: any(s > 0 for s in stepped), 120, 0.2):
                return
            time.sleep(2.0)  # the supervisor hears the same status
            session.put(Keys("fs").control, encode(Message("control", {"command": "stop"})))
            sent["at"] = time.monotonic()
            time.sleep(0.5)

    thread = threading.Thread(target=forge, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="fs", progress=False)
    thread.join(timeout=5)
    assert "at" in sent
    assert code == 1 and summary["restarts"] == 0, summary
    assert time.monotonic() - sent["at"] < 30
    assert summary["env_steps"] > 0  # what was collected is counted
    assert processes_mentioning(str(run_dir)) == []


def test_supervisor_warns_while_no_actor_is_connected(capsys):
    sup = Supervisor(Keys("starve"), f"tcp/127.0.0.1:{free_port()}", [], progress=False)
    try:
        sup._warn_if_starved(after_s=0.0, every_s=0.0)
        with sup.monitor.view.lock:
            sup.monitor.view.alive.add("actor/actor-0")
        sup._warn_if_starved(after_s=0.0, every_s=0.0)  # an actor is there: quiet
    finally:
        sup.shutdown()
    out = capsys.readouterr()
    text = out.out + out.err
    assert text.count("no actor has connected") == 1 and "navistar actor --connect tcp/127.0.0.1:" in text


def test_supervisor_warns_while_the_learner_waits_for_its_first_reward(capsys):
    sup = Supervisor(Keys("wait"), f"tcp/127.0.0.1:{free_port()}", [], progress=False)
    try:
        with sup.monitor.view.lock:
            sup.monitor.view.status["learner/learner-0"] = {"updates": 10.0, "_waiting_for_reward": 1.0}
            sup.monitor.view.status["reward/reward-0"] = {"reward_version": 0.0, "labels": 0.0}
        sup.monitor.warn_if_waiting_for_reward(sup.monitor.summary(), after_s=0.0, every_s=0.0)
        with sup.monitor.view.lock:
            sup.monitor.view.status["learner/learner-0"]["_waiting_for_reward"] = 0.0
        sup.monitor.warn_if_waiting_for_reward(sup.monitor.summary(), after_s=0.0, every_s=0.0)  # training again: quiet
    finally:
        sup.shutdown()
    out = capsys.readouterr()
    text = out.out + out.err
    assert text.count("waited") == 1 and "0 labels" in text and "navistar label --connect tcp/127.0.0.1:" in text
