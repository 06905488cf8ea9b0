"""The one error every protocol check raises: :class:`ProtocolError`, with a short machine-readable reason.

Its own module so that the codec (frames) and the schemas (message contents) both raise it without importing
each other's modules for it.
"""

from __future__ import annotations


class ProtocolError(ValueError):
    """An incoming message was rejected. ``reason`` is a short machine-readable code."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail
