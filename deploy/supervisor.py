"""The local cluster supervisor: starts role processes, watches them, restarts dead actors, shows progress.

It hosts the Zenoh router every role connects to, so a remote machine joins
by pointing ``navistar actor --connect tcp/HOST:PORT`` at it. Children are
started in their own session (a terminal Ctrl-C reaches only the supervisor,
which then stops them in order) and with a parent-death signal, so no child
outlives a killed supervisor.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from tqdm import tqdm

from protocol import Keys, Message, RejectionCounter, encode
from runtime.session import ZenohConfig, open_session

log = logging.getLogger("navistar.deploy")
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


@dataclass
class RoleProcess:
    """One child process of the cluster."""

    role: str
    id: str
    argv: list[str]
    restart: bool
    log_path: Path
    process: subprocess.Popen | None = None
    restarts: int = 0
    started_at: float = 0.0
    quick_failures: int = 0  # consecutive non-zero exits soon after starting (a crash loop)
    # The command line of a restart, where it differs (the learner resumes from its newest checkpoint).
    restart_argv: list[str] | None = None

    def last_error(self, max_chars: int = 300) -> str:
        """The last line of the role's log that reads like an error (for a one-line report)."""
        try:
            with open(self.log_path, "rb") as fh:
                fh.seek(max(0, self.log_path.stat().st_size - 16384))
                lines = fh.read().decode(errors="replace").splitlines()
        except OSError:
            return ""
        lines = [line.strip() for line in lines if line.strip()]
        for line in reversed(lines):
            if "rror" in line or "Exception" in line or "failed" in line or "fatal" in line.lower():
                return line[:max_chars]
        return lines[-1][:max_chars] if lines else ""

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        log_file = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child, closed below
        try:
            argv = self.restart_argv if (self.restarts and self.restart_argv) else self.argv
            self.process = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True,
                                            preexec_fn=_die_with_parent,
                                            env={**os.environ, "NAVISTAR_RESTARTS": str(self.restarts)})
        finally:
            log_file.close()
        self.started_at = time.monotonic()

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()


@dataclass
class ClusterView:
    """What the supervisor has heard: status stats per role instance, liveliness, recent episodes."""

    status: dict[str, dict[str, float]] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    outcomes: deque = field(default_factory=lambda: deque(maxlen=200))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def role_stats(self, role: str) -> list[dict[str, float]]:
        with self.lock:
            return [s for key, s in self.status.items() if key.startswith(f"{role}/")]


class Supervisor:
    """Runs the role processes of one training run until the learner finishes or a stop is requested."""

    def __init__(self, keys: Keys, listen: str, processes: list[RoleProcess], restart_delay_s: float = 1.0,
                 max_restarts: int = 20, shutdown_timeout_s: float = 30.0, progress: bool = True,
                 crash_loop_exits: int = 3, crash_loop_s: float = 10.0,
                 curve_path: Path | None = None, curve_every_s: float = 10.0, tb_dir: Path | None = None,
                 router_config: ZenohConfig | None = None) -> None:
        self.keys = keys
        self.listen = listen
        # A role that exits non-zero this many times in a row, each within crash_loop_s of its start, is broken
        # (bad config, disk full), not unlucky: restarting it again only hides why.
        self.crash_loop_exits, self.crash_loop_s = crash_loop_exits, crash_loop_s
        self.failure = ""  # one line: which role ended the run, and its last error
        self.processes = processes
        self.restart_delay_s = restart_delay_s
        self.max_restarts = max_restarts
        self.shutdown_timeout_s = shutdown_timeout_s
        self.progress = progress
        self.view = ClusterView()
        self.curve_path, self.curve_every_s = curve_path, curve_every_s
        self._last_curve = 0.0
        self._run_started = time.monotonic()
        self._last_starved_warning = 0.0
        self._waiting_since: float | None = None
        self._last_waiting_warning = 0.0
        self._curve_failing = False
        self._sign_checked_version = 0.0
        self.tb_dir = tb_dir  # the curve's columns also go to TensorBoard (cluster/<column>, step = updates)
        self._tb = None
        self._curve_columns: tuple[str, ...] | None = None
        self._started = time.monotonic()
        self.rejections = RejectionCounter("supervisor")
        self.stop_requested = threading.Event()
        self.interrupted = False  # stopped by a signal (Ctrl-C / SIGTERM) rather than by the learner finishing
        # The router of the run; a secured run's config carries the user dictionary and the ACL.
        self.session = open_session(router_config or ZenohConfig(mode="router", listen=(listen,)))
        self._sent_stop = False
        self._subs = [
            self.session.declare_subscriber(keys.control, self._on_control),
            self.session.declare_subscriber(keys.status(), self._on_status),
            self.session.declare_subscriber(keys.episodes(), self._on_episodes),
            self.session.liveliness().declare_subscriber(keys.alive(), self._on_alive, history=True),
        ]
        self._control = self.session.declare_publisher(keys.control,
                                                       congestion_control=zenoh.CongestionControl.BLOCK)

    # ------------------------------------------------------------ callbacks
    def _on_control(self, sample: zenoh.Sample) -> None:
        """A stop this supervisor did not send (another peer's): the roles obey it, so end the run cleanly
        instead of restarting them as if they had crashed, and say where the stop came from."""
        message = self.rejections.decode(sample.payload.to_bytes(), "control")
        if message is None or self._sent_stop or message.meta["command"] != "stop":
            return
        if not self.stop_requested.is_set():
            self.failure = "a stop message arrived that this supervisor did not send (another peer on the router)"
            log.warning(self.failure)
            tqdm.write(f"[supervisor] warning: {self.failure}; the roles are stopping, ending the run")
            self.stop_requested.set()

    def _on_status(self, sample: zenoh.Sample) -> None:
        message = self.rejections.decode(sample.payload.to_bytes(), "status")
        if message is not None:
            key = f"{message.meta['role']}/{message.meta['id']}"
            stats = dict(message.meta.get("stats", {}))
            with self.view.lock:
                if message.meta["role"] == "actor" and "env_steps" in stats:
                    # A restarted actor counts from 0 again: keep what its predecessors collected, so the run's
                    # env-step counter never goes backwards.
                    before = self.view.status.get(key, {})
                    offset = before.get("_env_steps_offset", 0.0)
                    if stats["env_steps"] + offset < before.get("env_steps", 0.0):
                        offset = before["env_steps"]
                    stats["env_steps"] += offset
                    stats["_env_steps_offset"] = offset
                self.view.status[key] = {
                    **stats, "_at": time.monotonic(),
                    "_stopped": float(message.meta["state"] == "stopped"),
                    "_waiting_for_reward": float(message.meta["state"] == "waiting for reward"),
                }

    def _on_episodes(self, sample: zenoh.Sample) -> None:
        message = self.rejections.decode(sample.payload.to_bytes(), "episodes")
        if message is not None:
            with self.view.lock:
                self.view.outcomes.extend(message.arrays["outcome"].tolist())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).removeprefix(f"{self.keys.prefix}/alive/")
        with self.view.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.view.alive.add(name)
            else:
                self.view.alive.discard(name)

    # ---------------------------------------------------------------- running
    def run(self, done_role: str = "learner") -> int:
        """Start everything, supervise until ``done_role`` exits (0 = success) or a stop; returns its exit code."""
        def interrupt(*_) -> None:
            self.interrupted = True
            self.stop_requested.set()

        previous = signal.signal(signal.SIGINT, interrupt)
        signal.signal(signal.SIGTERM, interrupt)
        self._run_started = time.monotonic()
        for proc in self.processes:
            proc.start()
            log.info("started %s/%s (pid %d)", proc.role, proc.id, proc.process.pid)
        code = 0
        bar = tqdm(desc="training", unit="upd", disable=not self.progress, dynamic_ncols=True)
        try:
            while not self.stop_requested.is_set():
                finished = self._check_processes(done_role)
                if finished is not None:
                    code = finished
                    break
                summary = self.summary()  # once per tick, for the bar, the curve and the warnings
                self._update_bar(bar, summary)
                self._log_curve(summary)
                self._warn_if_starved(summary)
                self._warn_if_waiting_for_reward(summary)
                self._check_reward_signs(summary)
                self.stop_requested.wait(0.5)
            else:
                log.info("stop requested: shutting the cluster down")
                if self.failure:  # a foreign stop ended the run: not a success
                    code = 1
        finally:
            bar.close()
            self.shutdown()
            signal.signal(signal.SIGINT, previous)
        return code

    def _check_processes(self, done_role: str) -> int | None:
        for proc in self.processes:
            code = proc.poll()
            if code is None:
                continue
            if proc.role == done_role:
                log.info("%s/%s exited with %d", proc.role, proc.id, code)
                if code < 0 and proc.restart_argv is not None and proc.restarts < self.max_restarts:
                    # Killed by a signal (SIGKILL, the OOM killer): not its own decision, so it goes on from its
                    # newest checkpoint. An exit with an error code is a real failure and ends the run.
                    proc.restarts += 1
                    log.warning("%s/%s killed by signal %d; restarting from its newest checkpoint (%d/%d)",
                                proc.role, proc.id, -code, proc.restarts, self.max_restarts)
                    tqdm.write(f"[supervisor] {proc.role}/{proc.id} killed (signal {-code}); restarting it from its "
                               f"newest checkpoint ({proc.restarts}/{self.max_restarts})")
                    proc.start()
                    continue
                if code != 0:
                    self.failure = f"{proc.role}/{proc.id} exited with {code}: {proc.last_error() or 'no error logged'}"
                elif self.failure:  # it stopped on a foreign stop message: the run did not finish
                    return 1
                return code
            if code == 0 and self.stop_requested.is_set():
                continue  # it obeyed a stop (ours or a foreign one): not a crash, nothing to restart
            if not proc.restart or proc.restarts >= self.max_restarts:
                return self._give_up(proc, code, f"exited with {code}")
            if time.monotonic() - proc.started_at < self.restart_delay_s:
                continue
            # Counted once per exit (here, right before the restart): how long did this run of it last?
            lived = time.monotonic() - proc.started_at
            proc.quick_failures = proc.quick_failures + 1 if (code != 0 and lived < self.crash_loop_s) else 0
            if proc.quick_failures >= self.crash_loop_exits:
                return self._give_up(proc, code, f"crash-loops ({proc.quick_failures} exits within "
                                                 f"{self.crash_loop_s:.0f} s of starting)")
            proc.restarts += 1
            log.warning("%s/%s exited with %d; restart %d", proc.role, proc.id, code, proc.restarts)
            tqdm.write(f"[supervisor] {proc.role}/{proc.id} died (exit {code}); restarting "
                       f"({proc.restarts}/{self.max_restarts})")
            proc.start()
        return None

    def _give_up(self, proc: RoleProcess, code: int, why: str) -> int:
        """End the run because ``proc`` cannot go on; one line says which role and its last error."""
        reason = proc.last_error()
        log.error("%s/%s %s and will not be restarted: %s (see %s)", proc.role, proc.id, why, reason, proc.log_path)
        tqdm.write(f"[supervisor] {proc.role}/{proc.id} {why}; not restarting it. Last error: "
                   f"{reason or '(none logged)'} — see {proc.log_path}")
        self.failure = f"{proc.role}/{proc.id} {why}: {reason or 'no error logged'}"
        return code if code != 0 else 1

    def summary(self) -> dict[str, float]:
        learner = (self.view.role_stats("learner") or [{}])[0]
        replay = (self.view.role_stats("replay") or [{}])[0]
        reward = (self.view.role_stats("reward") or [{}])[0]
        actors = self.view.role_stats("actor")
        with self.view.lock:
            outcomes = list(self.view.outcomes)
        return {
            "updates": learner.get("updates", 0.0),
            "updates_per_s": learner.get("updates_per_s", 0.0),
            "learner_waiting_for_reward": learner.get("_waiting_for_reward", 0.0),
            "learner_wait": learner.get("wait_fraction", 0.0),
            # Updates between the newest published policy and the ones actors act with.
            "policy_lag": (learner.get("policy_version", 0.0) - sum(a.get("policy_version", 0.0) for a in actors)
                           / len(actors)) if actors else 0.0,
            "sample_age": learner.get("sample_age", 0.0),
            "policy_version": learner.get("policy_version", 0.0),
            "env_steps": sum(a.get("env_steps", 0.0) for a in actors),
            "env_steps_per_s": sum(a.get("env_steps_per_s", 0.0) for a in actors),
            "replay_size": replay.get("size", 0.0),
            # Of the newest 200 episodes (protocol OUTCOME_CODES: 1 success, 2 collision, 3 timeout).
            "success_rate": (outcomes.count(1) / len(outcomes)) if outcomes else 0.0,
            "collision_rate": (outcomes.count(2) / len(outcomes)) if outcomes else 0.0,
            "timeout_rate": (outcomes.count(3) / len(outcomes)) if outcomes else 0.0,
            "actors_alive": float(sum(1 for name in self.view.alive if name.startswith("actor/"))),
            "actor_policy_version": max((a.get("policy_version", 0.0) for a in actors), default=0.0),
            "rejected": sum(s.get("rejected", 0.0) for key, s in self._all_status()),
            # Cores each role used over its last status period (Node.report); the learner's share is what
            # training speed follows on a shared machine.
            "learner_cpu": learner.get("cpu_share", 0.0),
            "replay_cpu": replay.get("cpu_share", 0.0),
            "actors_cpu": sum(a.get("cpu_share", 0.0) for a in actors),
            "reward_model_cpu": sum(s.get("cpu_share", 0.0) for s in self.view.role_stats("reward")),
            "sources_cpu": sum(s.get("cpu_share", 0.0) for s in self.view.role_stats("source")),
            # The learned reward (reward-model status; NaN in a handcrafted-reward run): version, held-out
            # preference accuracy, and what it pays for arriving / colliding, in std of an ordinary step.
            "reward_version": reward.get("reward_version", float("nan")),
            "learner_reward_version": learner.get("reward_version", 0.0),
            "reward_holdout_accuracy": reward.get("holdout_accuracy", float("nan")),
            "reward_labels": reward.get("labels", float("nan")),
            "arrival_value": reward.get("arrival_value", float("nan")),
            "collision_value": reward.get("collision_value", float("nan")),
        }

    def _all_status(self) -> list[tuple[str, dict[str, float]]]:
        with self.view.lock:
            return list(self.view.status.items())

    CURVE_COLUMNS = ("wall_time_s", "env_steps", "updates", "updates_per_s", "env_steps_per_s", "replay_size",
                     "policy_lag", "learner_wait", "success_rate", "actors_alive", "collision_rate", "timeout_rate",
                     "learner_cpu", "replay_cpu", "actors_cpu", "reward_model_cpu", "sources_cpu",
                     "reward_version", "reward_holdout_accuracy", "reward_labels", "arrival_value", "collision_value",
                     "learner_reward_version", "learner_waiting_for_reward")

    @staticmethod
    def _reward_text(s: dict[str, float]) -> str:
        if s["reward_version"] != s["reward_version"]:  # NaN: no reward model in this run
            return ""
        acc = s["reward_holdout_accuracy"]
        return (f" r̂ v{int(s['reward_version'])} acc {'-' if acc != acc else f'{acc:.2f}'} "
                f"arr {s['arrival_value']:+.1f} col {s['collision_value']:+.1f}")

    def _check_reward_signs(self, s: dict[str, float] | None = None) -> None:
        """Warn once per reward version whose terminal values contradict the teacher (arrival good, collision bad)."""
        s = s or self.summary()
        version, arrival, collision = s["reward_version"], s["arrival_value"], s["collision_value"]
        if version != version or version < 1 or version == self._sign_checked_version:
            return
        if arrival != arrival or collision != collision:
            return
        self._sign_checked_version = version
        wrong = [text for text, bad in ((f"arriving {arrival:+.1f}", arrival <= 0),
                                        (f"colliding {collision:+.1f}", collision >= 0)) if bad]
        if wrong:
            text = (f"[supervisor] warning: learned reward v{int(version)} pays {' and '.join(wrong)} std of a step: "
                    "its sign disagrees with the teacher on terminal outcomes (SAC is being paid for the wrong thing)")
            log.warning(text)
            tqdm.write(text)

    def _warn_if_waiting_for_reward(self, s: dict[str, float], after_s: float = 30.0, every_s: float = 60.0) -> None:
        """Say so, every minute, while the learner has waited for the first learned reward (no labels come)."""
        now = time.monotonic()
        if not s["learner_waiting_for_reward"]:
            self._waiting_since = None
            return
        self._waiting_since = self._waiting_since or now
        if now - self._waiting_since < after_s or now - self._last_waiting_warning < every_s:
            return
        self._last_waiting_warning = now
        labels = s["reward_labels"]
        tqdm.write(f"[supervisor] warning: the learner has waited {now - self._waiting_since:.0f} s for the first "
                   f"learned reward ({'no reward model status' if labels != labels else f'{labels:.0f} labels'}); "
                   "training and the actors are paused until a preference source answers the reward model's "
                   f"queries (`navistar teacher --connect {self.listen} --run-dir RUN_DIR` or "
                   f"`navistar label --connect {self.listen} --run-id {self.keys.run}`)")

    def _warn_if_starved(self, s: dict[str, float] | None = None, after_s: float = 30.0,
                         every_s: float = 60.0) -> None:
        """Say so, every minute, while no actor is connected and nothing was collected."""
        now = time.monotonic()
        if now - self._run_started < after_s or now - self._last_starved_warning < every_s:
            return
        s = s or self.summary()
        if s["actors_alive"] == 0 and s["env_steps"] == 0 and s["replay_size"] == 0:
            self._last_starved_warning = now
            tqdm.write(f"[supervisor] warning: no actor has connected in {now - self._run_started:.0f} s, so there "
                       f"is nothing to train on; start some with `navistar actor --connect {self.listen} --run-dir "
                       "RUN_DIR --id actor-remote-1` (or set cluster.num_actors)")

    def _log_curve(self, s: dict[str, float] | None = None) -> None:
        """Append the cluster summary to ``curve_path`` (CSV) every ``curve_every_s`` seconds."""
        now = time.monotonic()
        if self.curve_path is None or now - self._last_curve < self.curve_every_s:
            return
        self._last_curve = now
        s = {**(s or self.summary()), "wall_time_s": now - self._started}
        try:
            if self._curve_columns is None:  # a resumed run keeps the columns its file started with
                if self.curve_path.exists():
                    with open(self.curve_path) as fh:
                        header = fh.readline().strip().split(",")
                    self._curve_columns = tuple(header)
                else:
                    self.curve_path.write_text(",".join(self.CURVE_COLUMNS) + "\n")
                    self._curve_columns = self.CURVE_COLUMNS
            with open(self.curve_path, "a") as fh:
                fh.write(",".join(f"{s.get(c, float('nan')):.6g}" for c in self._curve_columns) + "\n")
            self._curve_failing = False
            self._log_tensorboard(s)
        except OSError as err:  # disk full or read-only: training goes on, the curve has a gap; say it once
            if not self._curve_failing:
                log.warning("cannot write %s (%s); training continues without curve rows", self.curve_path, err)
                tqdm.write(f"[supervisor] warning: cannot write {self.curve_path} ({err.strerror or err}); "
                           "training continues, the curve will have a gap")
            self._curve_failing = True

    def _update_bar(self, bar: tqdm, s: dict[str, float]) -> None:
        bar.n = int(s["updates"])
        bar.set_postfix_str(
            f"env {int(s['env_steps'])} ({s['env_steps_per_s']:.0f}/s) upd/s {s['updates_per_s']:.1f} "
            f"replay {int(s['replay_size'])} lag {s['policy_lag']:.1f} succ {s['success_rate']:.2f} "
            f"coll {s['collision_rate']:.2f} actors {int(s['actors_alive'])} "
            f"learner cpu {s['learner_cpu']:.2f}" + self._reward_text(s), refresh=False)
        bar.refresh()

    def _log_tensorboard(self, s: dict[str, float]) -> None:
        if self.tb_dir is None:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.tb_dir))
        step = int(s["updates"])
        for column in self.CURVE_COLUMNS:
            value = s.get(column, float("nan"))
            if column != "updates" and value == value:
                self._tb.add_scalar(f"cluster/{column}", value, step)

    def shutdown(self) -> None:
        """Ask every role to stop (learner writes its final checkpoint), then terminate stragglers.

        The stop message is repeated until everyone has exited, so a role that was still
        starting up when the first one went out hears a later one.
        """
        stop = encode(Message("control", {"command": "stop"}))
        self._sent_stop = True
        deadline = time.monotonic() + self.shutdown_timeout_s
        running = [p for p in self.processes if p.process is not None]
        while running and time.monotonic() < deadline:
            self._control.put(stop)
            time.sleep(0.5)
            running = [p for p in running if p.process.poll() is None]
        for proc in running:
            log.warning("%s/%s did not stop in time; terminating", proc.role, proc.id)
            tqdm.write(f"[supervisor] {proc.role}/{proc.id} did not stop in {self.shutdown_timeout_s:.0f} s; "
                       "sending SIGTERM")
            proc.process.terminate()
        for proc in running:
            try:
                proc.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.process.kill()
                proc.process.wait()
        for sub in self._subs:
            sub.undeclare()
        self.session.close()
        if self._tb is not None:
            with contextlib.suppress(Exception):  # a full or read-only disk must not turn a clean stop into a crash
                self._tb.close()


def role_argv(role: str, *args: str) -> list[str]:
    """The command line that starts ``navistar <role> ...`` with this interpreter."""
    return [sys.executable, "-m", "navistar.cli", role, *args]
