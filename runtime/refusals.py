"""Counting what the run's router refused: messages its access control denied, peers its authentication
turned away.

Zenoh 1.10 has no API for either; it only logs them (``zenoh::net::routing::interceptor`` at trace level:
"... is unauthorized to Put (ingress) on KEY", then "Msg intercepted!";
``zenoh_transport::unicast::establishment::accept`` at debug: "Invalid user", "Invalid password",
"Expected extension" for a peer without credentials). So a
process that hosts a router may install :class:`RouterRefusals` before opening it: Zenoh's log is switched on
for those two modules only; Zenoh writes it to standard output (file descriptor 1), which is redirected
through a pipe; a thread counts the refusal lines, drops Zenoh's other lines of those modules (one per routed
message) and passes everything else the process writes there through unchanged and at once. At exit the
descriptor is restored and the pipe drained, so nothing the process printed last is lost.

Costs: Zenoh formats one log line per message the router routes (a few microseconds each) and the thread
reads them; so the count is on by default only where the router listens beyond loopback
(``cluster.count_refusals``). Zenoh's log can be set up once per process, so this is a process-wide singleton;
a ``RUST_LOG`` set by the user takes precedence over its filter (then nothing may be counted).
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import os
import re
import sys
import threading
import time
from collections import Counter

# The log directive this needs: everything else at error, the two modules that report refusals.
LOG_FILTER = "error,zenoh::net::routing::interceptor=trace,zenoh_transport::unicast::establishment::accept=debug"
_ZENOH_MODULES = (b"zenoh::net::routing::interceptor", b"zenoh_transport::unicast::establishment")
_ANSI = re.compile(rb"\x1b\[[0-9;]*m")
_DENIED = re.compile(rb"is unauthorized to (\w+) \((ingress|egress)\) on (\S+)")
_USER = re.compile(rb"Username\(([^)]*)\)")
_THREAD = re.compile(rb"ThreadId\((\d+)\)")
_DROPPED = b"Msg intercepted!"
_AUTH = {b"Invalid password": "invalid password", b"Invalid user": "unknown user",
         b"Expected extension": "no credentials"}
_F_SETPIPE_SZ = 1031  # Linux: a larger pipe, so a briefly busy reading thread does not hold Zenoh's log writes
# Where a Zenoh log line starts (colours on: an escape; off: its timestamp), or a read cut inside that start.
_LINE_START = re.compile(rb"\d{4}-\d\d-\d\dT|[\d-]{1,10}$")


def _may_start_zenoh_line(piece: bytes) -> bool:
    """Whether an unterminated piece may be (the beginning of) a Zenoh log line, so it waits for the rest
    instead of passing through as the process's own output (which it then only delays)."""
    return piece.startswith(b"\x1b") or bool(_LINE_START.match(piece))


class RouterRefusals:
    """Counts the router's refusals from Zenoh's log (module docstring). Use :meth:`install`."""

    _installed: RouterRefusals | None = None
    _lock = threading.Lock()

    def __init__(self) -> None:
        self.messages: Counter[str] = Counter()  # "put ingress on KEY by USER" -> messages access control dropped
        self.connections: Counter[str] = Counter()  # reason -> connection attempts authentication refused
        self._counts_lock = threading.Lock()
        # Zenoh also logs "unauthorized" when it evaluates a declaration for every message kind (once per
        # declared key, nothing dropped): a denial counts only when "Msg intercepted!" follows on its thread.
        self._pending: dict[bytes, str] = {}

    @classmethod
    def install(cls) -> RouterRefusals:
        """The process's counter, set up on first use (before the router's session opens)."""
        with cls._lock:
            if cls._installed is None:
                import zenoh

                counter = cls()
                counter._redirect_stdout()
                zenoh.init_log_from_env_or(LOG_FILTER)
                atexit.register(counter.restore_stdout)
                cls._installed = counter
            return cls._installed

    def snapshot(self) -> tuple[Counter[str], Counter[str]]:
        with self._counts_lock:
            return Counter(self.messages), Counter(self.connections)

    def since(self, snapshot: tuple[Counter[str], Counter[str]]) -> tuple[Counter[str], Counter[str]]:
        """What was refused after ``snapshot`` (messages by kind and key, connections by reason)."""
        now = self.snapshot()
        return now[0] - snapshot[0], now[1] - snapshot[1]

    # ------------------------------------------------------------ the log reader
    def _redirect_stdout(self) -> None:
        sys.stdout.flush()
        os.fstat(1)  # a closed stdout would make the pipe's own ends fd 1: refuse (OSError) instead
        read_fd, write_fd = os.pipe()
        with contextlib.suppress(OSError):  # not Linux, or above the system's limit: the default pipe size
            fcntl.fcntl(write_fd, _F_SETPIPE_SZ, 1 << 20)
        self._stdout = os.dup(1)
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._pump_thread = threading.Thread(target=self._pump, args=(read_fd,), name="router-refusals", daemon=True)
        self._pump_thread.start()

    def restore_stdout(self) -> None:
        """Give file descriptor 1 back and pass on what is still in the pipe (at exit)."""
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        with contextlib.suppress(OSError):
            os.dup2(self._stdout, 1)  # the pipe's last writer gone: the thread reads to its end, then stops
        self._pump_thread.join(timeout=2.0)

    def _pump(self, read_fd: int) -> None:
        try:
            self._pump_lines(read_fd)
        finally:  # whatever stopped the reading, nothing may be left writing into a pipe no one drains
            with contextlib.suppress(OSError):
                os.dup2(self._stdout, 1)

    def _pump_lines(self, read_fd: int) -> None:
        carry = b""
        while True:
            chunk = os.read(read_fd, 1 << 16)
            if not chunk:  # the end: an unfinished last piece of the process's own is still its output
                if carry and not any(module in carry for module in _ZENOH_MODULES):
                    self._write(carry)
                return
            data, carry = carry + chunk, b""
            out = []
            pieces = data.splitlines(keepends=True)
            if pieces and not pieces[-1].endswith((b"\n", b"\r")) and _may_start_zenoh_line(pieces[-1]):
                carry = pieces.pop()  # the rest of that line comes with the next read
            for piece in pieces:
                if any(module in piece for module in _ZENOH_MODULES) and piece.endswith(b"\n"):
                    self._count(_ANSI.sub(b"", piece))
                else:
                    out.append(piece)  # the process's own output (progress bars too): through, at once
            self._write(b"".join(out))

    def _write(self, data: bytes) -> None:
        while data:
            try:
                data = data[os.write(self._stdout, data):]
            except BlockingIOError:
                time.sleep(0.01)
            except OSError:  # stdout gone (a closed pipe): what the process prints is lost, the run goes on
                return

    def _count(self, line: bytes) -> None:
        denied = _DENIED.search(line)
        thread = _THREAD.search(line)
        thread_id = thread.group(1) if thread else b""
        with self._counts_lock:
            if denied is not None:
                message, direction, key = (part.decode(errors="replace") for part in denied.groups())
                user = _USER.search(line)
                by = f" by {user.group(1).decode(errors='replace')}" if user else ""
                self._pending[thread_id] = f"{message.lower()} {direction} on {key}{by}"
                return
            what = self._pending.pop(thread_id, None)
            if what is not None and _DROPPED in line:
                self.messages[what] += 1
                return
            for marker, reason in _AUTH.items():
                if marker in line:
                    self.connections[reason] += 1
                    return


def describe(messages: Counter[str], connections: Counter[str], most: int = 4) -> str:
    """One line: what was refused (empty when nothing was)."""
    parts = []
    if messages:
        top = ", ".join(f"{what} x{n}" for what, n in messages.most_common(most))
        more = f" and {len(messages) - most} more kinds" if len(messages) > most else ""
        parts.append(f"{sum(messages.values())} messages denied by access control ({top}{more})")
    if connections:
        parts.append(f"{sum(connections.values())} connection attempts refused ("
                     + ", ".join(f"{why} x{n}" for why, n in connections.most_common()) + ")")
    return "; ".join(parts)
