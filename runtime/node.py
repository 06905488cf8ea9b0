"""What every distributed role shares: a Zenoh session, a liveliness token, status reports, stop control."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from protocol import Keys, Message, ProtocolError, RejectionCounter, encode
from runtime.allocator import tune_allocator
from runtime.config import ConfigError
from runtime.session import ZenohConfig, open_session

log = logging.getLogger("runtime.node")


class RoleIdTakenError(ConfigError):
    """Another live process of this run already holds this role id (a bad ``--id``: exit 2, one line)."""


class Node:
    """One role instance on the network (``role``/``node_id``) within run ``keys.run``.

    Declares ``alive/<role>/<id>`` for as long as it lives, publishes ``status``
    messages when asked, and sets :attr:`stop` when a ``control`` stop arrives.
    """

    def __init__(self, role: str, node_id: str, keys: Keys, zenoh_config: ZenohConfig) -> None:
        self.role, self.id, self.keys = role, node_id, keys
        tune_allocator()  # every message in or out is a fresh buffer: keep their memory mapped (runtime/allocator.py)
        self.session = open_session(zenoh_config, say=lambda text: log.warning("%s/%s: %s", role, node_id, text))
        try:
            self._refuse_a_taken_id()
        except BaseException:
            self.session.close()
            raise
        self.stop = threading.Event()
        self.rejections = RejectionCounter(f"{role}/{node_id}")
        # Listening for stop before announcing itself: whoever sees the token can stop this node.
        self._subscribers = [self.session.declare_subscriber(keys.control, self._on_control)]
        self._token = self.session.liveliness().declare_token(keys.alive(role, node_id))
        self._status_pub = self.session.declare_publisher(keys.status(role, node_id))
        self._queryables: list = []
        self._last_status = 0.0
        self._cpu_mark = (time.monotonic(), time.process_time())
        self._closed = threading.Event()
        if zenoh_config.mode == "client":  # a client without its router only waits: say so, as at start
            threading.Thread(target=self._watch_router, args=(", ".join(zenoh_config.connect),),
                             name="router-watch", daemon=True).start()
        self._previous_handlers: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            # SIGTERM (the supervisor's second resort) and Ctrl-C also mean "stop cleanly"; close() gives the
            # signals back (a node made inside a longer-lived process, a test or a serial run, must not keep them).
            self._previous_handlers = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGTERM,
                                                                                            signal.SIGINT)}

    def _watch_router(self, where: str, check_s: float = 0.5, every_s: float = 10.0) -> None:
        """Log when the router is lost, every ``every_s`` while it stays away, and when it is back (Zenoh
        reconnects on its own, silently)."""
        lost_at: float | None = None
        said = 0.0
        while not self._closed.wait(check_s):
            try:
                connected = any(True for _ in self.session.info.routers_zid())
            except Exception:  # the session is closing
                return
            now = time.monotonic()
            if connected and lost_at is not None:
                log.warning("%s/%s: rejoined the Zenoh router at %s after %.0f s", self.role, self.id, where,
                            now - lost_at)
                lost_at = None
            elif not connected and lost_at is None:
                lost_at = said = now
                log.warning("%s/%s: lost the Zenoh router at %s; waiting for it to come back",
                            self.role, self.id, where)
            elif not connected and now - said >= every_s:
                said = now
                log.warning("%s/%s: still waiting for the Zenoh router at %s (gone for %.0f s)", self.role, self.id,
                            where, now - lost_at)

    def _refuse_a_taken_id(self, grace_s: float = 3.0) -> None:
        """RoleIdTakenError if another live process holds ``alive/<role>/<id>`` in this run.

        A predecessor that just died (a restart after SIGKILL) loses its token as soon as the router sees its
        link close, so a holder is only believed after ``grace_s`` of seeing it.
        """
        key = self.keys.alive(self.role, self.id)
        deadline = time.monotonic() + grace_s
        while True:
            held = list(self.session.liveliness().get(key, timeout=1.0))
            if not held or time.monotonic() >= deadline:
                break
            time.sleep(0.25)
        if held:
            raise RoleIdTakenError(f"{self.role} id {self.id!r} is already held by a running process in run "
                                   f"{self.keys.run!r}; give every {self.role} its own --id")

    def _on_control(self, sample: zenoh.Sample) -> None:
        message = self.rejections.decode(sample.payload.to_bytes(), "control")
        if message is not None and message.meta["command"] == "stop":
            log.info("%s/%s: stop requested", self.role, self.id)
            self.stop.set()

    def sender_matches_key(self, sample: zenoh.Sample, name: str) -> bool:
        """True if the message's own id (actor id, model) is the last part of the key it came on; else the
        message is rejected (reason ``key``): with the ACL, a key is what a sender is allowed to write."""
        last = str(sample.key_expr).rpartition("/")[2]
        if last == name:
            return True
        self.rejections.reject("key", f"a message naming {name!r} arrived on {sample.key_expr} (key says {last!r})")
        return False

    def status_from(self, sample: zenoh.Sample) -> Message | None:
        """A received ``status`` message, or None (counted) if it is malformed or its role/id disagree with
        the ``status/<role>/<id>`` key it came on (the key is what the ACL let its sender write)."""
        message = self.rejections.decode(sample.payload.to_bytes(), "status")
        if message is None:
            return None
        role, node_id = str(sample.key_expr).split("/")[-2:]
        if (message.meta["role"], message.meta["id"]) != (role, node_id):
            self.rejections.reject("key", f"a status of {message.meta['role']}/{message.meta['id']} arrived on "
                                          f"{sample.key_expr}")
            return None
        return message

    def subscribe(self, key: str, callback: Callable[[zenoh.Sample], None]) -> None:
        self._subscribers.append(self.session.declare_subscriber(key, callback))

    def serve(self, key: str, answer: Callable[[bytes], Message],
              keyed: Callable[[bytes, str], Message] | None = None) -> None:
        """Answer every Zenoh get on ``key`` with ``answer(payload)``, encoded; until :meth:`stop_serving`.
        ``keyed`` instead gets the get's key expression too (a key that names its sender, as the ACL checked)."""

        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = keyed(payload, str(query.key_expr)) if keyed is not None else answer(payload)
                query.reply(query.key_expr, encode(reply))
            except (ProtocolError, zenoh.ZError) as err:  # an invalid answer is our bug: log it, keep serving
                log.error("%s/%s could not reply on %s: %s", self.role, self.id, key, err)
                self._reply_error(query, f"internal error: {err}")
            except Exception as err:  # a bug in answer(): the client hears it now instead of timing out
                log.exception("%s/%s failed to answer on %s", self.role, self.id, key)
                self._reply_error(query, f"internal error: {type(err).__name__}: {err}")
            finally:
                query.drop()  # finalise now: the client's reply stream ends here, not at its timeout

        self._queryables.append(self.session.declare_queryable(key, on_query))

    def _reply_error(self, query: zenoh.Query, reason: str) -> None:
        try:
            query.reply_err(reason[:512].encode())
        except zenoh.ZError as err:
            log.error("%s/%s could not send an error reply: %s", self.role, self.id, err)

    def bad_request(self, refusal: str) -> Message:
        """The ``refusal`` message (``sample_refused``, ``no_query``) for the request that just failed to decode."""
        return Message(refusal, {"reason": f"bad request: {self.rejections.last_error}"[:512], "retry_after": 1.0})

    def stop_serving(self) -> None:
        for queryable in self._queryables:
            queryable.undeclare()
        self._queryables.clear()

    def publisher(self, key: str):
        """A reliable publisher: BLOCK congestion control so experience and weights are never dropped."""
        return self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)

    def report(self, state: str, stats: dict[str, float], every_s: float = 1.0, force: bool = False) -> None:
        """Publish a ``status`` message at most every ``every_s`` seconds."""
        now = time.monotonic()
        if not force and now - self._last_status < every_s:
            return
        self._last_status = now
        stats = {**stats, "rejected": float(self.rejections.rejected), "cpu_share": self._cpu_share(now)}
        clean = {k[:64]: float(v) for k, v in stats.items() if v == v and abs(v) != float("inf")}
        self._status_pub.put(encode(Message("status", {"role": self.role, "id": self.id, "state": state,
                                                       "stats": clean})))

    def _cpu_share(self, now: float) -> float:
        """Cores this process used since the previous report (CPU seconds of all its threads per wall second)."""
        cpu = time.process_time()
        wall_before, cpu_before = self._cpu_mark
        self._cpu_mark = (now, cpu)
        return (cpu - cpu_before) / max(now - wall_before, 1e-6)

    def _on_signal(self, signum: int, frame: object) -> None:
        self.stop.set()

    def close(self) -> None:
        self._closed.set()
        if threading.current_thread() is threading.main_thread():
            for sig, handler in self._previous_handlers.items():
                if signal.getsignal(sig) == self._on_signal:  # still ours: nobody took it since
                    signal.signal(sig, handler)
            self._previous_handlers = {}
        self.stop_serving()
        for sub in self._subscribers:
            sub.undeclare()
        self._token.undeclare()
        self.session.close()
