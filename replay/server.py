"""The replay service process: Zenoh subscriber for transitions, queryable for samples."""

from __future__ import annotations

import logging
import time

import zenoh

from protocol.codec import Message
from replay.store import ReplayStore
from runtime.node import Node

log = logging.getLogger("navistar.replay")


class ReplayServer:
    """Serves a :class:`ReplayStore` over Zenoh, on the node it is given, until stopped.

    Every incoming ``transitions`` payload is decoded and validated; invalid ones
    (or ones whose history/agent dimensions differ from ``expected_dims``) are
    counted in the node's rejection counter and dropped. Sample queries get a
    ``sample`` or ``sample_refused`` reply; malformed queries get no reply data
    but a ``sample_refused`` naming the problem.
    """

    def __init__(self, store: ReplayStore, node: Node, expected_dims: tuple[int, int] | None = None) -> None:
        self.store, self.node, self.expected_dims = store, node, expected_dims
        node.subscribe(node.keys.transitions(), self._on_transitions)
        node.serve(node.keys.replay_sample, self._answer_sample)
        self._last_snapshot = time.monotonic()

    def _on_transitions(self, sample: zenoh.Sample) -> None:
        message = self.node.rejections.decode(sample.payload.to_bytes(), "transitions")
        if message is None or not self.node.sender_matches_key(sample, message.meta["actor_id"]):
            return
        if self.expected_dims is not None:
            dims = message.arrays["agents"].shape[1:3]
            if tuple(dims) != self.expected_dims:
                self.node.rejections.reject("shape", f"transitions with (T, A) = {tuple(dims)}, "
                                                     f"this run stores {self.expected_dims}")
                return
        self.store.insert(message)

    def _answer_sample(self, payload: bytes) -> Message:
        request = self.node.rejections.decode(payload, "sample_request")
        if request is None:
            return self.node.bad_request("sample_refused")
        meta = request.meta
        if "after" in meta or "min_version" in meta:  # an on-policy learner's read (PPO)
            return self.store.recent(meta.get("after", 0), meta.get("min_version", 0), meta["batch_size"])
        return self.store.sample(meta["batch_size"])

    def serve(self, until: float | None = None) -> None:
        """Block, reporting status every second and snapshotting, until stopped or ``until`` (monotonic)."""
        interval = self.store.config.snapshot_interval_s
        snapshot_failing = False
        try:
            while not self.node.stop.is_set() and (until is None or time.monotonic() < until):
                # Frequent: actors pace themselves on the "ahead" figure.
                self.node.report("running", self.store.stats(), every_s=0.05)
                if interval and time.monotonic() - self._last_snapshot > interval:
                    self._last_snapshot = time.monotonic()
                    try:
                        self.store.save()
                        snapshot_failing = False
                    except OSError as err:  # keep serving from memory; retried every period, logged once
                        if not snapshot_failing:
                            log.error("replay: snapshot failed (%s); serving on, will retry", err)
                        snapshot_failing = True
                self.node.stop.wait(0.05)
        finally:
            self.close()

    def close(self) -> None:
        self.node.report("stopped", self.store.stats(), force=True)
        self.node.stop_serving()  # no sampling while the snapshot is written
        try:
            self.store.save()
        except OSError as err:  # disk full / read-only: say so and still leave (a hung replay blocks shutdown)
            log.error("replay: could not write its final snapshot: %s", err)
        finally:
            self.node.close()
