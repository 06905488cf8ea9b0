"""The reward model's logic, free of any transport (the Zenoh server and the serial loop both drive it).

Life of a query: a feedback round (every ``round_every_steps`` env steps, after
``first_round_steps``, while the label budget lasts) picks segment pairs from
the pool (:mod:`reward_model.selection`) and queues them as *ready* queries.
A source asking for work (:meth:`RewardModel.next_query`) gets the oldest ready
query; it is *out* until answered. An out query not answered within
``query_timeout_s`` goes back to ready (re-offered, possibly to another
source); after ``max_offers`` offers it *expires*. Deadlines are checked on every
pass of the service loop, not only when a source asks. Nothing here ever waits
for a source: a round short of labels ``round_deadline_s`` after its due step
trains with what it has (the first reward version too, which the learner waits for).

Labels (:meth:`RewardModel.submit_label`) are checked (malformed, forged, unknown,
expired, duplicate query ids are rejected with that reason; a label whose
``source_id`` is not the sender the key names is ``key``), committed to the
:class:`~reward_model.store.LabelStore` and only then acknowledged. Every
``train_every_labels`` new labels the ensemble is trained with eq. 19
(:meth:`RewardModel.train`), its held-out label accuracy measured, and a new
reward version produced as a ``weights`` message.

:class:`RewardModel` composes the parts that do each job and is the only one that speaks
the wire format (messages in and out, the stored frame of a published version):

* :class:`~reward_model.queries.QueryScheduler`: rounds, offers, re-offers, expiry, the budget;
* :class:`~reward_model.trainer.RewardTrainer`: the ensemble, its training rounds, the published version;
* :class:`~reward_model.persistence.LabelBook`: the labels and second opinions, committed and reloaded;
* :mod:`reward_model.agreement`: the figures comparing labels, people, r̂ and the ground truth.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Mapping

import numpy as np
import torch

from protocol.codec import Message, ProtocolError, decode, encode
from protocol.messages import label_ack_message, preference_query_message
from reward_model import agreement
from reward_model.config import RewardModelConfig
from reward_model.persistence import LabelBook, PublishedFigures
from reward_model.queries import Query, QueryScheduler
from reward_model.segments import Segment, SegmentBuilder
from reward_model.selection import select_pairs
from reward_model.store import Label, LabelStore
from reward_model.trainer import Dataset, RewardTrainer, dataset, is_holdout

OPINIONS_PER_QUERY = 4  # second opinions kept per labelled query (by other labellers than its first)

log = logging.getLogger("navistar.reward_model")


def _part(part: str, name: str) -> property:
    """A part's attribute, read and set on the service under the name it had before the parts were split out."""
    return property(lambda self: getattr(getattr(self, part), name),
                    lambda self, value: setattr(getattr(self, part), name, value),
                    doc=f"``self.{part}.{name}``")


class RewardModel:
    """Segments, queries, labels, the ensemble and its versions (see the module docstring)."""

    def __init__(self, cfg: RewardModelConfig, num_agents: int, time_step: float,
                 store: LabelStore | None = None) -> None:
        self.cfg = cfg
        self.num_agents, self.time_step = num_agents, time_step
        self.store = store or LabelStore(None)
        self.rng = np.random.default_rng(cfg.seed + 17)  # query selection and training draw from it in turn
        self.trainer = RewardTrainer(cfg, num_agents, self.rng)
        self.segments = SegmentBuilder(cfg.segment_length, cfg.max_segments)
        self.scheduler = QueryScheduler(cfg)
        self.book = LabelBook(self.store)
        self._lock = threading.RLock()
        self.rejected: dict[str, int] = {}
        self.teacher_agreement = float("nan")

    model = _part("trainer", "model")
    optim = _part("trainer", "optim")
    version = _part("trainer", "version")
    latest_weights = _part("trainer", "latest_weights")
    holdout_accuracy = _part("trainer", "holdout_accuracy")
    train_accuracy = _part("trainer", "train_accuracy")
    last_loss = _part("trainer", "last_loss")
    arrival_value = _part("trainer", "arrival_value")
    collision_value = _part("trainer", "collision_value")
    _labels_at_train = _part("trainer", "labels_at_train")
    queries = _part("scheduler", "queries")
    ready = _part("scheduler", "ready")
    expired = _part("scheduler", "expired")
    env_steps = _part("scheduler", "env_steps")
    rounds = _part("scheduler", "rounds")
    offered = _part("scheduler", "offered")
    _next_round_at = _part("scheduler", "next_round_at")
    labels = _part("book", "labels")
    answered = _part("book", "answered")
    opinions = _part("book", "opinions")

    # ----------------------------------------------------------- save/restore
    def save(self) -> None:
        """Labels and published versions are committed as they come (a label before its ack); this folds the
        store's write-ahead log into its file, so the folder can be copied as it is."""
        self.store.checkpoint()

    def restore(self) -> bool:
        """Reload the store's labels and version counter into this fresh model and serve its last published
        version at once; False if the store was empty. A restarted service with labels skips PEBBLE's wait."""
        with self._lock:
            if self.labels or self.version:
                return False
            labelled = self.book.reload(self.model.in_dim)
            self.trainer.version = int(self.store.get_meta("version", "0"))
            if labelled:
                self.scheduler.skip_exploration()
        self._restore_published()
        if labelled:
            log.info("reward model: reloaded %d labels, version %d", len(self.labels), self.version)
        return labelled or self.version > 0

    def _restore_published(self) -> None:
        """A restarted service serves its last published version at once (decoded and checked like any frame
        from the network); the next training round comes with the next labels."""
        stored = self.store.published()
        if stored is None:
            return
        version, frame, stats = stored
        try:
            message = decode(frame, "weights")
            self.model.load_numpy_parameters(message.arrays)
            values = json.loads(stats)
        except (ProtocolError, ValueError) as err:  # another navistar's layout, a damaged row: retrain instead
            log.warning("reward model: cannot reuse the stored version %d (%s); retraining from the labels",
                        version, err)
            return
        self.trainer.resume(version, message, PublishedFigures.from_values(values))
        log.info("reward model: serving the stored version %d at once (trained on %d labels)", version,
                 self._labels_at_train)

    # ------------------------------------------------------------- experience
    def add_transitions(self, arrays: Mapping[str, np.ndarray], actor_id: str) -> int:
        """Feed one ``transitions`` message's arrays; returns the segments it completed."""
        with self._lock:
            made = self.segments.add(arrays, actor_id)
            self.scheduler.count_steps(len(np.asarray(arrays["step"])))
            return len(made)

    def observe_run_steps(self, env_steps: int) -> None:
        """The run's env-step count from elsewhere (the replay's inserts): rounds follow the run, not only
        the part of the stream this service happened to receive."""
        with self._lock:
            self.scheduler.follow_run(env_steps, restarted_with_labels=bool(self.labels))

    # ---------------------------------------------------------------- queries
    @property
    def live(self) -> int:
        return self.scheduler.live

    def budget_left(self) -> int:
        return self.scheduler.budget_left(len(self.labels))

    def maybe_start_round(self, now: float | None = None) -> int:
        """Queue a feedback round if it is due; returns the queries added."""
        cfg = self.cfg
        now = time.monotonic() if now is None else now
        with self._lock:
            due = self.scheduler.take_round(len(self.segments.pool), len(self.labels))
            if due is None or due[0] <= 0:
                return 0
            n, due_step = due
            pool = list(self.segments.pool)
        features = torch.stack([s.features for s in pool])
        valid = torch.stack([s.valid for s in pool])
        mode = cfg.selection if (self.rounds > 0 or self.labels) else "uniform"  # B-Pref: first round uniform
        pairs = select_pairs(mode, n, self.model if mode != "uniform" else None, features, valid, self.rng,
                             cfg.large_batch)
        with self._lock:
            self.scheduler.queue_round([(pool[int(i)], pool[int(j)]) for i, j in pairs], due_step, now)
        return len(pairs)

    def add_query(self, left: Segment, right: Segment) -> str:
        """Queue one explicit pair (tests, benches); returns its id."""
        with self._lock:
            return self.scheduler.add(left, right)

    def expire_due(self, now: float | None = None) -> None:
        """Re-offer or expire every out query past its deadline (the service loop calls this every pass)."""
        with self._lock:
            self.scheduler.expire_due(time.monotonic() if now is None else now)

    def next_query(self, source_id: str, now: float | None = None) -> Message:
        """A ``preference_query`` for ``source_id``, or a ``no_query`` saying why not."""
        now = time.monotonic() if now is None else now
        with self._lock:
            q = self.scheduler.offer(now)
            if q is None:
                return Message("no_query", {"reason": self.scheduler.why_none(len(self.labels)), "retry_after": 0.5})
            return preference_query_message(q.id, q.offers, self.cfg.query_timeout_s, self.time_step,
                                            len(self.labels), self.cfg.max_feedback, q.left.arrays, q.right.arrays)

    # ----------------------------------------------------------------- labels
    def _reject(self, query_id: str, reason: str, detail: str) -> Message:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        return label_ack_message(query_id, False, reason, detail, len(self.labels))

    def submit_label(self, payload: bytes | Message, sender: str | None = None) -> Message:
        """Check, durably store and acknowledge a ``preference_label``; always returns a ``label_ack``.

        ``sender``: the source id the label's key names (``prefs/label/<id>``, which the router's ACL lets only
        that source write); a label claiming another ``source_id`` is refused as ``key``. None: in-process.
        A label of an already labelled query by another person is kept as a second opinion (agreement between
        people; reason ``second_opinion``, never trained on); by the same person it is a ``duplicate``.
        """
        try:
            message = payload if isinstance(payload, Message) else decode(payload, "preference_label")
            if message.type != "preference_label":
                raise ProtocolError("unexpected_type", f"expected preference_label, got {message.type!r}")
        except ProtocolError as err:
            with self._lock:
                return self._reject("", "malformed", str(err))
        qid, source, label = message.meta["query_id"], message.meta["source_id"], message.meta["label"]
        labeller = message.meta.get("labeller", "")
        who = f"{labeller}@{source}" if labeller else source
        with self._lock:
            if sender is not None and sender != source:
                return self._reject(qid, "key", f"a label claiming source {source!r} came from {sender!r} (a "
                                                "source labels on prefs/label/<its own id>)")
            if qid in self.book.answered:
                first = self.book.first_who.get(qid)
                if first is None or first == who:
                    return self._reject(qid, "duplicate", "this query was already labelled")
                if self.book.opinions_of(qid) >= OPINIONS_PER_QUERY:
                    return self._reject(qid, "duplicate", f"this query already has {OPINIONS_PER_QUERY} second "
                                                          "opinions")
                if not self.book.add_opinion(qid, who, label):
                    return self._reject(qid, "duplicate", "this query was already labelled by this labeller")
                return label_ack_message(qid, True, "second_opinion", f"stored as {who}'s second opinion (the first "
                                         f"label, by {first}, is the one trained on)", len(self.labels))
            if qid in self.scheduler.expired:
                return self._reject(qid, "expired", "the query expired after its last offer")
            q = self.scheduler.queries.get(qid)
            if q is None:
                return self._reject(qid, "unknown", "no such query (never issued, or issued before a restart)")
            record = Label(qid, source, label, is_holdout(qid, self.cfg.holdout_fraction),
                           q.left.features.numpy(), q.right.features.numpy(), q.left.valid.numpy(),
                           q.right.valid.numpy(), time.time(), who if labeller else "", self._truth(q))
            if not self.book.add(record, who):  # durable before the ack
                return self._reject(qid, "duplicate", "this query was already labelled")
            self.scheduler.answered(qid)
            return label_ack_message(qid, True, "ok", f"stored from {who}", len(self.labels))

    def _truth(self, q: Query) -> str:
        return agreement.truth_label(q.left, q.right, self.cfg.teacher)

    def people(self) -> dict[str, dict[str, float]]:
        """Per labeller figures (:func:`reward_model.agreement.people`)."""
        with self._lock:
            labels, opinions = list(self.labels), list(self.opinions)
        return agreement.people(labels, opinions)

    def agreement_between_people(self) -> tuple[float, int]:
        """(share of agreeing pairs, pairs) of second opinions (:func:`.agreement.agreement_between_people`)."""
        with self._lock:
            labels, opinions = list(self.labels), list(self.opinions)
        return agreement.agreement_between_people(labels, opinions)

    # --------------------------------------------------------------- training
    def _dataset(self, holdout: bool) -> Dataset | None:
        return dataset(self.labels, holdout)

    def accuracy(self, f: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> float:
        """Share of non-equal labels whose preferred segment the ensemble-mean reward also prefers."""
        return self.trainer.accuracy(f, v, w)

    def train(self) -> Message | None:
        """One training round on all labels (eq. 19); returns the new version's ``weights`` message."""
        with self._lock:
            self._labels_at_train = len(self.labels)
            self.scheduler.trained()
            train = self._dataset(holdout=False)
            held = self._dataset(holdout=True)
        if train is None:
            return None
        started = time.monotonic()
        self.trainer.fit(train, held)
        fitted = time.monotonic()
        with self._lock:
            weights = self.trainer.publish()
            self.store.save_published(self.version, encode(weights), self.trainer.figures().to_json())
        # The teacher-agreement diagnostic is measured after the weights go out (RewardModelLoop), not here:
        # a learner waiting for its first reward never waits on a diagnostic.
        log.info("reward model v%d: %d labels, loss %.3f, train acc %.3f, held-out acc %.3f, arrival %+.1f, "
                 "collision %+.1f (std of a step); fit %.2f s, stored %.2f s", self.version, len(self.labels),
                 self.last_loss, self.train_accuracy, self.holdout_accuracy, self.arrival_value,
                 self.collision_value, fitted - started, time.monotonic() - fitted)
        wrong = [text for text, bad in ((f"arriving {self.arrival_value:+.1f}", self.arrival_value <= 0),
                                        (f"colliding {self.collision_value:+.1f}", self.collision_value >= 0)) if bad]
        if wrong:
            log.warning("reward model v%d pays %s std of an ordinary step: its sign disagrees with the teacher on "
                        "terminal outcomes (SAC is paid for the wrong thing)", self.version, " and ".join(wrong))
        return self.latest_weights

    def measure_teacher_agreement(self, pairs: int = 2000) -> float:
        """How often the ensemble-mean r̂ orders two of the newest ``agreement_segments`` segments (the
        newest policy's behaviour) as the scripted teacher's ground truth does (pairs the ground truth ties
        skipped). The held-out accuracy says whether r̂ fits its labels; this says whether it ranks what SAC
        does now, which the labels of early rounds may not cover. Stored in :attr:`teacher_agreement`
        (NaN before the first version or with fewer than 2 segments)."""
        n = self.cfg.agreement_segments
        with self._lock:
            pool = list(self.segments.pool)[-n:] if n > 0 and self.latest_weights is not None else []
        self.teacher_agreement = agreement.teacher_agreement(self.model, pool, self.cfg.teacher, self.version, pairs)
        return self.teacher_agreement

    def maybe_train(self, now: float | None = None) -> Message | None:
        now = time.monotonic() if now is None else now
        self.expire_due(now)  # on time, whether or not a source asks
        with self._lock:
            self.scheduler.start_deadline_if_due(now)
        if not self.labels:
            return None
        with self._lock:
            new = len(self.labels) - self._labels_at_train
            # The first model waits for its round to be answered (a model fit to its first two labels
            # misleads SAC for a whole round); after a restart with stored labels that is at once.
            first = self.latest_weights is None and not self.queries and not self.ready
            # ... but no longer than the round's deadline: a person who holds a query back, or labels slowly,
            # never holds up the learner (which waits for the first version) for more than round_deadline_s.
            late = self.scheduler.deadline_passed(now, new)
            if late:
                log.info("reward model: round %d deadline (%.0f s) passed with %d new labels and %d queries open; "
                         "training with what it has", self.rounds, self.cfg.round_deadline_s, new, self.live)
        return self.train() if new >= self.cfg.train_every_labels or first or late else None

    def stats(self) -> dict[str, float]:
        with self._lock:
            s = {
                "env_steps": float(self.env_steps), "segments": float(len(self.segments.pool)),
                "labels": float(len(self.labels)), "live_queries": float(self.live),
                "ready_queries": float(len(self.ready)), "expired_queries": float(len(self.expired)),
                "offered": float(self.offered), "rounds": float(self.rounds), "reward_version": float(self.version),
                "budget_left": float(self.budget_left()),
            }
            for key, value in (("holdout_accuracy", self.holdout_accuracy), ("train_accuracy", self.train_accuracy),
                               ("reward_loss", self.last_loss), ("arrival_value", self.arrival_value),
                               ("collision_value", self.collision_value),
                               ("teacher_agreement", self.teacher_agreement)):
                if value == value:
                    s[key] = value
            for reason, count in self.rejected.items():
                s[f"rejected_{reason}"] = float(count)
        s.update(agreement.people_status(self.people(), self.agreement_between_people()))
        return s
