"""Across machines for real: three network namespaces joined by veth links (addresses only inside them).

    A (10.77.0.1, 10.77.1.1): navistar train — router, replay, learner; no local actors
    B (10.77.0.2): two remote actors and a watcher (authenticated preference-source user, read-only)
    C (10.77.1.2): a peer with a wrong password

The router listens on TLS (beyond loopback it must). The B link is cut and restored while training runs.
Skipped, with the reason, where the machine forbids network namespaces (not root, no ``ip``, or the kernel refuses).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.credentials import credentials_path
from runtime.transport import poll
from tests.conftest import TINY, free_port, processes_mentioning

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')

SUFFIX = f"{os.getpid() % 100000}"
NS = {name: f"nv{name}{SUFFIX}" for name in "ABC"}
A_TO_B, A_TO_C = "10.77.0.1", "10.77.1.1"


WATCHER = """
import json, sys, threading, time
from protocol import decode, Keys
from runtime.session import ZenohConfig, open_session
endpoint, run, credentials, out = sys.argv[1:5]
status, lock = {}, threading.Lock()
def on_status(sample):
    m = decode(sample.payload.to_bytes(), "status")
    with lock:
        status[m.meta["role"] + "/" + m.meta["id"]] = m.meta["stats"]
session = open_session(ZenohConfig(mode="client", connect=(endpoint,)).with_credentials(credentials))
session.declare_subscriber(Keys(run).status(), on_status)
while True:
    time.sleep(0.3)
    with lock:
        text = json.dumps(status)
    with open(out + ".tmp", "w") as fh:
        fh.write(text)
    import os; os.replace(out + ".tmp", out)
"""


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def namespaces():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (`ip`) on this machine")
    try:
        for ns in NS.values():
            ip("netns", "add", ns)
        for peer, (here, there) in (("B", ("10.77.0.1", "10.77.0.2")), ("C", ("10.77.1.1", "10.77.1.2"))):
            a_side, p_side = f"va{peer}{SUFFIX}", f"vp{peer}{SUFFIX}"
            ip("link", "add", a_side, "type", "veth", "peer", "name", p_side)
            ip("link", "set", a_side, "netns", NS["A"])
            ip("link", "set", p_side, "netns", NS[peer])
            ip("-n", NS["A"], "addr", "add", f"{here}/24", "dev", a_side)
            ip("-n", NS[peer], "addr", "add", f"{there}/24", "dev", p_side)
            ip("-n", NS["A"], "link", "set", a_side, "up")
            ip("-n", NS[peer], "link", "set", p_side, "up")
            ip("-n", NS[peer], "link", "set", "lo", "up")
        ip("-n", NS["A"], "link", "set", "lo", "up")
        ip("-n", NS["C"], "route", "add", "10.77.0.0/24", "via", A_TO_C)  # C reaches the router's address
    except subprocess.CalledProcessError as err:
        _teardown()
        pytest.skip(f"network namespaces are not permitted here: {' '.join(err.cmd)}: {err.stderr.strip()}")
    yield NS
    _teardown()


def _teardown() -> None:
    for ns in NS.values():
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def in_ns(ns: str, *argv: str, log: Path | None = None) -> subprocess.Popen:
    out = open(log, "w") if log else subprocess.DEVNULL  # noqa: SIM115 - the child owns it
    return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "navistar.cli", *argv],
                            stdout=out, stderr=subprocess.STDOUT, cwd=Path(__file__).resolve().parents[1])


def test_remote_actors_train_across_namespaces_survive_a_link_cut_and_strangers_are_refused(namespaces, tmp_path):
    run_dir, port = tmp_path / "mh", free_port()
    endpoint = f"tls/{A_TO_B}:{port}"  # beyond loopback: TLS, the run's authority in every credentials file
    overrides = [*TINY, "cluster.num_actors=0", f"cluster.listen={endpoint}", "total_env_steps=1000000",
                 "cluster.restart_delay_s=0.5"]
    train = in_ns(NS["A"], "train", "--run-dir", str(run_dir), "--minutes", "1.0", "--no-progress",
                  *[a for o in overrides for a in ("--set", o)], log=tmp_path / "train.log")
    actors: list[subprocess.Popen] = []
    try:
        mine = [credentials_path(run_dir, "actor", f"actor-remote-{i}") for i in range(2)]
        assert poll(lambda: all(p.exists() for p in mine) and (run_dir / "config.json").exists(), 60, 0.2), \
            (tmp_path / "train.log").read_text()
        for i, credentials in enumerate(mine):
            actors.append(in_ns(NS["B"], "actor", "--connect", endpoint, "--run-dir", str(run_dir), "--id",
                                f"actor-remote-{i}", "--credentials", str(credentials),
                                log=tmp_path / f"actor-{i}.log"))

        # A stranger in C: a made-up password for a real user name is refused, in one line, exit 2.
        forged = tmp_path / "forged.json"
        root_ca = json.loads(mine[0].read_text())["tls_root_ca"]  # public: what a stranger may well have
        forged.write_text(json.dumps({"user": "actor.actor-remote-3", "password": "guess", "tls_root_ca": root_ca}))
        stranger = in_ns(NS["C"], "actor", "--connect", endpoint, "--run-dir", str(run_dir), "--id",
                         "actor-remote-3", "--credentials", str(forged), "--connect-timeout", "2",
                         log=tmp_path / "stranger.log")
        assert stranger.wait(timeout=60) == 2
        refused = (tmp_path / "stranger.log").read_text()
        assert "wrong password: the router refused user 'actor.actor-remote-3'" in refused, refused

        # A watcher in B: the run's status as seen from the remote machine (authenticated, read-only user).
        status_file = tmp_path / "status.json"
        watcher = subprocess.Popen(
            ["ip", "netns", "exec", NS["B"], sys.executable, "-c", WATCHER, endpoint, run_dir.name,
             str(credentials_path(run_dir, "source", "human-0")), str(status_file)],
            cwd=Path(__file__).resolve().parents[1], stderr=open(tmp_path / "watcher.log", "w"))  # noqa: SIM115
        actors.append(watcher)

        def reading(key: str, stat: str) -> float:
            try:
                return float(json.loads(status_file.read_text()).get(key, {}).get(stat, 0.0))
            except (OSError, ValueError):
                return 0.0

        assert poll(lambda: reading("learner/learner-0", "updates") > 50, 60, 0.2), \
            (tmp_path / "watcher.log").read_text()
        inserted_before_cut = reading("replay/replay-0", "inserts")

        ip("-n", NS["B"], "link", "set", f"vpB{SUFFIX}", "down")  # the link between the machines is cut ...
        time.sleep(4.0)
        ip("-n", NS["B"], "link", "set", f"vpB{SUFFIX}", "up")  # ... and back within Zenoh's 10 s lease
        updates_after = reading("learner/learner-0", "updates")
        assert poll(lambda: reading("replay/replay-0", "inserts") > inserted_before_cut + 500, 30, 0.2)
        assert poll(lambda: reading("learner/learner-0", "updates") > updates_after + 50, 30, 0.2)
        time.sleep(2.0)
        stepped = sum(reading(f"actor/actor-remote-{i}", "env_steps") for i in range(2))
        inserted = reading("replay/replay-0", "inserts")
        watcher.kill()
        print(f"after the cut: actors stepped {stepped:.0f}, replay stored {inserted:.0f}")
        # Status reports are up to a second old: what is missing is at most what was in flight then.
        in_flight = 2 * 2 * 4 * 4 * 8  # actors x status lag (~2 messages) x num_envs x send_every x slack
        assert inserted >= stepped - in_flight, (inserted, stepped)

        assert train.wait(timeout=120) == 0, (tmp_path / "train.log").read_text()[-2000:]
        # ... and the run counted the stranger's refused attempts (cluster.count_refusals: on beyond loopback)
        assert "connection attempts refused (invalid password" in (tmp_path / "train.log").read_text()
        for actor in actors[:2]:
            assert actor.wait(timeout=30) == 0  # the supervisor's stop reached them across the link
    finally:
        for proc in [train, *actors]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert processes_mentioning(str(run_dir)) == []
