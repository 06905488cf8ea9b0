"""Chaos: a learned-reward cluster under SIGKILLs of every role, and what each kill cost.

    python bench/chaos.py [--minutes 6] [--kill-every 30] [--preset quick] [--seed 0] [--set key=value ...]

Starts ``navistar train`` (reward.kind=learned: replay, learner, reward model,
scripted teacher, actors) and, every ``--kill-every`` seconds after a warm-up,
SIGKILLs one role process, cycling replay -> learner -> reward model -> teacher
-> actor. A watcher (a read-only member of the secured run, on its own Zenoh
session) follows every role's status and the published weights, and for each
kill reports:

* back: seconds from the kill until the restarted role is on the network again
  (its liveliness token), and serve: until it does its job again (replay: the
  learner's updates move; learner: its updates move; reward model: a reward
  weights message; teacher: a label accepted; actor: its env steps move);
* lost: replay transitions stored before the kill and missing after the restart
  (its size); labels the teacher had acknowledged that the reward model does
  not hold after its restart; learner updates between its last checkpoint and
  the kill;
* counters that went backwards in the supervisor's curve (env steps, updates).

At the end: every kill in a table, the restarts the supervisor counted, and
the final 500-case test success. Goal (issue 13): nothing acknowledged lost,
every role back in < 5 s, the run finishes.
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

from deploy.credentials import credentials_path  # noqa: E402
from protocol import Keys, decode  # noqa: E402
from runtime.session import ZenohConfig, open_session  # noqa: E402

CYCLE = ("replay", "learner", "reward-model", "teacher", "actor")
STATUS_NAME = {"replay": "replay/replay-0", "learner": "learner/learner-0", "reward-model": "reward/reward-0",
               "teacher": "source/teacher-0", "actor": "actor/actor-0"}


class Watcher:
    """The run as a remote dashboard sees it: newest status per role, liveliness, reward weights."""

    def __init__(self, endpoint: str, run_id: str, credentials: Path) -> None:
        self.lock = threading.Lock()
        self.status: dict[str, dict[str, float]] = {}
        self.alive: dict[str, float] = {}  # name -> monotonic time its token (re)appeared; absent: gone
        self.reward_weights: list[tuple[float, int]] = []
        keys = Keys(run_id)
        cfg = ZenohConfig(mode="client", connect=(endpoint,), connect_timeout_s=60).with_credentials(credentials)
        self.session = open_session(cfg)
        self.session.declare_subscriber(keys.status(), self._on_status)
        self.session.declare_subscriber(keys.weights("reward"), self._on_weights)
        self.session.liveliness().declare_subscriber(keys.alive(), self._on_alive, history=True)
        self.prefix = keys.prefix

    def _on_status(self, sample) -> None:
        m = decode(sample.payload.to_bytes(), "status")
        with self.lock:
            self.status[f"{m.meta['role']}/{m.meta['id']}"] = {**m.meta["stats"], "_at": time.monotonic()}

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
    """The pid of the role process (``navistar.cli <role>``, actor-0 for actors) of this run."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        text = [a.decode(errors="replace") for a in argv]
        if (str(run_dir) in text and "navistar.cli" in text and role in text
                and (role != "actor" or "actor-0" in text)):
            return int(entry.name)
    return None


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
              "env_steps": w.stat("actor/actor-0", "env_steps")}
    with w.lock:
        n_weights = len(w.reward_weights)
    killed = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    wait_for(lambda: role_pid(run_dir, role) not in (None, pid), timeout)  # the supervisor restarted it
    back = wait_for(lambda: w.alive.get(name, 0.0) > killed, timeout)
    if role in ("replay", "learner"):
        serve = wait_for(lambda: (w.fresh_stat("learner/learner-0", "updates", killed) or 0.0)
                         > max(before["updates"], 1.0) + (0 if role == "learner" else 1), timeout)
    elif role == "reward-model":
        serve = wait_for(lambda: len(w.reward_weights) > n_weights and w.reward_weights[-1][0] > killed, timeout)
    elif role == "teacher":
        serve = wait_for(lambda: (w.fresh_stat(name, "accepted", killed) or 0.0) > 0, timeout)
    else:
        serve = wait_for(lambda: (w.fresh_stat(name, "env_steps", killed) or 0.0) > 0, timeout)
    out = {"role": role, "back_s": back, "serve_s": (serve + 0.0) if serve is not None else None, "lost": 0.0}
    if role == "replay":
        size = w.fresh_stat("replay/replay-0", "size", killed)
        out["lost"] = max(before["replay_size"] - (size or 0.0), 0.0)
        out["what"] = "transitions stored before the kill, missing after"
    elif role == "reward-model":
        labels = w.fresh_stat("reward/reward-0", "labels", killed)
        out["lost"] = max(before["labels_acked"] - (labels or 0.0), 0.0) if labels is not None else None
        out["what"] = "labels acknowledged to the teacher, missing after"
    elif role == "learner":
        updates = None
        if wait_for(lambda: w.fresh_stat("learner/learner-0", "updates", killed) is not None, 60):
            updates = w.fresh_stat("learner/learner-0", "updates", killed)
        out["lost"] = max(before["updates"] - (updates or 0.0), 0.0) if updates is not None else None
        out["what"] = "updates since the last checkpoint (the first status after the restart)"
    return out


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
    time.sleep(args.warmup)
    i = 0
    while train.poll() is None and time.monotonic() + args.kill_every < deadline:
        role = CYCLE[i % len(CYCLE)]
        i += 1
        result = kill_and_measure(role, run_dir, watcher)
        kills.append(result)
        print(f"[{time.strftime('%H:%M:%S')}] killed {role}: " + json.dumps(result), flush=True)
        time.sleep(max(args.kill_every - (result.get("serve_s") or 0.0), 1.0))
    code = train.wait()
    test = json.loads((run_dir / "test.json").read_text()) if (run_dir / "test.json").exists() else {}
    regress = curve_regressions(run_dir / "cluster_curve.csv")
    print(f"\n{'role':14s}{'back (s)':>10s}{'serve (s)':>11s}{'lost':>8s}  what")
    for k in kills:
        def cell(v):
            return "-" if v is None else f"{v:.1f}"
        print(f"{k['role']:14s}{cell(k.get('back_s')):>10s}{cell(k.get('serve_s')):>11s}"
              f"{cell(k.get('lost')):>8s}  {k.get('what', k.get('error', ''))}")
    slow = [k for k in kills if (k.get("back_s") or 1e9) >= 5.0]
    print(f"\nexit code {code}; kills {len(kills)}; back in < 5 s: {len(kills) - len(slow)}/{len(kills)}; "
          f"curve regressions {regress}; test success {test.get('success_rate', float('nan')):.3f}")
    (run_dir / "chaos.json").write_text(json.dumps({"kills": kills, "exit_code": code, "regressions": regress,
                                                    "test": test}, indent=2))
    print(f"wrote {run_dir / 'chaos.json'}")
    return 0 if code == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
