"""The small interfaces every role is written against (after Acme's core.py).

Roles never know where their peers live: an actor adds experience to an
:class:`ExperienceSink`, reads weights from a :class:`WeightsSource` and holds
back while the :class:`ReplayPace` says the learner is behind; the learner
draws from a :class:`BatchSource` and publishes to a :class:`WeightsSink`. The
learner loop, the replay store and the reward model are :class:`Saveable`:
their state outlives the process in the run folder, and a restarted or
resumed role restores it the same way in either placement.
:mod:`runtime.transport` implements each over Zenoh and in-process (one shared
:class:`~runtime.transport.InProcessHub`): the serial and the cluster runner
build the same role loops (``actors.main.ActorLoop``, ``learner.main.LearnerLoop``,
``reward_model.main``) and differ only in which transport they hand them.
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
class RolloutSource(Protocol):
    def recent(self, after: int, min_version: int, max_count: int, timeout: float) -> Message | None:
        """An on-policy read (PPO): a ``sample`` of up to ``max_count`` transitions of insert numbers >= ``after``
        (0-based) with ``policy_version`` >= ``min_version`` (its meta ``cursor``: the next ``after``), or None if
        none came within ``timeout``."""


@runtime_checkable
class WeightsSink(Protocol):
    def publish(self, message: Message) -> None:
        """Make a ``weights`` message available to every consumer."""


@runtime_checkable
class WeightsSource(Protocol):
    def latest(self) -> Message | None:
        """The newest ``weights`` message not returned before, or None."""


@runtime_checkable
class ReplayPace(Protocol):
    def ahead(self) -> float:
        """How far collection is ahead of what the learner's replay ratio allows; > 0: actors should pause."""

    def receiving(self) -> bool:
        """Whether the replay (and every other consumer of the stream) is listening now: while it is not, an
        actor holds what it has instead of sending it into the void."""


@runtime_checkable
class PreferenceChannel(Protocol):
    """A preference source's line to the reward model (queries out, labels back)."""

    def fetch(self) -> Message | None:
        """A ``preference_query`` or ``no_query``; None if the reward model did not answer."""

    def send(self, query_id: str, label: str) -> Message | None:
        """Submit a label; its ``label_ack``, or None if none came (a resend is safe: duplicates are refused)."""


@runtime_checkable
class Saveable(Protocol):
    """State kept in the role's own place in the run folder (the learner's ``checkpoints/last.pt``, the replay's
    memory-mapped storage and state file, the reward model's label store)."""

    def save(self) -> None:
        """Make the current state durable there (atomically: a crash leaves the previous save)."""

    def restore(self) -> bool:
        """Load what the last :meth:`save` left there into this freshly built role; False if there was nothing."""
