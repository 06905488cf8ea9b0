"""The small interfaces every role is written against (after Acme's core.py).

Roles never know where their peers live: an actor adds experience to an
:class:`ExperienceSink` and reads weights from a :class:`WeightsSource`; the
learner draws from a :class:`BatchSource` and publishes to a
:class:`WeightsSink`. :mod:`navistar.transport` implements each over Zenoh and
in-process (one shared :class:`~navistar.transport.InProcessHub`), which is the
whole difference between the serial and the distributed runner.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from protocol.codec import Message


@runtime_checkable
class ExperienceSink(Protocol):
    def add(self, message: Message) -> None:
        """Accept a ``transitions`` or ``episodes`` message."""


@runtime_checkable
class BatchSource(Protocol):
    def sample(self, batch_size: int, timeout: float) -> Message | None:
        """A ``sample`` message of ``batch_size`` transitions, or None if none could be had within ``timeout``."""


@runtime_checkable
class WeightsSink(Protocol):
    def publish(self, message: Message) -> None:
        """Make a ``weights`` message available to every consumer."""


@runtime_checkable
class WeightsSource(Protocol):
    def latest(self) -> Message | None:
        """The newest ``weights`` message not returned before, or None."""
