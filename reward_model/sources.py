"""Preference sources over Zenoh: the client every source uses, and the scripted-teacher process.

A source declares the liveliness token ``alive/source/<source_id>``, then loops:
``get prefs/query`` (payload ``query_request``) -> ``preference_query`` or ``no_query``;
judge the pair; ``get prefs/label`` (payload ``preference_label``) -> ``label_ack``.
The terminal labeller (:mod:`reward_model.labeller`) is the same loop with a human.
"""

from __future__ import annotations

import logging
import threading

from navistar.node import Node
from protocol import Keys, Message, ZenohConfig, encode
from protocol.messages import preference_label_message
from reward_model.config import TeacherConfig
from reward_model.teacher import ScriptedTeacher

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

    def fetch(self) -> Message | None:
        """A ``preference_query`` or ``no_query``; None if the reward model did not answer."""
        return self._get(self.node.keys.prefs_query, self._request, ("preference_query", "no_query"))

    def send(self, query_id: str, label: str) -> Message | None:
        """Submit a label; the ``label_ack`` (None if no answer: the caller may resend, duplicates are safe)."""
        payload = encode(preference_label_message(query_id, self.source_id, label))
        return self.send_raw(payload)

    def send_raw(self, payload: bytes) -> Message | None:
        return self._get(self.node.keys.prefs_label, payload, ("label_ack",))


def label_with_retry(client: PreferenceClient, query_id: str, label: str, attempts: int = 3) -> Message | None:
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


def run_scripted_teacher(keys: Keys, zenoh_config: ZenohConfig, cfg: TeacherConfig | None = None,
                         source_id: str = "teacher-0", max_labels: int | None = None,
                         stop: threading.Event | None = None) -> dict[str, int]:
    """Answer queries with :class:`ScriptedTeacher` until stopped (control message, ``stop`` set, or
    ``max_labels`` accepted); returns counts."""
    teacher = ScriptedTeacher(cfg)
    node = Node("source", source_id, keys, zenoh_config)
    if stop is not None:
        node.stop = stop
    client = PreferenceClient(node, source_id)
    counts = {"accepted": 0, "rejected": 0, "queries": 0}
    try:
        while not node.stop.is_set() and (max_labels is None or counts["accepted"] < max_labels):
            message = client.fetch()
            if message is None:
                node.stop.wait(0.5)
                continue
            if message.type == "no_query":
                node.report("idle", _counts_stats(counts))
                node.stop.wait(min(message.meta["retry_after"], 1.0))
                continue
            counts["queries"] += 1
            ack = label_with_retry(client, message.meta["query_id"], teacher.label(message.arrays))
            if ack is not None and ack.meta["accepted"]:
                counts["accepted"] += 1
            else:
                counts["rejected"] += 1
            node.report("running", _counts_stats(counts))
    finally:
        node.report("stopped", _counts_stats(counts), force=True)
        node.close()
    return counts


def main(argv: list[str] | None = None) -> int:
    """``python -m reward_model.sources --connect EP --run-id RUN [--config TEACHER_JSON] [--id teacher-0]``."""
    import argparse

    from navistar.roles import zenoh_client

    p = argparse.ArgumentParser(description="a scripted-teacher preference source (navistar teacher wraps this)")
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--peer", action="store_true", help="join as a peer instead of a router client")
    p.add_argument("--run-id", required=True)
    p.add_argument("--config", help="TeacherConfig JSON file")
    p.add_argument("--id", default="teacher-0")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = TeacherConfig.load(args.config) if args.config else TeacherConfig()
    zcfg = ZenohConfig(connect=tuple(args.connect)) if args.peer else zenoh_client(args.connect)
    counts = run_scripted_teacher(Keys(args.run_id), zcfg, cfg, args.id)
    log.info("teacher %s done: %s", args.id, counts)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
