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
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import zenoh
from tqdm import tqdm

from deploy.monitor import RunMonitor
from protocol import Keys, Message, RejectionCounter, encode
from runtime.files import atomic_write_text
from runtime.refusals import RouterRefusals, describe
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

    def start(self, spare: subprocess.Popen | None = None) -> None:
        """Start the role: in a new process, or by handing its command line to a warm ``spare`` (SparePool)."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        argv = self.restart_argv if (self.restarts and self.restart_argv) else self.argv
        env = {"NAVISTAR_RESTARTS": str(self.restarts)}
        if spare is not None:
            order = json.dumps({"argv": argv, "env": env, "log": str(self.log_path)}) + "\n"
            try:
                assert spare.stdin is not None
                spare.stdin.write(order.encode())
                spare.stdin.close()
                self.process, self.started_at = spare, time.monotonic()
                return
            except (OSError, ValueError):  # it died meanwhile: start the role the usual way
                log.warning("a warm spare was gone; starting %s/%s afresh", self.role, self.id)
        log_file = open(self.log_path, "ab")  # noqa: SIM115 - handed to the child, closed below
        try:
            self.process = subprocess.Popen(argv, stdout=log_file, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True,
                                            preexec_fn=_die_with_parent, env={**os.environ, **env})
        finally:
            log_file.close()
        self.started_at = time.monotonic()

    def poll(self) -> int | None:
        return None if self.process is None else self.process.poll()


class SparePool:
    """Warm spares: processes that have imported torch, TorchRL and the roles' code (``navistar spare``) and
    wait to become a restarted role. Those imports are most of a role's start-up (4-8 s on a busy 2-core
    machine); a spare serves in about a second. A new spare starts ``idle_after_s`` after the last start or
    hand-over, so its imports do not compete with the roles that are starting."""

    def __init__(self, argv: list[str], size: int, log_path: Path, idle_after_s: float = 20.0) -> None:
        self.argv, self.size, self.log_path, self.idle_after_s = argv, size, log_path, idle_after_s
        self.ready: list[subprocess.Popen] = []
        self._quiet_since = time.monotonic()

    def tick(self) -> None:
        self.ready = [p for p in self.ready if p.poll() is None]
        if len(self.ready) >= self.size or time.monotonic() - self._quiet_since < self.idle_after_s:
            return
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log_file:
            self.ready.append(subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=log_file,
                                               stderr=subprocess.STDOUT, start_new_session=True,
                                               preexec_fn=_die_with_parent))
        self._quiet_since = time.monotonic()

    def take(self) -> subprocess.Popen | None:
        """A live spare for a role to become (None: none ready, start the role afresh)."""
        self._quiet_since = time.monotonic()
        while self.ready:
            spare = self.ready.pop(0)
            if spare.poll() is None:
                return spare
        return None

    def close(self) -> None:
        """Spares not needed any more exit on EOF; any still there after a few seconds are killed."""
        for spare in self.ready:
            with contextlib.suppress(OSError, ValueError):
                assert spare.stdin is not None
                spare.stdin.close()
        for spare in self.ready:
            try:
                spare.wait(timeout=5)
            except subprocess.TimeoutExpired:
                spare.kill()
                spare.wait()
        self.ready = []


class Supervisor:
    """Runs the role processes of one training run until the learner finishes or a stop is requested."""

    def __init__(self, keys: Keys, listen: str, processes: list[RoleProcess], restart_delay_s: float = 1.0,
                 max_restarts: int = 20, shutdown_timeout_s: float = 30.0, progress: bool = True,
                 crash_loop_exits: int = 3, crash_loop_s: float = 10.0,
                 curve_path: Path | None = None, curve_every_s: float = 10.0, tb_dir: Path | None = None,
                 router_config: ZenohConfig | None = None, spares: SparePool | None = None,
                 pids_path: Path | None = None, refusals: RouterRefusals | None = None,
                 resumed: bool = False) -> None:
        """``spares``: warm processes restarts are handed to; ``pids_path``: a JSON file ``{"role/id": pid}``
        rewritten at every (re)start (the process of each role, whichever way it started); ``refusals``: the
        process's count of what the router refused (installed before this opens the router), reported;
        ``resumed``: the run continues an earlier one (its curve and totals go on from where it stopped)."""
        self.keys = keys
        self.spares, self.pids_path = spares, pids_path
        self.listen = listen
        # A role that exits non-zero this many times in a row, each within crash_loop_s of its start, is broken
        # (bad config, disk full), not unlucky: restarting it again only hides why.
        self.crash_loop_exits, self.crash_loop_s = crash_loop_exits, crash_loop_s
        self.failure = ""  # one line: which role ended the run, and its last error
        self.processes = processes
        self.restart_delay_s = restart_delay_s
        self.max_restarts = max_restarts
        self.shutdown_timeout_s = shutdown_timeout_s
        # The run's status, bar, curve (and its TensorBoard copy, cluster/<column>) and learned-reward warnings.
        self.monitor = RunMonitor(curve_path, curve_every_s, tb_dir, progress, waiting_hint=(
            f" (`navistar teacher --connect {listen} --run-dir RUN_DIR` or `navistar label --connect {listen} "
            f"--run-id {keys.run}`)"), resumed=resumed)
        self._run_started = time.monotonic()
        self._last_starved_warning = float("-inf")
        self.rejections = RejectionCounter("supervisor")
        self.stop_requested = threading.Event()
        self.interrupted = False  # stopped by a signal (Ctrl-C / SIGTERM) rather than by the learner finishing
        # The router of the run; a secured run's config carries the user dictionary and the ACL.
        self.refusals = refusals
        self._refusals_at_start = refusals.snapshot() if refusals is not None else None
        self._refusals_reported: tuple = (Counter(), Counter())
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
            self.monitor.record_status(message.meta["role"], message.meta["id"], message.meta["state"],
                                       message.meta.get("stats", {}))

    def _on_episodes(self, sample: zenoh.Sample) -> None:
        message = self.rejections.decode(sample.payload.to_bytes(), "episodes")
        if message is not None:
            self.monitor.record_outcomes(message.arrays["outcome"].tolist())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).removeprefix(f"{self.keys.prefix}/alive/")
        self.monitor.set_alive(name, sample.kind == zenoh.SampleKind.PUT)

    # ---------------------------------------------------------------- running
    def run(self, done_role: str = "learner") -> int:
        """Start everything, supervise until ``done_role`` exits (0 = success) or a stop; returns its exit code."""
        def interrupt(*_) -> None:
            self.interrupted = True
            self.stop_requested.set()

        # Restored on the way out: a handler left behind would swallow the SIGTERM of whatever this
        # process does next (navistar benchmark evaluates after training and ignored kill).
        previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
        self._run_started = time.monotonic()
        for proc in self.processes:
            proc.start()
            log.info("started %s/%s (pid %d)", proc.role, proc.id, proc.process.pid)
        self._write_pids()
        code = 0
        try:
            while not self.stop_requested.is_set():
                if self.spares is not None:
                    self.spares.tick()
                finished = self._check_processes(done_role)
                if finished is not None:
                    code = finished
                    break
                self._warn_if_starved(self.monitor.tick())  # bar, curve, learned-reward warnings
                self._report_refusals()
                self.stop_requested.wait(0.5)
            else:
                log.info("stop requested: shutting the cluster down")
                if self.failure:  # a foreign stop ended the run: not a success
                    code = 1
        finally:
            self.shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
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
                    self._restart(proc)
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
            self._restart(proc)
        return None

    def _restart(self, proc: RoleProcess) -> None:
        spare = self.spares.take() if self.spares is not None else None
        proc.start(spare)
        log.info("restarted %s/%s (pid %d%s)", proc.role, proc.id, proc.process.pid,
                 ", a warm spare" if spare is not None else "")
        self._write_pids()

    def _write_pids(self) -> None:
        if self.pids_path is None:
            return
        pids = {f"{p.role}/{p.id}": p.process.pid for p in self.processes if p.process is not None}
        with contextlib.suppress(OSError):  # a full disk must not stop the supervision
            atomic_write_text(self.pids_path, json.dumps(pids))

    def _give_up(self, proc: RoleProcess, code: int, why: str) -> int:
        """End the run because ``proc`` cannot go on; one line says which role and its last error."""
        reason = proc.last_error()
        log.error("%s/%s %s and will not be restarted: %s (see %s)", proc.role, proc.id, why, reason, proc.log_path)
        tqdm.write(f"[supervisor] {proc.role}/{proc.id} {why}; not restarting it. Last error: "
                   f"{reason or '(none logged)'} — see {proc.log_path}")
        self.failure = f"{proc.role}/{proc.id} {why}: {reason or 'no error logged'}"
        return code if code != 0 else 1

    def refused(self) -> tuple[Counter, Counter]:
        """What the router refused during this run: messages by kind and key, connection attempts by reason."""
        if self.refusals is None or self._refusals_at_start is None:
            return Counter(), Counter()
        return self.refusals.since(self._refusals_at_start)

    def _report_refusals(self, final: bool = False) -> None:
        """Warn about what the router refused since the last warning (a forged message, a wrong password)."""
        if self.refusals is None:
            return
        now = self.refused()
        new = (now[0] - self._refusals_reported[0], now[1] - self._refusals_reported[1])
        if not (new[0] or new[1]) and not final:
            return
        self._refusals_reported = now
        if final:
            time.sleep(0.3)  # the log reader's last lines (the router has just closed)
            now = self.refused()
            line = describe(*now)
            if line:
                log.warning("the router refused, over the run: %s", line)
                tqdm.write(f"[supervisor] the router refused, over the run: {line}")
            return
        line = describe(*new)
        log.warning("the router refused: %s", line)
        tqdm.write(f"[supervisor] warning: the router refused {line} (a peer without this run's credentials, or "
                   "sending what its role may not; see protocol/access.py)")

    def _warn_if_starved(self, s: dict[str, float] | None = None, after_s: float = 30.0,
                         every_s: float = 60.0) -> None:
        """Say so, every minute, while no actor is connected and nothing was collected."""
        now = time.monotonic()
        if now - self._run_started < after_s or now - self._last_starved_warning < every_s:
            return
        s = s or self.monitor.summary()
        if s["actors_alive"] == 0 and s["env_steps"] == 0 and s["replay_size"] == 0:
            self._last_starved_warning = now
            tqdm.write(f"[supervisor] warning: no actor has connected in {now - self._run_started:.0f} s, so there "
                       f"is nothing to train on; start some with `navistar actor --connect {self.listen} --run-dir "
                       "RUN_DIR --id actor-remote-1` (or set cluster.num_actors)")

    def shutdown(self) -> None:
        """Ask every role to stop (learner writes its final checkpoint), then terminate stragglers.

        The stop message is repeated until everyone has exited, so a role that was still
        starting up when the first one went out hears a later one.
        """
        if self.spares is not None:
            self.spares.close()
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
        self.monitor.close()
        self._report_refusals(final=True)


def role_argv(role: str, *args: str) -> list[str]:
    """The command line that starts ``navistar <role> ...`` with this interpreter."""
    return [sys.executable, "-m", "navistar.cli", role, *args]
