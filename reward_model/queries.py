"""The reward model's query scheduler: feedback rounds, the offer, expiry and re-offer of queries, the budget.

A round is due every ``round_every_steps`` env steps of the run (counted from the step
the previous one was due at), the first at ``cfg.first_round_due`` (after PEBBLE's
exploration phase, :mod:`networks.exploration`), and queued up to ``round_lead_steps``
early. Its queries wait *ready*; one offered to a source is *out* until answered; an out query not answered within
``query_timeout_s`` goes back to ready, first in line, until its ``max_offers``-th
offer, after which it *expires*. A round has a deadline, ``round_deadline_s`` after
the step it was due at (or, queued ahead while an earlier round's deadline runs, when
that one's clears: it never moves or cancels an earlier one's), when it trains with the
labels it has. Training for any reason serves every round queued so far: their deadlines
are done (else a finished round's deadline fired on the next round's first label).

Which pairs a round holds is not decided here (the service selects them with the
ensemble), nor are messages built: this is bookkeeping the service drives under its lock.
"""

from __future__ import annotations

import secrets
from collections import deque
from dataclasses import dataclass

from reward_model.config import RewardModelConfig
from reward_model.segments import Segment


@dataclass
class Query:
    id: str
    left: Segment
    right: Segment
    offers: int = 0
    deadline: float = 0.0
    out: bool = False


class QueryScheduler:
    """Rounds and queries (see the module docstring); not thread-safe: the service holds its lock around it."""

    def __init__(self, cfg: RewardModelConfig) -> None:
        self.cfg = cfg
        self._nonce = secrets.token_hex(4)  # query ids of a restarted service never repeat an earlier one's
        self._counter = 0
        self.queries: dict[str, Query] = {}
        self.ready: deque[str] = deque()
        self.expired: set[str] = set()
        self.env_steps = 0
        self.rounds = 0
        self.offered = 0
        self.next_round_at = cfg.first_round_due  # PEBBLE: explore first
        self._run_steps_seen = False
        self.round_deadline: float | None = None  # monotonic s: the open round trains with what it has then
        self.pending_due: list[int] = []  # env steps of queued rounds whose deadline has not started, earliest first

    # ------------------------------------------------------------- the run's steps
    def count_steps(self, steps: int) -> None:
        self.env_steps += steps

    def follow_run(self, env_steps: int, restarted_with_labels: bool) -> None:
        """Take the run's env-step count from elsewhere; a service restarted with labels keeps the usual pace
        from the run's step on, instead of waiting for steps it never saw."""
        if not self._run_steps_seen and restarted_with_labels:
            self.next_round_at += max(int(env_steps) - self.env_steps, 0)
        self._run_steps_seen = True
        self.env_steps = max(self.env_steps, int(env_steps))

    def skip_exploration(self) -> None:
        """A service restarted with stored labels: the next round is a round's steps away, not PEBBLE's wait."""
        self.next_round_at = self.cfg.round_every_steps

    # ------------------------------------------------------------------- budget
    @property
    def live(self) -> int:
        return len(self.queries)

    def budget_left(self, labels: int) -> int:
        return max(self.cfg.max_feedback - labels - self.live, 0)

    # ------------------------------------------------------------------- rounds
    def take_round(self, segments: int, labels: int) -> tuple[int, int] | None:
        """If a round is due (and the pool has a pair): (queries it may add, env step it is due at), the next
        one scheduled ``round_every_steps`` after this one's due step; None if none is due."""
        cfg = self.cfg
        if self.env_steps < self.next_round_at - cfg.round_lead_steps or segments < 2:
            return None
        n = min(cfg.queries_per_round - self.live, self.budget_left(labels))
        due = self.next_round_at
        # From the due step, not from now: counted from a round queued round_lead_steps ahead, the next one
        # fell due before the learner's wait for this one, and its later due step held this one's deadline off.
        self.next_round_at = max(due, self.env_steps) + cfg.round_every_steps
        return n, due

    def queue_round(self, pairs: list[tuple[Segment, Segment]], due: int, now: float) -> None:
        """Queue a round's pairs as ready queries; its deadline runs from the step it is due (the learner waits
        from there), not from a ``round_lead_steps`` head start."""
        for left, right in pairs:
            self.add(left, right)
        self.rounds += 1
        self.pending_due = sorted([*self.pending_due, due])
        self.start_deadline_if_due(now)

    def start_deadline_if_due(self, now: float) -> None:
        """The earliest queued round reached its step and no deadline runs: its deadline starts now (rounds whose
        steps all passed meanwhile share it)."""
        if self.round_deadline is None and self.pending_due and self.env_steps >= self.pending_due[0]:
            self.round_deadline = now + self.cfg.round_deadline_s
            self.pending_due = [d for d in self.pending_due if d > self.env_steps]

    def trained(self) -> None:
        """The model trained on every label so far: the rounds queued until now are served, deadlines and all."""
        self.round_deadline = None
        self.pending_due = []

    def deadline_passed(self, now: float, new_labels: int) -> bool:
        """True once (the deadline is then cleared) if the open round's deadline passed with new labels."""
        late = self.round_deadline is not None and now >= self.round_deadline and new_labels > 0
        if late:
            self.round_deadline = None
        return late

    # ------------------------------------------------------------------ queries
    def add(self, left: Segment, right: Segment) -> str:
        """Queue one pair as a ready query; returns its id."""
        self._counter += 1
        qid = f"q{self._nonce}-{self._counter}"
        self.queries[qid] = Query(qid, left, right)
        self.ready.append(qid)
        return qid

    def expire_due(self, now: float) -> None:
        """Re-offer or expire every out query past its deadline."""
        again = []
        for q in list(self.queries.values()):  # oldest first
            if q.out and now >= q.deadline:
                q.out = False
                if q.offers >= self.cfg.max_offers:
                    del self.queries[q.id]
                    self.expired.add(q.id)
                else:
                    again.append(q.id)
        self.ready.extendleft(reversed(again))  # re-offered before the fresh ones, oldest first

    def offer(self, now: float) -> Query | None:
        """The oldest ready query, now out until ``query_timeout_s``; None if none is ready."""
        self.expire_due(now)
        while self.ready:
            q = self.queries.get(self.ready.popleft())
            if q is None or q.out:
                continue
            q.offers += 1
            q.out = True
            q.deadline = now + self.cfg.query_timeout_s
            self.offered += 1
            return q
        return None

    def why_none(self, labels: int) -> str:
        """Why :meth:`offer` found nothing: the budget is spent (and nothing is open), or no query is ready."""
        return "budget spent" if self.budget_left(labels) == 0 and not self.queries else "no query ready"

    def answered(self, query_id: str) -> None:
        del self.queries[query_id]
