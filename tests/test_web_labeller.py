"""People label a live run in a real browser: headless Chromium (Debian's package) driven by Selenium.

A secured learned-reward run with no scripted teacher; ``navistar label --web`` joins it as source human-0 and
serves two people, alice and bob, each in a browser of their own. Checked: every label a browser saw
acknowledged is in the run's label store under that person; bob walks away holding two queries and the
learner's wait for its first reward stays within the round's deadline; a label forged as another source is
refused; bad requests get a clear error. Measured in the browser: page load and the next query shown after an
answer (targets < 1 s and < 300 ms on loopback).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from deploy.credentials import credentials_path
from protocol import Keys, decode, encode
from protocol.messages import preference_label_message
from reward_model.store import LabelStore
from runtime.session import ZenohConfig, open_session
from runtime.transport import poll
from tests.conftest import TINY, free_port, processes_mentioning

pytestmark = pytest.mark.cluster

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1100,1000")


def _why_no_browser() -> str:
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "the selenium package is missing (scripts/install.sh installs it)"
    for path in (CHROMIUM, CHROMEDRIVER):
        if not path.exists():
            return f"{path} is missing (scripts/install.sh installs Debian's chromium and chromium-driver)"
    return ""


def browser(profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for flag in (*CHROMIUM_FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    return webdriver.Chrome(options=options, service=Service(executable_path=str(CHROMEDRIVER)))


def _wait_port(port: int, timeout_s: float) -> bool:
    def up() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return True
        except OSError:
            return False
    return poll(up, timeout_s, 0.2)


def _http(url: str, data: bytes | None = None, cookie: str = "") -> tuple[int, dict]:
    request = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json",
                                                              **({"Cookie": cookie} if cookie else {})})
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code


class Labeller(threading.Thread):
    """One person in one browser: logs in, then answers ``labels`` queries ``every_s`` apart with the keys
    (``walk_after``: stops answering after that many, leaving the queries it holds open)."""

    def __init__(self, url: str, profile: Path, labels: int, every_s: float, keys: str) -> None:
        super().__init__(daemon=True)
        self.url, self.profile, self.labels, self.every_s, self.keys = url, profile, labels, every_s, keys
        self.page_load_ms: list[float] = []
        self.timings: list[float] = []
        self.acks: list[dict] = []
        self.error: BaseException | None = None
        self.driver = None

    def run(self) -> None:
        from selenium.webdriver.common.by import By
        from selenium.webdriver.support.ui import WebDriverWait

        try:
            self.driver = driver = browser(self.profile)
            driver.get(self.url)  # the login link: sets the session cookie, redirects to the page
            for _ in range(3):  # a fresh load of the page itself, as a person reloading it
                driver.refresh()
                self.page_load_ms.append(driver.execute_script(
                    "const n = performance.getEntriesByType('navigation')[0]; return n.loadEventEnd - n.startTime"))
            body = driver.find_element(By.TAG_NAME, "body")
            for i in range(self.labels):
                shown = WebDriverWait(driver, 60, 0.05).until(lambda d: d.find_element(By.TAG_NAME, "body")
                                                              .get_attribute("data-query"))
                time.sleep(self.every_s)  # deciding
                body.send_keys(self.keys[i % len(self.keys)])
                WebDriverWait(driver, 30, 0.05).until(
                    lambda d, q=shown: d.execute_script("return window.navistar.acks.some(a => a.query_id === "
                                                        "arguments[0])", q))
            self.acks = driver.execute_script("return window.navistar.acks")
            self.timings = driver.execute_script("return window.navistar.timings")
        except BaseException as err:  # reported by the test
            self.error = err


@pytest.mark.skipif(bool(_why_no_browser()), reason=_why_no_browser() or "browser present")
def test_people_label_a_live_run_in_a_browser(tmp_path):
    run_dir, port, web_port = tmp_path / "webrun", free_port(), free_port()
    deadline_s = 5.0
    overrides = [*TINY, "reward.kind=learned", "reward.scripted_teacher=false", "reward.first_round_steps=300",
                 "reward.unsupervised_steps=0", "reward.hidden=[32,32]", "reward.segment_length=12",
                 "reward.queries_per_round=12", "reward.train_every_labels=6", f"reward.round_deadline_s={deadline_s}",
                 "reward.query_timeout_s=20", "reward.max_offers=2", "reward.round_every_steps=1500",
                 "total_env_steps=1000000000", f"cluster.listen=tcp/127.0.0.1:{port}"]
    train = subprocess.Popen([sys.executable, "-m", "navistar.cli", "train", "--run-dir", str(run_dir), "--minutes",
                              "3", "--no-progress", *[a for o in overrides for a in ("--set", o)]],
                             stdout=open(tmp_path / "train.log", "w"), stderr=subprocess.STDOUT, cwd=ROOT)  # noqa: SIM115
    web = None
    people: list[Labeller] = []
    learner_states: list[tuple[float, str, float]] = []
    try:
        mine = credentials_path(run_dir, "source", "human-0")
        assert poll(lambda: mine.exists() and (run_dir / "config.json").exists(), 60, 0.2), \
            (tmp_path / "train.log").read_text()
        web = subprocess.Popen([sys.executable, "-m", "navistar.cli", "label", "--web", f"127.0.0.1:{web_port}",
                                "--connect", f"tcp/127.0.0.1:{port}", "--run-id", run_dir.name, "--credentials",
                                str(mine), "--labellers", "alice", "bob", "--out", str(tmp_path / "web"),
                                "--run-config", str(run_dir / "config.json"), "--share", "0.5"],
                               stdout=subprocess.PIPE, stderr=open(tmp_path / "web.log", "w"), text=True,  # noqa: SIM115
                               cwd=ROOT)
        assert _wait_port(web_port, 90), (tmp_path / "web.log").read_text()
        accounts = json.loads((tmp_path / "web" / "labellers.json").read_text())

        # A watcher with another member's credentials: the learner's states, and a forged label.
        spy = open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)).with_credentials(
            credentials_path(run_dir, "source", "human-1")))
        keys = Keys(run_dir.name)
        def on_learner(sample) -> None:
            meta = decode(sample.payload.to_bytes()).meta
            learner_states.append((time.time(), meta["state"],
                                   meta.get("stats", {}).get("reward_version", 0.0)))
        spy.declare_subscriber(keys.status("learner", "*"), on_learner)

        # Bad requests: one clear error each, nothing stored.
        base = f"http://127.0.0.1:{web_port}"
        assert _http(f"{base}/api/queue")[0] == 401
        assert _http(f"{base}/api/label", b'{"query_id": "q", "label": "left"}')[0] == 401
        assert _status(f"{base}/login?token=wrong-token-xxxxxxxx") == 401
        profiles = [Path(tempfile.mkdtemp(prefix="chromium-", dir=tmp_path)) for _ in range(2)]
        alice = Labeller(f"{base}/login?token={accounts['alice']}", profiles[0], labels=6, every_s=2.5, keys="lrle")
        bob = Labeller(f"{base}/login?token={accounts['bob']}", profiles[1], labels=2, every_s=2.5, keys="r")
        people = [alice, bob]
        for person in people:
            person.start()
        for person in people:
            person.join(timeout=240)
            assert person.error is None, f"{person.url}: {person.error!r}"
        # bob walked away holding his current and next query; alice goes on. The learner did not wait on him.
        assert poll(lambda: any(v >= 1 for _, _, v in learner_states), 60, 0.2), learner_states[-5:]
        cookie = alice.driver.get_cookie("navistar_session")
        status, body = _http(f"{base}/api/label", b'{"query_id": "q-not-hers", "label": "left"}',
                             f"navistar_session={cookie['value']}")
        assert status == 404 and "not a query shown to alice" in body["error"], body
        status, body = _http(f"{base}/api/label", b'{"query_id": "q", "label": "sideways"}',
                             f"navistar_session={cookie['value']}")
        assert status == 400 and "label: must be one of left, right, equal, skip" in body["error"], body
        status, body = _http(f"{base}/api/label", b"not json", f"navistar_session={cookie['value']}")
        assert status == 400 and "body: must be JSON" in body["error"], body

        # A forged source: human-1 claims human-0, on its own key (refused by the reward model) and on
        # human-0's (dropped by the router's ACL: no answer at all).
        forged = encode(preference_label_message(alice.acks[0]["query_id"], "human-0", "left", "alice"))
        replies = list(spy.get(keys.prefs_label("human-1"), payload=forged, timeout=5))
        ack = decode(replies[0].ok.payload.to_bytes())
        assert not ack.meta["accepted"] and ack.meta["reason"] == "key", ack.meta
        assert [r for r in spy.get(keys.prefs_label("human-0"), payload=forged, timeout=3) if r.ok] == []

        screenshot = os.environ.get("NAVISTAR_WEB_SCREENSHOT")  # the figure of docs/reward_model.md
        if screenshot:
            from selenium.webdriver.support.ui import WebDriverWait

            WebDriverWait(alice.driver, 60, 0.1).until(lambda d: d.execute_script(
                "return window.navistar.current && window.navistar.drawn > 0"))
            time.sleep(2.0)  # a few frames into the clip
            alice.driver.save_screenshot(screenshot)
        spy.close()
    finally:
        for person in people:
            if person.driver is not None:
                person.driver.quit()
        for proc in (web, train):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in (web, train):
            if proc is not None:
                try:
                    proc.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    proc.kill()
    print((tmp_path / "web.log").read_text()[-2000:])

    # Acknowledged = stored, under the person who answered.
    acked = {(a["query_id"], who) for who, person in (("alice", alice), ("bob", bob)) for a in person.acks
             if a["accepted"] and a["reason"] == "ok"}
    opinions = {(a["query_id"], who) for who, person in (("alice", alice), ("bob", bob)) for a in person.acks
                if a["accepted"] and a["reason"] == "second_opinion"}
    store = LabelStore(next(run_dir.rglob("labels.sqlite")))
    stored = {(lab.query_id, lab.labeller.partition("@")[0]) for lab in store.labels()}
    assert acked and acked <= stored, (acked, stored)
    assert {lab.labeller for lab in store.labels()} <= {"alice@human-0", "bob@human-0"}
    assert opinions <= {(q, who.partition("@")[0]) for q, who, _ in store.opinions()}
    assert len(acked) + len(opinions) == sum(len(p.acks) for p in people)  # every answer acknowledged, none lost
    # Two people at once never got the same query from the reward model (second opinions are shown on purpose).
    assert not ({q for q, w in acked if w == "alice"} & {q for q, w in acked if w == "bob"})
    # The learner's wait for its first reward ended at the round's deadline, or at the first label after it,
    # (+ training and publishing: a few seconds on a loaded host), though bob held two of the round's queries.
    waiting = [t for t, state, _ in learner_states if state == "waiting for reward"]
    rewarded = min(t for t, _, version in learner_states if version >= 1)
    first_label = min(lab.created for lab in store.labels())
    reward_log = (run_dir / "logs" / "reward-model.log").read_text()
    if waiting:
        first_fit = next((line for line in reward_log.splitlines() if "reward model v1:" in line), "no v1 line")
        assert rewarded - max(waiting[0] + deadline_s, first_label) < 5.0, (waiting[0], first_label, rewarded,
                                                                          first_fit)
    assert f"round 1 deadline ({deadline_s:.0f} s) passed" in reward_log, reward_log[-3000:]
    load_ms = [ms for p in people for ms in p.page_load_ms]
    next_ms = [ms for p in people for ms in p.timings]
    print(f"page load {min(load_ms):.0f}-{max(load_ms):.0f} ms; next query shown {min(next_ms):.0f}-"
          f"{max(next_ms):.0f} ms after an answer (median {sorted(next_ms)[len(next_ms) // 2]:.0f}); learner "
          f"waited {rewarded - waiting[0] if waiting else 0:.1f} s for its first reward, "
          f"{rewarded - max(waiting[0] + deadline_s, first_label) if waiting else 0:.1f} s past the deadline or "
          "the first label")
    # The targets are < 1 s and < 300 ms; on a host shared with other heavy work they can be missed, so the test
    # holds a bound three times wider, which a page that stopped preloading or grew slow to load would break.
    median_next = sorted(next_ms)[len(next_ms) // 2]
    print(f"targets: page load < 1000 ms {'met' if max(load_ms) < 1000 else 'MISSED'}, next query < 300 ms "
          f"(median) {'met' if median_next < 300 else 'MISSED'}")
    assert max(load_ms) < 3000, load_ms
    assert median_next < 900, next_ms
    assert processes_mentioning(str(run_dir)) == []
    shutil.rmtree(tmp_path / "web" / "tls", ignore_errors=True)


def test_web_labeller_input_errors_are_one_line_each(tmp_path):
    from reward_model.web import load_accounts

    accounts = load_accounts(tmp_path / "people.json", ["alice", "bob"])
    assert set(accounts) == {"alice", "bob"} and all(len(t) >= 16 for t in accounts.values())
    assert (tmp_path / "people.json").stat().st_mode & 0o777 == 0o600
    assert load_accounts(tmp_path / "people.json", ["alice"]) == accounts  # tokens are kept
    for names, content, expected in (
        (["al ice"], None, "--labellers: 'al ice' must be 1-64 characters"),
        ([], None, "no labellers: name them with --labellers NAME"),
        ([], "{not json", "not JSON"),
        ([], '{"alice": "short"}', "must be a JSON object of name -> token (>= 16 characters)"),
    ):
        path = tmp_path / f"case-{len(content or '')}-{len(names)}.json"
        if content is not None:
            path.write_text(content)
        with pytest.raises(ValueError, match=re.escape(expected)):
            load_accounts(path, names)
    for argv, expected in (
        (["--web", "8765"], "--web: '8765' must be HOST:PORT"),
        (["--web", "127.0.0.1:8765", "--tls-cert", "x.pem"], "--tls-cert/--tls-key: give both"),
        (["--web", "127.0.0.1:8765", "--labellers", "a/b"], "--labellers: 'a/b' must be 1-64 characters"),
        (["--web", "127.0.0.1:8765", "--labellers", "alice", "--share", "2"], "--share: must be in [0, 1]"),
    ):
        done = subprocess.run([sys.executable, "-m", "navistar.cli", "label", "--run-id", "r", "--out",
                               str(tmp_path / "out"), *argv], capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
        assert expected in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_only_holding_a_query_unanswered_counts_as_idle():
    """Waiting minutes for a first round is not idling; holding a query unanswered for idle_after_s is, and the
    person is fetched work again once they answer or touch the page."""
    from reward_model.web import Person, Prepared

    def query(qid: str) -> Prepared:
        return Prepared(qid, 1, 1e9, 0, 10, ("left", "right"), b"{}")

    alice = Person("alice")
    alice.active(0.0)  # logged in; the first round comes three minutes later
    assert alice.at_work(180.0, 60.0)
    alice.current = query("q1")
    alice.given(180.0)
    alice.next = query("q2")
    alice.given(190.0)  # the clock runs from the first query she holds unanswered
    assert alice.at_work(239.0, 60.0) and not alice.at_work(241.0, 60.0)
    alice.current, alice.next = alice.next, None  # she answers q1: the clock restarts on q2
    alice.active(250.0)
    assert alice.at_work(309.0, 60.0) and not alice.at_work(311.0, 60.0)
    alice.current = None  # q2 expired while she was away: still idle, nothing is fetched for an empty tab
    assert not alice.at_work(900.0, 60.0)
    alice.active(901.0)  # back at the page: she holds nothing, so nothing waits on her
    assert alice.holding_since is None and alice.at_work(5000.0, 60.0)
