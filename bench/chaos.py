"""Chaos: a learned-reward cluster under SIGKILLs of every role, and what each kill cost.

    python bench/chaos.py [--minutes 6] [--kill-every 30] [--preset quick] [--seed 0] [--set key=value ...]

Starts ``navistar train`` (reward.kind=learned: replay, learner, reward model,
scripted teacher, actors) and, every ``--kill-every`` seconds after a warm-up,
SIGKILLs one role process, cycling replay -> learner -> reward model -> teacher
-> actor. A watcher (a read-only member of the secured run, on its own Zenoh
session) follows every role's status and the published weights, and for each
kill reports:

* restart: seconds from the kill until the supervisor has started a new process,
  back: until the restarted role is on the network again (its liveliness
  token), status: until its first status (replay: what it reloaded, its
  subscriber already declared), and serve: until it does its job again
  (replay: the learner's updates move; learner: its updates move; reward model:
  a reward weights message; teacher: a label accepted; actor: its env steps
  move); every figure counts from the kill;
* lost: replay transitions stored before the kill and missing from the first
  status after the restart (its size); labels the reward model held or the
  teacher had acknowledged that it does not hold after its restart; learner
  updates between its last checkpoint and the kill;
* counters that went backwards in the supervisor's curve (env steps, updates).

At the end: every kill in a table, the restarts the supervisor counted, and
the final 500-case test success. Goal (issue 13): nothing acknowledged lost,
every role back in < 5 s, the run finishes; (issue 31) after a learner restart the
policy lag never negative (the actors take its weights at once), and what never
reached a replay counted by the replay and the actors.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from results import append_row, reference_gflops  # noqa: E402

from deploy.credentials import credentials_path  # noqa: E402
from protocol import Keys, decode  # noqa: E402
from runtime.session import ZenohConfig, open_session  # noqa: E402

CYCLE = ("replay", "learner", "reward-model", "teacher", "actor")
RESULTS = ROOT / "docs" / "results" / "chaos.csv"
COLUMNS = ("date", "commit", "minutes", "kill_every_s", "overrides", "exit_code", "kills", "back_under_5s",
           "back_median_s", "back_max_s", "stepped", "stored", "replay_lost", "labels_lost", "learner_updates_lost",
           "test_success", "reference_gflops", "policy_lag_min_after_learner_restart",
           "actor_adopts_restarted_learner_s", "replay_missed_transitions", "actors_sent_while_replay_silent")


def commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
STATUS_NAME = {"replay": "replay/replay-0", "learner": "learner/learner-0", "reward-model": "reward/reward-0",
               "teacher": "source/teacher-0", "actor": "actor/actor-0"}


class Watcher:
    """The run as a remote dashboard sees it: newest status per role, liveliness, reward weights."""

    def __init__(self, endpoint: str, run_id: str, credentials: Path) -> None:
        self.lock = threading.Lock()
        self.status: dict[str, dict[str, float]] = {}
        self.alive: dict[str, float] = {}  # name -> monotonic time its token (re)appeared; absent: gone
        self.reward_weights: list[tuple[float, int]] = []
        # The first status of a restarted process: what it reloaded, before new work fills the gap.
        self.armed: set[str] = set()
        self.first: dict[str, dict[str, float]] = {}
        keys = Keys(run_id)
        cfg = ZenohConfig(mode="client", connect=(endpoint,), connect_timeout_s=60).with_credentials(credentials)
        self.session = open_session(cfg)
        self.session.declare_subscriber(keys.status(), self._on_status)
        self.session.declare_subscriber(keys.weights("reward"), self._on_weights)
        self.session.liveliness().declare_subscriber(keys.alive(), self._on_alive, history=True)
        self.prefix = keys.prefix

    def _on_status(self, sample) -> None:
        m = decode(sample.payload.to_bytes(), "status")
        name, stats = f"{m.meta['role']}/{m.meta['id']}", {**m.meta["stats"], "_at": time.monotonic()}
        with self.lock:
            self.status[name] = stats
            if name in self.armed:
                self.armed.discard(name)
                self.first[name] = stats

    def arm(self, name: str) -> None:
        """Keep the next status of ``name`` in :attr:`first` (call when no status of its old process is in flight)."""
        with self.lock:
            self.first.pop(name, None)
            self.armed.add(name)

    def _on_weights(self, sample) -> None:
        m = decode(sample.payload.to_bytes(), "weights")
        with self.lock:
            self.reward_weights.append((time.monotonic(), int(m.meta["version"])))

    def _on_alive(self, sample) -> None:
        import zenoh

        name = str(sample.key_expr).removeprefix(f"{self.prefix}/alive/")
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive[name] = time.monotonic()
            else:
                self.alive.pop(name, None)

    def stat(self, name: str, key: str) -> float:
        with self.lock:
            return float(self.status.get(name, {}).get(key, 0.0))

    def fresh_stat(self, name: str, key: str, since: float) -> float | None:
        with self.lock:
            s = self.status.get(name, {})
            return float(s.get(key, 0.0)) if s.get("_at", 0.0) > since else None


def role_pid(run_dir: Path, role: str) -> int | None:
    """The pid of the role's process (actor-0 for actors), from the supervisor's ``RUN_DIR/logs/pids.json``
    (a role handed to a warm spare runs under the spare's command line, so ps cannot tell)."""
    try:
        pid = json.loads((run_dir / "logs" / "pids.json").read_text()).get(STATUS_NAME[role])
    except (OSError, ValueError):
        return None
    return int(pid) if pid and Path(f"/proc/{pid}").exists() else None


def wait_for(condition, timeout: float, step: float = 0.05) -> float | None:
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        if condition():
            return time.monotonic() - start
        time.sleep(step)
    return None


def kill_and_measure(role: str, run_dir: Path, w: Watcher, timeout: float = 120.0) -> dict:
    name = STATUS_NAME[role]
    pid = role_pid(run_dir, role)
    if pid is None:
        return {"role": role, "error": "process not found"}
    before = {"replay_size": w.stat("replay/replay-0", "size"), "updates": w.stat("learner/learner-0", "updates"),
              "labels_acked": w.stat("source/teacher-0", "accepted"), "labels": w.stat("reward/reward-0", "labels"),
              "env_steps": w.stat("actor/actor-0", "env_steps"),
              "actor_version": w.stat("actor/actor-0", "policy_version"),
              "reward_version": w.stat("reward/reward-0", "reward_version"),
              "rounds": w.stat("reward/reward-0", "rounds"), "budget_left": w.stat("reward/reward-0", "budget_left")}
    killed = time.monotonic()
    os.kill(pid, signal.SIGKILL)

    def after_kill(condition) -> float | None:
        # wait_for counts from its own start; the waits run one after another, so every figure is from the kill.
        return None if wait_for(condition, timeout) is None else time.monotonic() - killed

    restart = after_kill(lambda: role_pid(run_dir, role) not in (None, pid))  # the supervisor restarted it
    # Armed only now: the new process is still importing, and the killed one's last statuses arrived long ago.
    w.arm(name)
    with w.lock:
        n_weights = len(w.reward_weights)
    back = after_kill(lambda: w.alive.get(name, 0.0) > killed)
    status = after_kill(lambda: name in w.first)
    first = w.first.get(name, {})
    out: dict = {"role": role, "restart_s": restart, "back_s": back, "status_s": status}
    if role == "replay":
        # The learner's prefetched batches are spent long before the replay is back: updates that move past
        # their count now were sampled from the new replay.
        updates = w.stat("learner/learner-0", "updates")
        out["serve_s"] = after_kill(lambda: w.stat("learner/learner-0", "updates") > updates)
    elif role == "learner":  # a resumed learner starts at its checkpoint's count
        out["serve_s"] = after_kill(lambda: "updates" in first and w.stat(name, "updates") > first["updates"])
    elif role == "reward-model" and not before["reward_version"]:
        out["serve_s"], out["note"] = None, "no reward version yet: nothing to republish"  # would only time out
    elif role == "reward-model":
        out["serve_s"] = after_kill(lambda: len(w.reward_weights) > n_weights)
    elif role == "teacher" and not ((before["rounds"] or before["labels"]) and before["budget_left"]):
        out["serve_s"], out["note"] = None, "no feedback round yet (or no budget left): nothing to label"
    else:  # a new teacher / actor process counts from 0; its statuses are the ones after `first`
        key = "accepted" if role == "teacher" else "env_steps"
        out["serve_s"] = after_kill(lambda: name in w.first and w.stat(name, key) > 0)
    if role == "replay":
        out["lost"] = max(before["replay_size"] - first["size"], 0.0) if first else None
        out["what"] = "transitions stored before the kill, missing after"
    elif role == "reward-model":
        # The teacher's count restarts with it; what the reward model reported holding was acknowledged too.
        held = max(before["labels_acked"], before["labels"])
        out["lost"] = max(held - first["labels"], 0.0) if first else None
        out["what"] = "labels acknowledged to the teacher, missing after"
    elif role == "learner":
        out["lost"] = max(before["updates"] - first["updates"], 0.0) if first else None
        out["what"] = "updates since the last checkpoint (the first status after the restart)"
        out.update(policy_lag_after_restart(w, killed, before["actor_version"]))
    return out


def policy_lag_after_restart(w: Watcher, killed: float, actor_version: float, window_s: float = 15.0) -> dict:
    """For ``window_s`` after a learner restart: the lowest policy lag (the restarted learner's newest version minus
    the one actor-0 acts with; negative: the actors ignore its weights as older than theirs, issue 31) and when
    actor-0 first acted with a version newer than the one it held at the kill."""
    lags, adopted = [], None
    end = time.monotonic() + window_s
    while time.monotonic() < end:
        learner = w.fresh_stat("learner/learner-0", "policy_version", killed)
        actor = w.fresh_stat("actor/actor-0", "policy_version", killed)
        if learner is not None and actor is not None:
            lags.append(learner - actor)
        if adopted is None and actor is not None and actor > actor_version:
            adopted = time.monotonic() - killed
        time.sleep(0.1)
    return {"policy_lag_min": min(lags) if lags else None, "adopt_s": adopted}


def curve_regressions(path: Path) -> dict[str, int]:
    if not path.exists():
        return {}
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for column in ("env_steps", "updates"):
        values = [float(r[column]) for r in rows]
        out[column] = sum(1 for a, b in itertools.pairwise(values) if b < a)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=6.0, help="training budget (default 6)")
    p.add_argument("--kill-every", type=float, default=30.0, help="seconds between kills (default 30)")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds before the first kill (default 60)")
    p.add_argument("--preset", default="quick")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run folder (default runs/chaos-<time>)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    reference = reference_gflops()  # the machine's speed, before the run loads it
    print(f"machine reference: {reference:.1f} GFLOP/s (1 thread, 256x256 matmul chain)", flush=True)
    run_dir = Path(args.out or time.strftime("runs/chaos-%Y%m%d-%H%M%S")).resolve()
    from tests.conftest import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--preset", args.preset, "--minutes", str(args.minutes),
           "--run-dir", str(run_dir), "--no-progress", "--set", "reward.kind=learned", "--set", f"seed={args.seed}",
           "--set", f"cluster.listen={endpoint}", *[a for o in args.overrides for a in ("--set", o)]]
    print(f"[{time.strftime('%H:%M:%S')}] {' '.join(cmd[2:])}", flush=True)
    train = subprocess.Popen(cmd, cwd=ROOT)
    creds = credentials_path(run_dir, "source", "human-1")
    if wait_for(lambda: creds.exists(), 120) is None:
        train.kill()
        raise SystemExit("chaos: the run did not start (no credentials in its secrets/)")
    watcher = Watcher(endpoint, run_dir.name, creds)
    started = time.monotonic()
    kills: list[dict] = []
    deadline = started + args.minutes * 60 - 20
    try:
        time.sleep(args.warmup)
        i = 0
        while train.poll() is None and time.monotonic() + args.kill_every < deadline:
            role = CYCLE[i % len(CYCLE)]
            i += 1
            cycle_started = time.monotonic()
            result = kill_and_measure(role, run_dir, watcher)
            kills.append(result)
            print(f"[{time.strftime('%H:%M:%S')}] killed {role}: " + json.dumps(result), flush=True)
            time.sleep(max(args.kill_every - (time.monotonic() - cycle_started), 1.0))
    finally:
        missed = watcher.stat("replay/replay-0", "missed_transitions")
        # Summed over actor ids: a restarted actor counts from 0, so this is a lower bound.
        with watcher.lock:
            silent = sum(v.get("sent_while_replay_silent", 0.0) for k, v in watcher.status.items()
                         if k.startswith("actor/"))
        # A client session still open once the run's router is gone blocks the interpreter's exit for good.
        watcher.session.close()
    code = train.wait()
    test = json.loads((run_dir / "test.json").read_text()) if (run_dir / "test.json").exists() else {}
    regress = curve_regressions(run_dir / "cluster_curve.csv")
    print(f"\n{'role':14s}{'restart (s)':>12s}{'back (s)':>10s}{'status (s)':>12s}{'serve (s)':>11s}{'lost':>8s}  what")
    for k in kills:
        def cell(v):
            return "-" if v is None else f"{v:.1f}"
        print(f"{k['role']:14s}{cell(k.get('restart_s')):>12s}{cell(k.get('back_s')):>10s}{cell(k.get('status_s')):>12s}"
              f"{cell(k.get('serve_s')):>11s}"
              f"{cell(k.get('lost')):>8s}  {k.get('what', k.get('error', ''))}  {k.get('note', '')}")
    slow = [k for k in kills if (k.get("back_s") or 1e9) >= 5.0]
    print(f"\nexit code {code}; kills {len(kills)}; back in < 5 s: {len(kills) - len(slow)}/{len(kills)}; "
          f"curve regressions {regress}; test success {test.get('success_rate', float('nan')):.3f}")
    # Stepped vs stored: the actors' env steps (the supervisor's last curve row) against the replay's inserts.
    rows = list(csv.DictReader((run_dir / "cluster_curve.csv").open())) if (run_dir / "cluster_curve.csv").exists() \
        else []
    stepped = float(rows[-1]["env_steps"]) if rows else float("nan")
    state = run_dir / "replay" / "state.json"
    stored = float(json.loads(state.read_text())["inserts"]) if state.exists() else float("nan")
    # The curve's last row is up to 10 s old, so stored may exceed it; only a shortfall is a loss.
    print(f"env steps stepped {stepped:.0f} (the supervisor's last curve row), stored {stored:.0f} (the replay's "
          f"inserts); lost while a replay was down: {max(stepped - stored, 0.0):.0f}; the replay counted "
          f"{missed:.0f} transitions that never reached it, the actors {silent:.0f} sent after its last status")
    learner_kills = [k for k in kills if k["role"] == "learner"]
    lag_mins = [k["policy_lag_min"] for k in learner_kills if k.get("policy_lag_min") is not None]
    adopts = [k["adopt_s"] for k in learner_kills if k.get("adopt_s") is not None]
    print(f"after {len(learner_kills)} learner restarts: lowest policy lag {min(lag_mins) if lag_mins else '-'} "
          f"(negative: actors ignore the restarted learner's weights); actor-0 acted with newer weights after "
          f"{', '.join(f'{a:.1f}' for a in adopts) or '-'} s")
    (run_dir / "chaos.json").write_text(json.dumps({"kills": kills, "exit_code": code, "regressions": regress,
                                                    "test": test, "stepped": stepped, "stored": stored}, indent=2))
    print(f"wrote {run_dir / 'chaos.json'}")
    backs = sorted(k["back_s"] for k in kills if k.get("back_s") is not None)
    lost = {role: sum(k.get("lost") or 0.0 for k in kills if k["role"] == role)
            for role in ("replay", "reward-model", "learner")}
    append_row(RESULTS, COLUMNS, {
        "date": time.strftime("%Y-%m-%d"), "commit": commit(), "minutes": args.minutes, "kill_every_s": args.kill_every,
        "overrides": " ".join(args.overrides), "exit_code": code, "kills": len(kills),
        "back_under_5s": len(kills) - len(slow), "back_median_s": backs[len(backs) // 2] if backs else "",
        "back_max_s": backs[-1] if backs else "", "stepped": stepped, "stored": stored,
        "replay_lost": lost["replay"], "labels_lost": lost["reward-model"], "learner_updates_lost": lost["learner"],
        "test_success": test.get("success_rate", ""), "reference_gflops": reference,
        "policy_lag_min_after_learner_restart": min(lag_mins) if lag_mins else "",
        "actor_adopts_restarted_learner_s": max(adopts) if adopts else "",
        "replay_missed_transitions": missed, "actors_sent_while_replay_silent": silent,
    })
    print(f"appended to {RESULTS}")
    return 0 if code == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
