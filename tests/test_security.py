"""A secured run (cluster.security=on, the default): Zenoh user/password authentication and the run's ACL.

Real router (the supervisor's), real role processes, real forged messages from real Zenoh clients on loopback.
"""

from __future__ import annotations

import json
import shutil
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from deploy.credentials import credentials_path, provision, router_certificates
from navistar.cluster import launch
from protocol import Keys, Message, decode, encode
from protocol.access import access_control, username
from protocol.messages import transitions_message, weights_message
from runtime.config import ConfigError
from runtime.node import Node
from runtime.session import ConnectError, ZenohConfig, open_session
from runtime.transport import ZenohReplayPace, ZenohWeightsSource, poll
from tests.conftest import TINY, free_port, processes_mentioning, rollout, tiny

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')


def test_every_role_gets_only_its_own_writes():
    keys = Keys("acl")
    acl = access_control(keys, [("actor", "actor-0"), ("learner", "learner-0"), ("source", "human-0")])
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    policy = {p["subjects"][0]: set(p["rules"]) for p in acl["policies"]}

    def writes(user: str) -> set[tuple[str, str]]:
        return {(kind, key) for rid in policy[user] for kind in rules[rid]["messages"]
                for key in rules[rid]["key_exprs"] if rules[rid]["flows"] == ["ingress"] and rid != "read"}

    actor = writes("actor.actor-0")
    assert ("put", keys.transitions("actor-0")) in actor and ("put", keys.episodes("actor-0")) in actor
    assert not any(key in (keys.control, keys.weights("policy"), keys.transitions()) for _, key in actor)
    assert ("put", keys.weights("policy")) in writes("learner.learner-0")
    assert ("put", keys.weights("policy")) not in writes("source.human-0")
    human = writes("source.human-0")
    assert ("query", keys.prefs_label("human-0")) in human and ("query", keys.prefs_query("human-0")) in human
    assert ("query", keys.prefs_label("teacher-0")) not in human and ("query", keys.prefs_label()) not in human
    assert not any(keys.control in rule["key_exprs"] for rule in acl["rules"] if rule["id"] != "receive")
    with pytest.raises(ValueError, match="role"):
        username("supervisor", "x")


def test_credentials_are_private_files_kept_across_restarts(tmp_path):
    users = provision(tmp_path, [("actor", "actor-0"), ("replay", "replay-0")])
    first = json.loads(credentials_path(tmp_path, "actor", "actor-0").read_text())
    assert stat.S_IMODE((tmp_path / "secrets").stat().st_mode) == 0o700
    for path in (users, credentials_path(tmp_path, "actor", "actor-0")):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
    provision(tmp_path, [("actor", "actor-0"), ("replay", "replay-0"), ("actor", "actor-1")])  # a resume
    assert json.loads(credentials_path(tmp_path, "actor", "actor-0").read_text()) == first
    assert users.read_text().count("\n") == 3 and f"actor.actor-0:{first['password']}" in users.read_text()
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match=r"bad\.json is not a JSON object"):
        ZenohConfig(mode="client", connect=("tcp/127.0.0.1:1",)).with_credentials(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        ZenohConfig().with_credentials(tmp_path / "missing.json")


def test_beyond_loopback_the_router_is_secured_and_speaks_tls():
    with pytest.raises(ConfigError, match=r"listen: beyond loopback the router speaks TLS only .* use "
                                          r"tls/0\.0\.0\.0:7447"):
        tiny().with_overrides(["cluster.listen=tcp/0.0.0.0:7447"])
    with pytest.raises(ConfigError, match="security"):
        tiny().with_overrides(["cluster.listen=tls/0.0.0.0:7447", "cluster.security=off"])
    with pytest.raises(ConfigError, match="listen: must be a tcp/HOST:PORT or tls/HOST:PORT"):
        tiny().with_overrides(["cluster.listen=udp/0.0.0.0:7447"])
    tiny().with_overrides(["cluster.listen=tls/0.0.0.0:7447"])  # secured and encrypted: fine
    tiny().with_overrides(["cluster.listen=tcp/127.0.0.1:7447"])  # loopback: tcp is fine


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="the openssl command (which makes a run's TLS certificates) is missing")


@needs_openssl
def test_tls_certificates_are_made_once_and_travel_in_the_credentials(tmp_path):
    cert, key, root_ca = router_certificates(tmp_path)
    assert "BEGIN CERTIFICATE" in root_ca and stat.S_IMODE(key.stat().st_mode) == 0o600
    assert not list((tmp_path / "secrets" / "tls").glob("ca.key")) and not list(
        (tmp_path / "secrets" / "tls").glob(".making-*"))  # the authority's key is gone once it has signed
    assert router_certificates(tmp_path)[2] == root_ca  # reused (a resume keeps remote peers' files valid)
    verified = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "secrets" / "tls" / "ca.pem"),
                               str(cert)], capture_output=True, text=True)
    assert verified.returncode == 0, verified.stderr
    provision(tmp_path, [("actor", "actor-remote-0")], root_ca)
    mine = credentials_path(tmp_path, "actor", "actor-remote-0")
    peer = ZenohConfig(mode="client", connect=("tls/127.0.0.1:7447",)).with_credentials(mine)
    assert peer.tls_root_ca == root_ca
    with pytest.raises(ConfigError, match=r"connect: a tls/ router is trusted only with the run's certificate "
                                          r"authority.*pass --credentials FILE"):
        open_session(ZenohConfig(mode="client", connect=("tls/127.0.0.1:7447",)))
    (tmp_path / "secrets" / "tls" / "router.key").unlink()
    with pytest.raises(ConfigError, match=r"holds only some of ca\.pem, router\.pem, router\.key"):
        router_certificates(tmp_path)


@needs_openssl
def test_a_tls_router_trusts_and_is_trusted_only_through_the_runs_authority(tmp_path):
    """cluster.listen=tls/...: the local roles train over loopback tcp; a peer with the run's credentials file
    joins over TLS and hears the run; plain tcp on the TLS port, or another authority's trust, gets nowhere."""
    run_dir, port = tmp_path / "run", free_port()
    keys = Keys("tls")
    cfg = tiny(total_env_steps=10**6, time_budget_s=30.0).with_overrides([f"cluster.listen=tls/127.0.0.1:{port}"])
    outcome: dict[str, object] = {}
    _, _, other_ca = router_certificates(tmp_path / "other")  # another run's authority

    def peer() -> None:
        mine = credentials_path(run_dir, "source", "human-0")
        if not poll(lambda: mine.exists() and len(processes_mentioning(str(run_dir))) >= 4, 60, 0.2):
            return
        tls = ZenohConfig(mode="client", connect=(f"tls/127.0.0.1:{port}",))
        for name, cfg_ in (("plain tcp", ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))),
                           ("other authority", tls.with_credentials(mine).replace(tls_root_ca=other_ca))):
            try:
                open_session(cfg_).close()
                outcome[name] = "admitted"
            except ConnectError as err:
                outcome[name] = str(err)
        heard: list[int] = []
        with open_session(tls.with_credentials(mine)) as session:
            session.declare_subscriber(keys.weights("policy"),
                                       lambda s: heard.append(decode(s.payload.to_bytes()).meta["version"]))
            outcome["heard"] = poll(lambda: heard, 60, 0.2) and heard[0]

    thread = threading.Thread(target=peer, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="tls", progress=False)
    thread.join(timeout=30)
    assert code == 0 and summary["updates"] > 0, summary
    assert outcome.get("heard"), outcome  # policy weights, over TLS, to the run's own peer
    assert "cannot join" in outcome["plain tcp"] and "cannot join" in outcome["other authority"], outcome
    assert processes_mentioning(str(run_dir)) == []


def test_a_message_on_another_senders_key_is_rejected(zenoh_pair):
    listen, connect = zenoh_pair
    node = Node("learner", "learner-0", Keys("kc"), listen)
    source = ZenohWeightsSource(node, "policy")
    pace = ZenohReplayPace(node)
    with open_session(connect) as session:
        time.sleep(0.5)
        reward_weights = weights_message("reward", 5, {"w": np.zeros(3, np.float32)})
        session.put(Keys("kc").weights("policy"), encode(reward_weights))  # a reward model's weights, wrong key
        assert poll(lambda: node.rejections.counts.get("key", 0) == 1, 5)
        # A status naming the real replay, sent on another replay id's key: not believed.
        status = Message("status", {"role": "replay", "id": "replay-0", "state": "ok", "stats": {"ahead": -5.0}})
        session.put(Keys("kc").status("replay", "evil"), encode(status))
        assert poll(lambda: node.rejections.counts.get("key", 0) == 2, 5)
        session.put(Keys("kc").status("replay", "replay-0"), encode(status))  # on its own key: believed
        assert poll(lambda: pace.ahead() == -5.0, 5)
    assert source.latest() is None
    node.close()


def test_a_secured_run_admits_only_its_members_and_each_only_for_its_role(tmp_path):
    run_dir, port = tmp_path / "run", free_port()
    keys = Keys("sec")
    cfg = tiny(total_env_steps=10**6, time_budget_s=50.0).with_overrides([f"cluster.listen=tcp/127.0.0.1:{port}"])
    client = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    seen: dict[str, list] = {"transitions": [], "weights": [], "control": []}
    outcome: dict[str, object] = {}
    arrays = rollout(1)[0]

    def attack() -> None:
        mine = credentials_path(run_dir, "actor", "actor-remote-0")
        if not poll(lambda: len(processes_mentioning(str(run_dir))) >= 4 and mine.exists(), 60, 0.2):
            return
        time.sleep(3.0)  # roles connected, training under way
        for name, cfg_ in (("anonymous", client), ("wrong password", client.replace(user=username(
                "actor", "actor-remote-0"), password="guess"))):
            try:
                open_session(cfg_).close()
                outcome[name] = "admitted"
            except ConnectError as err:
                outcome[name] = str(err)
        spy = open_session(client.with_credentials(credentials_path(run_dir, "source", "human-0")))
        record = lambda kind: lambda s: seen[kind].append((str(s.key_expr), decode(s.payload.to_bytes()).meta))  # noqa: E731
        subs = [spy.declare_subscriber(keys.transitions(), record("transitions")),
                spy.declare_subscriber(keys.weights("policy"), record("weights")),
                spy.declare_subscriber(keys.control, record("control"))]
        poll(lambda: seen["weights"], 60, 0.2)  # the learner publishes: the spy hears the run
        with open_session(client.with_credentials(mine)) as member:
            time.sleep(1.0)
            member.put(keys.control, encode(Message("control", {"command": "stop"})))
            member.put(keys.weights("policy"), encode(weights_message("policy", 10**9, {"w": np.zeros(3, np.float32)})))
            member.put(keys.transitions("actor-0"), encode(transitions_message("actor-0", 999_999, arrays)))
            member.put(keys.transitions("actor-remote-0"), encode(transitions_message("actor-remote-0", 7, arrays)))
            time.sleep(2.0)
        outcome["attacked"] = True
        # Actors paced by the replay may pause for a while: listen until both local ones have been heard.
        poll(lambda: {"actor-0", "actor-1"} <= {k.rpartition("/")[2] for k, _ in seen["transitions"]}, 20, 0.2)
        for sub in subs:
            sub.undeclare()
        spy.close()

    thread = threading.Thread(target=attack, daemon=True)
    thread.start()
    code, summary = launch(cfg, run_dir, run_id="sec", progress=False)
    thread.join(timeout=10)
    assert outcome.get("attacked"), outcome
    assert "the router requires credentials" in outcome["anonymous"], outcome
    assert "wrong password: the router refused user 'actor.actor-remote-0'" in outcome["wrong password"], outcome
    # The forged stop, the forged policy and the transitions on actor-0's key never reached anyone ...
    assert code == 0 and summary["restarts"] == 0, summary
    assert all(meta["version"] < 10**9 for _, meta in seen["weights"]) and seen["weights"]
    assert seen["control"] == []  # (the supervisor's own stop comes at the end, after the spy left)
    assert [meta["seq"] for key, meta in seen["transitions"] if meta["seq"] == 999_999] == []
    # ... while what this member may write did (its own transitions key), and real actors streamed as usual.
    assert ("navistar/sec/transitions/actor-remote-0", 7) in [(k, m["seq"]) for k, m in seen["transitions"]]
    assert {k.rpartition("/")[2] for k, _ in seen["transitions"]} >= {"actor-0", "actor-1"}
    assert processes_mentioning(str(run_dir)) == []


def test_a_remote_role_waits_for_its_router_then_joins_or_gives_up_in_one_line(tmp_path):
    import subprocess
    import sys

    run_dir, port = tmp_path / "early", free_port()
    tiny().save(run_dir / "config.json")
    argv = [sys.executable, "-m", "navistar.cli", "actor", "--connect", f"tcp/127.0.0.1:{port}", "--run-dir",
            str(run_dir), "--id", "actor-remote-0"]
    gave_up = subprocess.run([*argv, "--connect-timeout", "1"], capture_output=True, text=True, timeout=60)
    assert gave_up.returncode == 2
    assert gave_up.stderr.strip().splitlines()[-1].startswith("navistar actor: error: cannot join the Zenoh "
                                                              f"router at tcp/127.0.0.1:{port} (without "
                                                              "credentials) for 1 s")
    assert "Traceback" not in gave_up.stderr

    log = tmp_path / "early.log"
    with open(log, "w") as out:
        early = subprocess.Popen([*argv, "--connect-timeout", "60"], stdout=out, stderr=subprocess.STDOUT)
    try:  # the worker is up before its router, and says so
        assert poll(lambda: "waiting for the Zenoh router" in log.read_text(), 60, 0.2), log.read_text()
        assert early.poll() is None
        router = open_session(ZenohConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",)))
        joined: list[str] = []
        router.liveliness().declare_subscriber(Keys("early").alive(), lambda s: joined.append(str(s.key_expr)),
                                               history=True)
        assert poll(lambda: "navistar/early/alive/actor/actor-remote-0" in joined, 30), joined
        stop = encode(Message("control", {"command": "stop"}))
        assert poll(lambda: router.put(Keys("early").control, stop) or early.poll() is not None, 30, 0.5)
        assert early.wait(timeout=30) == 0
        router.close()
    finally:
        if early.poll() is None:
            early.kill()


REFUSALS_SCRIPT = r"""
import json, sys, time
import zenoh
from runtime.refusals import RouterRefusals
port, users = int(sys.argv[1]), sys.argv[2]
refusals = RouterRefusals.install()
sys.stdout.write("a line of the process's own\n"); sys.stdout.write("50%\r"); sys.stdout.flush()
def config(mode, **values):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in values.items():
        conf.insert_json5(key.replace("__", "/"), json.dumps(value))
    return conf
router = zenoh.open(config("router", listen__endpoints=[f"tcp/127.0.0.1:{port}"], scouting__gossip__enabled=False,
                           transport__auth__usrpwd__dictionary_file=users, access_control={
    "enabled": True, "default_permission": "allow",
    "rules": [{"id": "r", "messages": ["put"], "flows": ["ingress"], "permission": "deny", "key_exprs": ["no/**"]}],
    "subjects": [{"id": "s", "interfaces": ["lo"]}], "policies": [{"rules": ["r"], "subjects": ["s"]}]}))
heard = []
router.declare_subscriber("**", lambda s: heard.append(str(s.key_expr)))
peer = dict(connect__endpoints=[f"tcp/127.0.0.1:{port}"], connect__timeout_ms=1500)
try:
    zenoh.open(config("client", transport__auth__usrpwd__user="alice", transport__auth__usrpwd__password="guess",
                      **peer))
except Exception:
    pass
member = zenoh.open(config("client", transport__auth__usrpwd__user="alice", transport__auth__usrpwd__password="pw",
                           **peer))
time.sleep(0.5)
for _ in range(3):
    member.put("no/weights", b"x"); member.put("yes/status", b"y")
time.sleep(1.0)
messages, connections = refusals.snapshot()
member.close(); router.close()
print(json.dumps({"messages": messages, "connections": connections, "heard": heard}))
"""


def test_the_routers_refusals_are_counted_and_other_output_passes_through(tmp_path):
    """Zenoh has no API for them: runtime/refusals.py counts them from Zenoh's own log (a process of its own:
    the redirection is process-wide)."""
    users = tmp_path / "users.txt"
    users.write_text("alice:pw\n")
    done = subprocess.run([sys.executable, "-c", REFUSALS_SCRIPT, str(free_port()), str(users)], capture_output=True,
                          timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr.decode()
    own, _, last = done.stdout.partition(b"50%\r")
    counts = json.loads(last)
    assert counts["messages"] == {"put ingress on no/weights by alice": 3}  # denied, and counted once each
    assert counts["heard"] == ["yes/status"] * 3
    assert counts["connections"].get("invalid password", 0) >= 1  # the client retries until its timeout
    # Zenoh logs to stdout: the process's own output there passes through unchanged (a progress bar's partial
    # line too), its last line (printed after the sessions closed, at exit) included; Zenoh's lines do not
    assert own == b"a line of the process's own\n" and last.endswith(b"}\n"), done.stdout[:300]
    assert b"authorized" not in done.stdout + done.stderr


def test_a_run_reports_what_its_router_refused(tmp_path):
    """cluster.count_refusals=on (auto: beyond loopback): a forged stop from a member and a wrong password are
    refused by Zenoh and reported by the run, which trains on undisturbed."""
    run_dir, port = tmp_path / "refused", free_port()
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--run-dir", str(run_dir), "--minutes", "0.6",
           "--no-progress", *[a for s in TINY for a in ("--set", s)], "--set", "total_env_steps=1000000000",
           "--set", f"cluster.listen=tcp/127.0.0.1:{port}", "--set", "cluster.count_refusals=on"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    client = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    try:
        mine = credentials_path(run_dir, "actor", "actor-remote-0")
        assert poll(lambda: len(processes_mentioning(f"--run-dir {run_dir} --run-id")) >= 4 and mine.exists(), 60, 0.2)
        with pytest.raises(ConnectError):
            open_session(client.replace(user=username("actor", "actor-remote-0"), password="guess"))
        with open_session(client.with_credentials(mine)) as member:
            member.put(Keys("refused").control, encode(Message("control", {"command": "stop"})))
            time.sleep(1.0)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.decode()
    assert proc.returncode == 0, text  # the forged stop reached nobody: the run ended on its budget
    forged = "put ingress on navistar/refused/control by actor.actor-remote-0 x1"
    assert f"warning: the router refused 1 messages denied by access control ({forged})" in text, text
    assert "connection attempts refused (invalid password" in text, text
    assert "the router refused, over the run: 1 messages denied" in text, text
    assert "authorized" not in text  # Zenoh's own lines stay out of the output


def _secured_router(tmp_path: Path, keys: Keys, members: list[tuple[str, str]]):
    """A router with the run's authentication and ACL (what the supervisor starts), on a free loopback port;
    returns (router session, client config factory for a member)."""
    users = provision(tmp_path, members)
    port = free_port()
    router = open_session(ZenohConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",), users_file=str(users),
                                      access_control=json.dumps(access_control(keys, members))))
    client = ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    return router, lambda role, node_id: client.with_credentials(credentials_path(tmp_path, role, node_id))


def test_a_label_is_stored_under_the_source_that_authenticated(tmp_path):
    """Logged in as human-0, a label claiming teacher-0 is refused (``key``) whether it is sent on human-0's own
    key (the reward model compares) or on teacher-0's (the router's ACL drops it: no reply); human-0's own label
    is stored as human-0's."""
    from protocol.messages import preference_label_message
    from reward_model.config import RewardModelConfig
    from reward_model.server import RewardModelServer
    from reward_model.service import RewardModel
    from reward_model.sources import PreferenceClient

    keys = Keys("prov")
    router, member = _secured_router(tmp_path, keys, [("reward", "reward-0"), ("source", "human-0"),
                                                      ("source", "teacher-0")])
    model = RewardModel(RewardModelConfig(segment_length=5, first_round_steps=0, queries_per_round=3,
                                          hidden=(16,)), 4, 0.25)
    for arrays in rollout(30):
        model.add_transitions(arrays, "a0")
    model.maybe_start_round()
    server = RewardModelServer(model, Node("reward", "reward-0", keys, member("reward", "reward-0")))
    human = Node("source", "human-0", keys, member("source", "human-0"))
    try:
        client = PreferenceClient(human, "human-0", timeout_s=3.0)
        assert poll(lambda: (client.fetch() or Message("x", {})).type == "preference_query", 10, 0.2)
        qid = next(q for q in model.queries.values() if q.out).id
        forged = encode(preference_label_message(qid, "teacher-0", "left"))
        ack = client.send_raw(forged)  # on its own key, claiming another source
        assert ack is not None and not ack.meta["accepted"] and ack.meta["reason"] == "key", ack
        assert client.send_raw(forged, key=keys.prefs_label("teacher-0")) is None  # the ACL: no such write
        other = PreferenceClient(human, "teacher-0", timeout_s=2.0)
        assert other.fetch() is None  # nor may it ask for work as another source
        ack = client.send(qid, "right")
        assert ack is not None and ack.meta["accepted"] and ack.meta["detail"] == "stored from human-0"
        assert [(lab.query_id, lab.source, lab.label) for lab in model.labels] == [(qid, "human-0", "right")]
        assert model.stats()["rejected_key"] == 1
    finally:
        human.close()
        server.close()
        router.close()


@needs_openssl
def test_navistar_label_says_which_refusal_at_once(tmp_path):
    """Wrong password, another run's authority, a wrong run id: each is one line naming which, within seconds,
    although the labeller would keep trying to reach an absent router for --connect-timeout (60 s)."""
    keys = Keys("refuse")
    members = [("reward", "reward-0"), ("source", "human-0")]
    cert, key, root_ca = router_certificates(tmp_path)
    users = provision(tmp_path, members, root_ca)
    port = free_port()
    router = open_session(ZenohConfig(mode="router", listen=(f"tls/127.0.0.1:{port}",), users_file=str(users),
                                      access_control=json.dumps(access_control(keys, members)),
                                      tls_certificate=str(cert), tls_private_key=str(key)))
    mine = json.loads(credentials_path(tmp_path, "source", "human-0").read_text())
    reward = Node("reward", "reward-0", keys, ZenohConfig(mode="client", connect=(f"tls/127.0.0.1:{port}",))
                  .with_credentials(credentials_path(tmp_path, "reward", "reward-0")))
    _, _, other_ca = router_certificates(tmp_path / "other")

    def label(credentials: dict, run_id: str = "refuse", timeout: str = "60") -> tuple[int, str, float]:
        path = tmp_path / f"creds-{time.monotonic_ns()}.json"
        path.write_text(json.dumps(credentials))
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-m", "navistar.cli", "label", "--connect", f"tls/127.0.0.1:{port}",
                               "--run-id", run_id, "--credentials", str(path), "--out", str(tmp_path / "png"),
                               "--connect-timeout", timeout],
                              capture_output=True, text=True, timeout=90, stdin=subprocess.DEVNULL,
                              cwd=Path(__file__).resolve().parents[1])
        return done.returncode, done.stderr.strip(), time.monotonic() - started

    try:
        for credentials, run_id, timeout, expected in (
            ({**mine, "password": "guess"}, "refuse", "60", "wrong password: the router refused user "
                                                            "'source.human-0'"),
            ({**mine, "tls_root_ca": other_ca}, "refuse", "60", "wrong authority: the router's TLS certificate is "
                                                                "not signed by the authority in your credentials"),
            # A run not up yet looks the same as a wrong id: named after --connect-timeout.
            (mine, "another-run", "3", "unknown run: no reward model of run 'another-run' is serving at this "
                                       "router (waited 3 s)"),
        ):
            code, err, took = label(credentials, run_id, timeout)
            assert code == 2 and len(err.splitlines()) == 1 and expected in err, err
            assert "Traceback" not in err and took < 30, (took, err)
        code, err, _ = label({"user": "stranger", "password": "x", "tls_root_ca": root_ca})
        assert code == 2 and "wrong password: the router refused user 'stranger'" in err, err
    finally:
        reward.close()
        router.close()


def test_refusals_are_counted_whenever_the_router_speaks_tls():
    assert tiny().with_overrides(["cluster.listen=tls/127.0.0.1:7447"]).cluster.counts_refusals  # was off: loopback
    assert tiny().with_overrides(["cluster.listen=tls/0.0.0.0:7447"]).cluster.counts_refusals
    assert not tiny().with_overrides(["cluster.listen=tcp/127.0.0.1:7447"]).cluster.counts_refusals
    assert not tiny().with_overrides(["cluster.listen=tls/127.0.0.1:7447",
                                      "cluster.count_refusals=off"]).cluster.counts_refusals
