"""Preference sources: the Zenoh client every remote source uses, and the scripted teacher (any placement).

A source declares the liveliness token ``alive/source/<source_id>``, then loops:
``get prefs/query/<source_id>`` (payload ``query_request``) -> ``preference_query`` or ``no_query``;
judge the pair; ``get prefs/label/<source_id>`` (payload ``preference_label``) -> ``label_ack``.
The terminal labeller (:mod:`reward_model.labeller`) is the same loop with a human.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING

from protocol import Keys, Message, decode, encode
from protocol.messages import preference_label_message
from reward_model.config import TeacherConfig
from reward_model.teacher import ScriptedTeacher
from runtime.interfaces import PreferenceChannel
from runtime.node import Node
from runtime.session import ZenohConfig

if TYPE_CHECKING:
    from reward_model.service import RewardModel  # torch: not needed by a remote source

log = logging.getLogger("navistar.sources")


class PreferenceClient:
    """Talks to the reward model's ``prefs/query`` and ``prefs/label`` queryables."""

    def __init__(self, node: Node, source_id: str, timeout_s: float = 5.0) -> None:
        self.node, self.source_id, self.timeout_s = node, source_id, timeout_s
        self._request = encode(Message("query_request", {"source_id": source_id}))

    def _get(self, key: str, payload: bytes, expected: tuple[str, ...]) -> Message | None:
        try:
            replies = self.node.session.get(key, payload=payload, timeout=self.timeout_s)
            for reply in replies:
                if reply.ok is None:
                    reason = reply.err.payload.to_bytes().decode(errors="replace") if reply.err else "no reply"
                    log.warning("%s: %s answered with an error: %s", self.source_id, key, reason[:512])
                    continue
                message = self.node.rejections.decode(reply.ok.payload.to_bytes())
                if message is not None and message.type in expected:
                    return message
        except Exception as err:  # zenoh errors while the service restarts: the caller retries
            log.warning("%s: query %s failed: %s", self.source_id, key, err)
        return None

    def require_reward_model(self, timeout_s: float = 10.0, say=None) -> None:
        """ConfigError (one line) unless a reward model of this run holds its liveliness token within
        ``timeout_s``: a wrong ``--run-id`` is named as such instead of waiting for queries forever (the router
        admits the credentials; its ACL shows a member nothing of another run, so a run not up yet looks the
        same: ``say`` hears every 10 s that it is waiting)."""
        import time

        from runtime.config import ConfigError

        started = time.monotonic()
        said = started
        while True:
            if list(self.node.session.liveliness().get(self.node.keys.alive("reward", "*"), timeout=1.0)):
                return
            now = time.monotonic()
            if now - started >= timeout_s or self.node.stop.is_set():
                break
            if say is not None and now - said >= 10.0:
                say(f"waiting for the reward model of run {self.node.keys.run!r} (none is serving yet; is --run-id "
                    f"right?), for another {timeout_s - (now - started):.0f} s")
                said = now
            time.sleep(0.25)
        raise ConfigError(f"unknown run: no reward model of run {self.node.keys.run!r} is serving at this router "
                          f"(waited {timeout_s:g} s); --run-id is the run folder's name (its config.json), and "
                          "the run must use a learned reward (reward.kind=learned)")

    def fetch(self) -> Message | None:
        """A ``preference_query`` or ``no_query``; None if the reward model did not answer."""
        return self._get(self.node.keys.prefs_query(self.source_id), self._request, ("preference_query", "no_query"))

    def send(self, query_id: str, label: str, labeller: str = "") -> Message | None:
        """Submit a label; the ``label_ack`` (None if no answer: the caller may resend, duplicates are safe).
        ``labeller``: the person behind this source, when it serves several (the web labeller)."""
        payload = encode(preference_label_message(query_id, self.source_id, label, labeller))
        return self.send_raw(payload)

    def send_raw(self, payload: bytes, key: str | None = None) -> Message | None:
        return self._get(key or self.node.keys.prefs_label(self.source_id), payload, ("label_ack",))


def label_with_retry(client: PreferenceChannel, query_id: str, label: str, attempts: int = 3) -> Message | None:
    """Send until an ack arrives; a resend of an already stored label comes back as ``duplicate``."""
    for _ in range(attempts):
        ack = client.send(query_id, label)
        if ack is not None:
            return ack
    return None


def _counts_stats(counts: dict[str, int]) -> dict[str, float]:
    """A source's status stats; its refused labels as ``labels_refused`` (``rejected`` is the node's count of
    messages it could not decode, which Node.report adds)."""
    return {"accepted": float(counts["accepted"]), "labels_refused": float(counts["rejected"]),
            "queries": float(counts["queries"])}


class TeacherLoop:
    """A scripted teacher answering queries on any :class:`~runtime.interfaces.PreferenceChannel`."""

    def __init__(self, channel: PreferenceChannel, cfg: TeacherConfig | None = None) -> None:
        self.channel, self.teacher = channel, ScriptedTeacher(cfg)
        self.counts = {"accepted": 0, "rejected": 0, "queries": 0}
        self.retry_after_s = 0.0  # how long the reward model asked it to wait (0: ask again at once)

    def step(self) -> bool:
        """Fetch one query and label it; False if there was none (see :attr:`retry_after_s`)."""
        message = self.channel.fetch()
        if message is None or message.type == "no_query":
            self.retry_after_s = 0.5 if message is None else min(message.meta["retry_after"], 1.0)
            return False
        self.counts["queries"] += 1
        ack = label_with_retry(self.channel, message.meta["query_id"], self.teacher.label(message.arrays))
        self.counts["accepted" if ack is not None and ack.meta["accepted"] else "rejected"] += 1
        return True

    def stats(self) -> dict[str, float]:
        return _counts_stats(self.counts)


def run_scripted_teacher(keys: Keys, zenoh_config: ZenohConfig, cfg: TeacherConfig | None = None,
                         source_id: str = "teacher-0", max_labels: int | None = None,
                         stop: threading.Event | None = None) -> dict[str, int]:
    """``navistar teacher``: answer queries over Zenoh until stopped (control message, ``stop`` set, or
    ``max_labels`` accepted); returns counts."""
    node = Node("source", source_id, keys, zenoh_config)
    if stop is not None:
        node.stop = stop
    loop = TeacherLoop(PreferenceClient(node, source_id), cfg)
    try:
        while not node.stop.is_set() and (max_labels is None or loop.counts["accepted"] < max_labels):
            if loop.step():
                node.report("running", loop.stats())
            else:
                node.report("idle", loop.stats())
                node.stop.wait(loop.retry_after_s)
    finally:
        node.report("stopped", loop.stats(), force=True)
        node.close()
    return loop.counts


class InProcessPreferences:
    """The reward model's query and label endpoints for a source in the same process (serial placement).

    Every query and label still goes through the codec (encoded, decoded, validated), as over Zenoh.
    """

    def __init__(self, model: RewardModel, source_id: str) -> None:
        self.model, self.source_id = model, source_id

    def fetch(self) -> Message | None:
        return decode(encode(self.model.next_query(self.source_id)))

    def send(self, query_id: str, label: str, labeller: str = "") -> Message | None:
        return decode(encode(self.model.submit_label(encode(preference_label_message(
            query_id, self.source_id, label, labeller)), sender=self.source_id)))
