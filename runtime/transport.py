"""Transports behind the :mod:`runtime.interfaces` interfaces: in-process and Zenoh."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable

import zenoh

from protocol import Message, encode
from protocol.schemas import MAX_ACKED
from runtime.node import Node

log = logging.getLogger("runtime.transport")


# ------------------------------------------------------------------ in-process
class InProcessHub:
    """Serial placement: one object plays replay service, weights channel and episode feed.

    ``store`` is anything with ``insert(message)``, ``sample(batch_size) -> Message`` and ``ahead()``
    (a :class:`replay.store.ReplayStore`); ``on_transitions`` adds another consumer of the actors'
    stream (the reward model, as it subscribes ``transitions/*`` in a cluster).
    """

    def __init__(self, store) -> None:
        self.store = store
        self.episodes: list[Message] = []
        self._weights: dict[str, Message] = {}
        self._transition_consumers: list[Callable[[Message], None]] = []

    def on_transitions(self, consumer: Callable[[Message], None]) -> None:
        self._transition_consumers.append(consumer)

    # ExperienceSink
    def add(self, message: Message) -> None:
        if message.type == "transitions":
            self.store.insert(message)
            for consumer in self._transition_consumers:
                consumer(message)
        elif message.type == "episodes":
            self.episodes.append(message)

    # BatchSource
    def sample(self, batch_size: int, timeout: float = 0.0) -> Message | None:
        reply = self.store.sample(batch_size)
        return reply if reply.type == "sample" else None

    # RolloutSource
    def recent(self, after: int, min_version: int, max_count: int, timeout: float = 0.0) -> Message | None:
        reply = self.store.recent(after, min_version, max_count)
        return reply if reply.type == "sample" else None

    # WeightsSink
    def publish(self, message: Message) -> None:
        self._weights[message.meta["model"]] = message

    def weights_source(self, model: str = "policy") -> InProcessWeightsSource:
        return InProcessWeightsSource(self, model)

    def ahead(self) -> float:
        return self.store.ahead()

    def receiving(self) -> bool:
        return True  # the store is in this process

    def drain_episodes(self) -> list[Message]:
        out, self.episodes = self.episodes, []
        return out


class InProcessWeightsSource:
    def __init__(self, hub: InProcessHub, model: str) -> None:
        self.hub, self.model, self._seen = hub, model, -1

    def latest(self) -> Message | None:
        message = self.hub._weights.get(self.model)
        if message is None or message.meta["version"] <= self._seen:
            return None
        self._seen = message.meta["version"]
        return message


# ------------------------------------------------------------------------ zenoh
class SentLedger:
    """An actor's ``transitions`` messages the replay has not acknowledged yet (seq, transitions, sent at).

    The replay's status acknowledges, per actor, the seq of its newest stored message
    (``acked/<actor_id>``); everything up to it is stored. A message never acknowledged
    within ``lost_after_s`` counts as lost (a replay restart, a dropped message): it must
    not hold its actor back for ever.
    """

    def __init__(self, lost_after_s: float = 5.0, hold_s: float = 30.0,
                 republish: Callable[[bytes], None] | None = None) -> None:
        self.lost_after_s = lost_after_s
        self._open: deque[tuple[int, int, float]] = deque()
        self._lock = threading.Lock()
        self.messages = 0  # every message recorded
        # Every message's bytes until the replay acknowledges it (from its snapshot: what a kill cannot take back)
        # or hold_s passes: a restarted replay gets again what it lost (republish), so a replay kill loses nothing.
        self.hold_s, self.republish = hold_s, republish
        self._held: deque[tuple[int, bytes, float]] = deque()
        self.resent = 0  # messages sent again to a restarted replay

    def record(self, seq: int, transitions: int, payload: bytes | None = None) -> None:
        with self._lock:
            now = time.monotonic()
            self._open.append((seq, transitions, now))
            self.messages += 1
            if payload is not None and self.republish is not None:
                self._held.append((seq, payload, now))

    def release(self, acked: int | None) -> None:
        """Forget the held messages up to ``acked`` (stored for good) and those held past ``hold_s``."""
        oldest = time.monotonic() - self.hold_s
        with self._lock:
            while self._held and ((acked is not None and self._held[0][0] <= acked) or self._held[0][2] < oldest):
                self._held.popleft()

    def resend_after(self, acked: int | None) -> int:
        """Send again every held message after ``acked`` (None: all), in order; returns how many."""
        with self._lock:
            again = [payload for seq, payload, _ in self._held if acked is None or seq > acked]
        for payload in again:
            assert self.republish is not None
            self.republish(payload)
        self.resent += len(again)
        return len(again)

    def sent_since(self, since: float) -> int:
        """Transitions of the messages still open that were sent after monotonic time ``since``."""
        with self._lock:
            return sum(n for _, n, at in self._open if at > since)

    def unacknowledged(self, acked: int | None) -> int:
        """Transitions sent after message ``acked`` (None: the replay has acknowledged none of this actor's)."""
        # seqs restart at 0 with the actor; a replay still naming an earlier life's seq acknowledges all we
        # sent until our own messages reach it (one status period), a bounded overshoot.
        oldest = time.monotonic() - self.lost_after_s
        with self._lock:
            while self._open and ((acked is not None and self._open[0][0] <= acked) or self._open[0][2] < oldest):
                self._open.popleft()
            return sum(n for _, n, _ in self._open)


class ZenohExperienceSink:
    """Publishes an actor's ``transitions`` and ``episodes`` messages (BLOCK: never dropped); ``sent`` keeps the
    transitions the replay has not acknowledged yet, for :class:`ZenohReplayPace`."""

    def __init__(self, node: Node, actor_id: str) -> None:
        self._transitions = node.publisher(node.keys.transitions(actor_id))
        self._episodes = node.publisher(node.keys.episodes(actor_id))
        self.sent = SentLedger(republish=self._transitions.put)

    def add(self, message: Message) -> None:
        if message.type == "transitions":
            payload = encode(message)
            self._transitions.put(payload)
            self.sent.record(int(message.meta["seq"]), len(message.arrays["reward"]), payload)
        else:
            self._episodes.put(encode(message))


class ZenohWeightsSink:
    def __init__(self, node: Node, model: str = "policy") -> None:
        self._pub = node.publisher(node.keys.weights(model))

    def publish(self, message: Message) -> None:
        self._pub.put(encode(message))


class ZenohWeightsSource:
    """Keeps only the newest valid ``weights`` message of ``model``; older versions are ignored."""

    def __init__(self, node: Node, model: str = "policy") -> None:
        self._node, self._model = node, model
        self._latest: Message | None = None
        self._seen = -1
        self._lock = threading.Lock()
        node.subscribe(node.keys.weights(model), self._on_weights)

    def _on_weights(self, sample: zenoh.Sample) -> None:
        message = self._node.rejections.decode(sample.payload.to_bytes(), "weights")
        if message is None or not self._node.sender_matches_key(sample, message.meta["model"]):
            return
        with self._lock:
            if message.meta["version"] > self._seen and (
                self._latest is None or message.meta["version"] > self._latest.meta["version"]
            ):
                self._latest = message

    def latest(self) -> Message | None:
        with self._lock:
            message, self._latest = self._latest, None
            if message is not None:
                self._seen = message.meta["version"]
            return message


class ZenohReplayPace:
    """Follows the replay service's ``ahead`` figure (from its status) so actors can pause.

    Until the first status of the replay service (and of every other role in
    ``consumers``, e.g. the reward model, which builds its segments from the same
    stream) arrives, that role may not even be listening, so :meth:`ahead` is
    infinite: actors wait instead of streaming into the void. The same once the
    replay's status is older than ``stale_after_s`` (it reports every 0.05 s): a
    killed replay's last figure must not let actors stream while it restarts
    (measured with bench/chaos.py: 10,400 of 20,712 env steps lost that way).

    With ``sent`` (the actor's :class:`SentLedger`) the figure also counts what this
    actor sent that the replay has not stored yet, against its share of the room left
    (``-ahead`` / the actors heard in the last ``peers_window_s``): a replay that falls
    behind its inbox, e.g. starved of CPU while a cluster starts, no longer lets every
    actor stream on a figure that does not yet include what is queued for it (a learned
    run's start stored 9,544 transitions where 2,000 were due). Each actor overshoots
    by at most the message it is filling.
    """

    def __init__(self, node: Node, consumers: tuple[str, ...] = (), stale_after_s: float = 2.0,
                 sent: SentLedger | None = None, peers_window_s: float = 10.0, denied_after_s: float = 60.0) -> None:
        self._node = node
        self._ahead = float("inf")
        self._acked: int | None = None
        self._heard = float("-inf")  # monotonic time of the replay's last status
        self.stale_after_s = stale_after_s
        self._sent = sent
        self._acked_key = f"acked/{node.id}"
        self._waiting_for = set(consumers)
        self._peers: dict[str, float] = {}  # other actors: monotonic time of their last status (not stopped)
        self.peers_window_s = peers_window_s
        self.sent_while_silent = 0
        self._silence_counted = False
        # Denied: the replay is up, this actor keeps sending, and for denied_after_s none of it is acknowledged
        # (the router's access control drops what a member sends on another member's keys, silently).
        self.denied_after_s = denied_after_s
        self._ack_moved_at = time.monotonic()  # the replay last acknowledged something new of ours, or came back
        self._messages_at_ack = 0
        self._acked_listed = 0  # acked/ entries in the replay's status (it lists at most MAX_ACKED actors)
        # The replay's generation (one per start): a new one reloaded only what its snapshot held, so what this
        # actor sent after the acknowledgement it restored is sent again (from the actor's thread, in ahead()).
        self._generation: float | None = None
        self._resend_after: tuple[int | None] | None = None
        node.subscribe(node.keys.status("replay", "*"), self._on_status)
        for role in consumers:
            node.subscribe(node.keys.status(role, "*"), self._on_consumer_status)
        if sent is not None:
            node.subscribe(node.keys.status("actor", "*"), self._on_actor_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        message = self._node.status_from(sample)
        if message is not None:
            stats = message.meta.get("stats", {})
            acked = stats.get(self._acked_key)
            acked = None if acked is None else int(acked)
            now = time.monotonic()
            if acked != self._acked or now - self._heard > self.stale_after_s:  # news for us, or the replay is back
                self._ack_moved_at = now
                self._messages_at_ack = self._sent.messages if self._sent is not None else 0
            self._acked_listed = sum(1 for key in stats if key.startswith("acked/"))
            generation = stats.get("generation")
            if generation is not None and self._generation is not None and generation != self._generation \
                    and self._resend_after is None:
                self._resend_after = (acked,)
            if generation is not None:
                self._generation = generation
            self._ahead, self._acked = float(stats.get("ahead", 0.0)), acked
            self._heard = now

    def _on_consumer_status(self, sample: zenoh.Sample) -> None:
        message = self._node.status_from(sample)
        if message is not None:
            self._waiting_for.discard(message.meta["role"])

    def _on_actor_status(self, sample: zenoh.Sample) -> None:
        message = self._node.status_from(sample)
        if message is not None and message.meta["id"] != self._node.id:
            if message.meta["state"] == "stopped":
                self._peers.pop(message.meta["id"], None)
            else:
                self._peers[message.meta["id"]] = time.monotonic()

    def actors(self) -> int:
        """Actors sharing the replay's room: this one and those heard from in the last ``peers_window_s``."""
        since = time.monotonic() - self.peers_window_s
        return 1 + sum(1 for heard in list(self._peers.values()) if heard >= since)

    def receiving(self) -> bool:
        """The replay's status is fresh and every consumer has been heard (else :meth:`ahead` is infinite)."""
        now = time.monotonic()
        if self._waiting_for or now - self._heard > self.stale_after_s:
            if self._sent is not None and self._heard > float("-inf") and not self._silence_counted:
                # What went out after the replay's last word may have gone nowhere: say how much (the replay counts
                # the messages that never arrived, from their numbers, once it is back).
                self.sent_while_silent += self._sent.sent_since(self._heard)
                self._silence_counted = True
            return False
        self._silence_counted = False
        return True

    def denied(self) -> str | None:
        """Why this actor's messages seem to be dropped on the way (None: they are not): the replay has been up for
        ``denied_after_s`` while this actor sent at least 3 messages, and it acknowledged none of them."""
        if self._sent is None or not self.receiving() or self._acked_listed >= MAX_ACKED:
            return None
        sent = self._sent.messages - self._messages_at_ack
        waited = time.monotonic() - self._ack_moved_at
        if sent < 3 or waited < self.denied_after_s:
            return None
        return (f"the replay, up all along, stored none of the {sent} messages this actor sent in {waited:.0f} s: "
                "the router drops them (each member may send only on its own keys); is --credentials this actor's "
                f"own file (RUN_DIR/secrets/actor.{self._node.id}.json), matching --id {self._node.id}?")

    def stats(self) -> dict[str, float]:
        """Transitions sent after the replay's last status before it fell silent (at risk; the replay's
        ``missed_transitions`` says how many really went missing)."""
        return {"sent_while_replay_silent": float(self.sent_while_silent),
                "resent_messages": float(self._sent.resent if self._sent is not None else 0)}

    def ahead(self) -> float:
        if not self.receiving():
            return float("inf")
        if self._sent is None:
            return self._ahead
        if self._resend_after is not None:  # a restarted replay: what it lost goes again, before anything new
            (after,) = self._resend_after
            self._resend_after = None
            count = self._sent.resend_after(after)
            if count:
                log.info("%s: the replay restarted; sent again the %d message(s) after the ones it kept",
                         self._node.id, count)
        self._sent.release(self._acked)
        # Room left (ahead < 0): this actor's share of it; none left (ahead >= 0): the figure itself says pause.
        return self._sent.unacknowledged(self._acked) + max(self._ahead / self.actors(), self._ahead)


class ZenohRolloutSource:
    """On-policy reads from the replay queryable (``sample_request`` with ``after`` / ``min_version``), one query
    per call: the learner asks for exactly what it still needs, so nothing is prefetched."""

    def __init__(self, node: Node, learner_id: str, query_timeout_s: float = 5.0) -> None:
        self._node, self._learner_id, self._timeout = node, learner_id, query_timeout_s
        self.refusals = 0
        self.last_refusal = ""

    def recent(self, after: int, min_version: int, max_count: int, timeout: float) -> Message | None:
        request = encode(Message("sample_request", {"learner_id": self._learner_id, "batch_size": max_count,
                                                    "after": after, "min_version": min_version}))
        deadline = time.monotonic() + timeout
        replied = False
        for reply in self._node.session.get(self._node.keys.replay_sample, payload=request, timeout=self._timeout):
            replied = True
            if reply.ok is None:
                self.refusals += 1
                self.last_refusal = (reply.err.payload.to_bytes().decode(errors="replace") if reply.err
                                     else "no reply")[:512]
                continue
            message = self._node.rejections.decode(reply.ok.payload.to_bytes())
            if message is not None and message.type == "sample":
                return message
            if message is not None and message.type == "sample_refused":
                self.refusals += 1
                self.last_refusal = message.meta["reason"]
                time.sleep(max(0.0, min(message.meta["retry_after"], deadline - time.monotonic())))
        if not replied:  # no replay service reachable (yet): wait out the timeout rather than re-ask at once
            time.sleep(max(0.0, min(0.2, deadline - time.monotonic())))
        return None

    def close(self) -> None:
        pass


class ZenohBatchSource:
    """Fetches ``sample`` batches from the replay queryable, keeping ``prefetch`` of them queued.

    A background thread issues the queries so the learner's update loop rarely
    waits; ``wait_s`` accumulates the time :meth:`sample` spent blocked.
    """

    def __init__(self, node: Node, learner_id: str, batch_size: int, prefetch: int = 4,
                 query_timeout_s: float = 5.0) -> None:
        self._node = node
        self._request = encode(Message("sample_request", {"learner_id": learner_id, "batch_size": batch_size}))
        self.batch_size = batch_size
        self._queue: queue.Queue[Message] = queue.Queue(maxsize=max(prefetch, 1))
        self._timeout = query_timeout_s
        self.wait_s = 0.0
        self.refusals = 0
        self.unanswered = 0  # consecutive queries nobody answered (no replay service reachable)
        self.last_refusal = ""
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._fetch_loop, name="replay-prefetch", daemon=True)
        self._thread.start()

    def _fetch_once(self) -> Message | None:
        replied = False
        for reply in self._node.session.get(self._node.keys.replay_sample, payload=self._request,
                                            timeout=self._timeout):
            replied = True
            if reply.ok is None:
                reason = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "no reply"
                self.refusals += 1
                self.last_refusal = reason[:512]
                self._closed.wait(0.5)  # the service failed internally: do not hammer it
                continue
            message = self._node.rejections.decode(reply.ok.payload.to_bytes())
            if message is None:
                continue
            if message.type == "sample":
                return message
            if message.type == "sample_refused":
                self.refusals += 1
                self.last_refusal = message.meta["reason"]
                self._closed.wait(message.meta["retry_after"])
        if not replied:  # no replay service on the network (yet): back off instead of re-asking at once
            self.unanswered += 1
            self._closed.wait(min(0.05 * 2 ** min(self.unanswered, 5), 1.0))
        else:
            self.unanswered = 0
        return None

    def _fetch_loop(self) -> None:
        while not self._closed.is_set():
            try:
                message = self._fetch_once()
            except Exception as err:  # zenoh errors (e.g. session closing): log, back off, go on
                if self._closed.is_set():
                    return
                log.warning("replay query failed: %s", err)
                self._closed.wait(0.5)
                continue
            if message is None:
                continue
            while not self._closed.is_set():
                try:
                    self._queue.put(message, timeout=0.2)
                    break
                except queue.Full:
                    continue

    def sample(self, batch_size: int, timeout: float) -> Message | None:
        if batch_size != self.batch_size:
            raise ValueError(f"batch_size: this source prefetches batches of {self.batch_size}, got {batch_size}")
        start = time.monotonic()
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        finally:
            self.wait_s += time.monotonic() - start

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2.0)


def poll(predicate: Callable[[], bool], timeout: float, interval: float = 0.05) -> bool:
    """Wait until ``predicate()`` is true or ``timeout`` seconds pass; returns the last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()
