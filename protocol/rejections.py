"""Counting (and rate-limited logging of) rejected incoming messages."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

from protocol.codec import Message, ProtocolError, decode

log = logging.getLogger("navistar.protocol")


class RejectionCounter:
    """Decode incoming payloads; count rejections by reason instead of raising."""

    def __init__(self, where: str, log_every_s: float = 10.0) -> None:
        self.where = where
        self.counts: Counter[str] = Counter()
        self.accepted = 0
        self.last_error = ""
        self._log_every_s = log_every_s
        self._last_log = 0.0
        self._lock = threading.Lock()

    def decode(self, payload: bytes, expected_type: str | None = None) -> Message | None:
        """The decoded message, or None (counted and logged) if it is invalid."""
        try:
            message = decode(payload, expected_type)
        except ProtocolError as err:
            self.reject(err.reason, str(err))
            return None
        with self._lock:
            self.accepted += 1
        return message

    def reject(self, reason: str, detail: str) -> None:
        with self._lock:
            self.counts[reason] += 1
            self.last_error = detail
            now = time.monotonic()
            if now - self._last_log >= self._log_every_s:
                self._last_log = now
                log.warning("%s rejected a message (%s); totals %s", self.where, detail, dict(self.counts))

    @property
    def rejected(self) -> int:
        return sum(self.counts.values())
