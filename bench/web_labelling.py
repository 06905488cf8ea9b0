"""People label a NaviSTAR run in browsers, at human pace: labels lost, the learner's wait, page latencies.

    python bench/web_labelling.py [--minutes 5] [--preset quick] [--deadline 4] [--lead 1500]
                                  [--out runs/web_labelling] [--screenshot docs/figures/web_labeller.png]
                                  [--set key=value ...]

Runs ``navistar train`` (the preset's learned reward, STAR + SAC) with the scripted teacher off, and
``navistar label --web`` joined as source human-0 for two people, alice and bob, each in a headless Chromium
(Debian's package, driven by Selenium) answering by script: every 3-5 s (uniform) a key, chosen from the two
segments' summaries (a collision loses, an arrival wins, else the larger progress; bob flips one answer in
ten). The rounds are due as usual; ``--lead`` queues each this many env steps early and ``--deadline`` is
``reward.round_deadline_s``. Prints and appends to ``docs/results/web_labelling.csv``: answers given,
acknowledged, stored (under the person), lost (acknowledged but not in the run's label store); the learner's
time in ``waiting for reward`` (all of it and the longest stretch); page load and the time from an answer to
the next query on screen, both measured in the browser; the reward model's version, held-out accuracy and
the agreement between the two people. ``--screenshot`` saves the page as alice sees it at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from results import append_row, reference_gflops

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "docs" / "results" / "web_labelling.csv"
COLUMNS = ("date", "commit", "preset", "minutes", "deadline_s", "lead_steps", "overrides", "reference_gflops",
           "answers", "acknowledged", "refused", "stored", "lost", "second_opinions", "learner_wait_s",
           "learner_longest_wait_s",
           "page_load_ms_max", "next_query_ms_p50", "next_query_ms_p95", "next_query_ms_max", "reward_version",
           "holdout_accuracy", "people_agreement", "updates", "env_steps")
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--window-size=1100,1000")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def browser(profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for flag in (*FLAGS, f"--user-data-dir={profile}"):
        options.add_argument(flag)
    return webdriver.Chrome(options=options, service=Service(executable_path="/usr/bin/chromedriver"))


def score(summary: str) -> float:
    """The script's judgement of one side's summary line."""
    progress = float(re.search(r"progress ([+-][0-9.]+) m", summary).group(1))
    close = int(re.search(r"(\d+) steps within", summary).group(1))
    return progress - 0.2 * close - 10.0 * ("end: collision" in summary) + 5.0 * ("end: arrived" in summary)


class Person(threading.Thread):
    def __init__(self, url: str, profile: Path, seed: int, flip: float, stop: threading.Event,
                 screenshot: tuple[float, str] | None = None) -> None:
        super().__init__(daemon=True)
        self.screenshot = screenshot  # (at time.time(), PNG path): the page as this person sees it then
        self.url, self.profile, self.rng, self.flip, self.stop = url, profile, random.Random(seed), flip, stop
        self.page_load_ms: list[float] = []
        self.answers = 0
        self.acks: list[dict] = []
        self.timings: list[float] = []
        self.driver = None
        self.error: BaseException | None = None

    def run(self) -> None:
        from selenium.webdriver.common.by import By

        try:
            self.driver = driver = browser(self.profile)
            driver.get(self.url)
            for _ in range(3):
                driver.refresh()
                self.page_load_ms.append(driver.execute_script(
                    "const n = performance.getEntriesByType('navigation')[0]; return n.loadEventEnd - n.startTime"))
            body = driver.find_element(By.TAG_NAME, "body")
            while not self.stop.is_set():
                current = driver.execute_script("return window.navistar.current")
                if self.screenshot and time.time() >= self.screenshot[0] and current and driver.execute_script(
                        "return window.navistar.drawn > 0"):
                    time.sleep(1.5)  # a few frames into the clip
                    driver.save_screenshot(self.screenshot[1])
                    self.screenshot = None
                if not current:
                    self.stop.wait(0.2)
                    continue
                if self.stop.wait(self.rng.uniform(3.0, 5.0)):  # deciding
                    break
                left, right = score(current["left"]), score(current["right"])
                key = "e" if abs(left - right) < 0.05 else ("l" if left > right else "r")
                if key != "e" and self.rng.random() < self.flip:
                    key = "r" if key == "l" else "l"
                if driver.execute_script("return window.navistar.current && window.navistar.current.query_id") \
                        != current["query_id"]:
                    continue  # it went back to the queue meanwhile
                body.send_keys(key)
                self.answers += 1
            time.sleep(6.0)  # the last acknowledgements
            self.acks = driver.execute_script("return window.navistar.acks")
            self.timings = driver.execute_script("return window.navistar.timings")
        except BaseException as err:
            self.error = err


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(int(q * len(ordered)), len(ordered) - 1)] if ordered else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=5.0)
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--deadline", type=float, default=4.0, help="reward.round_deadline_s")
    parser.add_argument("--lead", type=int, default=1500, help="reward.round_lead_steps")
    parser.add_argument("--out", default="runs/web_labelling")
    parser.add_argument("--screenshot", help="save the page as alice sees it at the end (PNG)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    args = parser.parse_args()

    from protocol import Keys, decode
    from reward_model.store import LabelStore
    from runtime.session import ZenohConfig, open_session

    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / f"run-{time.strftime('%Y%m%d-%H%M%S')}"
    gflops = reference_gflops()
    port, web_port = free_port(), free_port()
    overrides = ["reward.kind=learned", "reward.scripted_teacher=false", f"reward.round_deadline_s={args.deadline}",
                 f"reward.round_lead_steps={args.lead}", "test_episodes=0", f"cluster.listen=tcp/127.0.0.1:{port}",
                 *args.overrides]
    train = subprocess.Popen([sys.executable, "-m", "navistar.cli", "train", "--preset", args.preset, "--run-dir",
                              str(run_dir), "--minutes", str(args.minutes), "--no-progress",
                              *[a for o in overrides for a in ("--set", o)]], cwd=ROOT,
                             stdout=open(out / "train.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
    credentials = run_dir / "secrets" / "source.human-0.json"
    while not (credentials.exists() and (run_dir / "config.json").exists()):
        if train.poll() is not None:
            sys.exit(f"navistar train ended early: {(out / 'train.log').read_text()[-2000:]}")
        time.sleep(0.2)
    web = subprocess.Popen([sys.executable, "-m", "navistar.cli", "label", "--web", f"127.0.0.1:{web_port}",
                            "--connect", f"tcp/127.0.0.1:{port}", "--run-id", run_dir.name, "--credentials",
                            str(credentials), "--labellers", "alice", "bob", "--out", str(out / "web"),
                            "--run-config", str(run_dir / "config.json")], cwd=ROOT,
                           stdout=open(out / "web.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
    states: list[tuple[float, str, dict]] = []
    spy = open_session(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",)).with_credentials(
        run_dir / "secrets" / "source.human-1.json"))
    keys = Keys(run_dir.name)
    spy.declare_subscriber(keys.status("learner", "*"), lambda s: states.append(
        (time.time(), (m := decode(s.payload.to_bytes()).meta)["state"], m.get("stats", {}))))
    reward_stats: dict = {}
    spy.declare_subscriber(keys.status("reward", "*"),
                           lambda s: reward_stats.update(decode(s.payload.to_bytes()).meta.get("stats", {})))
    while True:
        try:
            socket.create_connection(("127.0.0.1", web_port), timeout=0.5).close()
            break
        except OSError:
            if web.poll() is not None:
                sys.exit(f"the web labeller ended: {(out / 'web.log').read_text()[-2000:]}")
            time.sleep(0.3)
    accounts = json.loads((out / "web" / "labellers.json").read_text())
    stop = threading.Event()
    shot = (time.time() + 0.8 * 60 * args.minutes, str(Path(args.screenshot).resolve())) if args.screenshot else None
    people = [Person(f"http://127.0.0.1:{web_port}/login?token={accounts[name]}",
                     Path(tempfile.mkdtemp(prefix="chromium-")), seed, flip, stop, shot if seed == 0 else None)
              for seed, (name, flip) in enumerate((("alice", 0.0), ("bob", 0.1)))]
    for person in people:
        person.start()
    try:
        train.wait()
    finally:
        stop.set()
        for person in people:
            person.join(timeout=60)
        for person in people:
            if person.driver is not None:
                person.driver.quit()
        web.send_signal(signal.SIGINT)
        web.wait(timeout=60)
        spy.close()
    for person in people:
        if person.error is not None:
            print(f"a browser failed: {person.error!r}", file=sys.stderr)

    store = LabelStore(next(run_dir.rglob("labels.sqlite")))
    names = ("alice", "bob")
    acked = {(a["query_id"], n) for n, p in zip(names, people, strict=True) for a in p.acks
             if a["accepted"] and a["reason"] == "ok"}
    opinions = {(a["query_id"], n) for n, p in zip(names, people, strict=True) for a in p.acks
                if a["accepted"] and a["reason"] == "second_opinion"}
    stored = {(lab.query_id, lab.labeller.partition("@")[0]) for lab in store.labels()}
    stored_opinions = {(q, who.partition("@")[0]) for q, who, _ in store.opinions()}
    lost = len(acked - stored) + len(opinions - stored_opinions)
    waiting = [t for t, state, _ in states if state == "waiting for reward"]
    spans, start, last = [], None, None
    for t, state, _ in states:
        if state == "waiting for reward":
            start = t if start is None else start
            last = t
        elif start is not None:
            spans.append(t - start)
            start = None
    if start is not None:
        spans.append(last - start)
    load = [ms for p in people for ms in p.page_load_ms]
    nxt = [ms for p in people for ms in p.timings]
    final = states[-1][2] if states else {}
    import subprocess as sp

    row = {"date": time.strftime("%Y-%m-%d"), "preset": args.preset, "minutes": args.minutes,
           "commit": sp.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip(),
           "deadline_s": args.deadline, "lead_steps": args.lead, "overrides": " ".join(args.overrides),
           "reference_gflops": round(gflops, 1), "answers": sum(p.answers for p in people),
           "acknowledged": len(acked) + len(opinions), "stored": len(acked & stored),
           "refused": sum(len(p.acks) for p in people) - len(acked) - len(opinions),
           "lost": lost, "second_opinions": len(opinions & stored_opinions),
           "learner_wait_s": round(sum(spans), 1), "learner_longest_wait_s": round(max(spans, default=0.0), 1),
           "page_load_ms_max": _ms(max(load, default=float("nan"))),  # None: no page / no query was timed
           "next_query_ms_p50": _ms(percentile(nxt, 0.5)), "next_query_ms_p95": _ms(percentile(nxt, 0.95)),
           "next_query_ms_max": _ms(max(nxt, default=float("nan"))),
           "reward_version": reward_stats.get("reward_version"),
           "holdout_accuracy": reward_stats.get("holdout_accuracy"),
           "people_agreement": reward_stats.get("people_agreement"),
           "updates": final.get("updates"), "env_steps": final.get("env_steps")}
    print(json.dumps(row, indent=1))
    print(f"{row['answers']} answers, {row['acknowledged']} acknowledged as stored ({row['refused']} refused), "
          f"{row['stored']} found stored + "
          f"{row['second_opinions']} second opinions, {lost} lost; the learner waited {row['learner_wait_s']} s "
          f"in all for a reward (longest {row['learner_longest_wait_s']} s, {len(waiting)} status reports); page "
          f"load <= {row['page_load_ms_max']} ms; next query {row['next_query_ms_p50']} ms (p50), "
          f"{row['next_query_ms_p95']} ms (p95) after an answer")
    append_row(RESULTS, COLUMNS, row)
    return 0 if lost == 0 else 1



def _ms(value: float) -> int | None:
    return round(value) if math.isfinite(value) else None

if __name__ == "__main__":
    sys.exit(main())
