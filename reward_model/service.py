"""The reward model's logic, free of any transport (the Zenoh server and the serial loop both drive it).

Life of a query: a feedback round (every ``round_every_steps`` env steps, after
``first_round_steps``, while the label budget lasts) picks segment pairs from
the pool (:mod:`reward_model.selection`) and queues them as *ready* queries.
A source asking for work (:meth:`RewardModel.next_query`) gets the oldest ready
query; it is *out* until answered. An out query not answered within
``query_timeout_s`` goes back to ready (re-offered, possibly to another
source); after ``max_offers`` offers it *expires*. Deadlines are checked on every
pass of the service loop, not only when a source asks. Nothing here ever waits
for a source: a round short of labels ``round_deadline_s`` after it was queued
trains with what it has (the first reward version too, which the learner waits for).

Labels (:meth:`RewardModel.submit_label`) are checked (malformed, forged, unknown,
expired, duplicate query ids are rejected with that reason; a label whose
``source_id`` is not the sender the key names is ``key``), committed to the
:class:`~reward_model.store.LabelStore` and only then acknowledged. Every
``train_every_labels`` new labels the ensemble is trained with eq. 19
(:meth:`RewardModel.train`), its held-out label accuracy measured, and a new
reward version produced as a ``weights`` message.
"""

from __future__ import annotations

import json
import logging
import secrets
import threading
import time
import zlib
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from networks.reward import LABEL_TARGETS, RewardEnsemble, bradley_terry_loss, feature_dim
from protocol.codec import Message, ProtocolError, decode, encode
from protocol.messages import label_ack_message, preference_query_message, weights_message
from reward_model.config import RewardModelConfig
from reward_model.segments import Segment, SegmentBuilder
from reward_model.selection import select_pairs
from reward_model.store import Label, LabelStore
from reward_model.teacher import segment_returns

OPINIONS_PER_QUERY = 4  # second opinions kept per labelled query (by other labellers than its first)
PEOPLE_IN_STATUS = 16  # per-labeller figures in the status message, for the first this many labellers

log = logging.getLogger("navistar.reward_model")


@dataclass
class Query:
    id: str
    left: Segment
    right: Segment
    offers: int = 0
    deadline: float = 0.0
    out: bool = False


def is_holdout(query_id: str, fraction: float) -> bool:
    """Deterministic held-out split by query id (stable across restarts)."""
    return fraction > 0 and (zlib.crc32(query_id.encode()) % 10_000) < fraction * 10_000


class RewardModel:
    """Segments, queries, labels, the ensemble and its versions (see the module docstring)."""

    def __init__(self, cfg: RewardModelConfig, num_agents: int, time_step: float,
                 store: LabelStore | None = None) -> None:
        self.cfg = cfg
        self.num_agents, self.time_step = num_agents, time_step
        self.store = store or LabelStore(None)
        torch.manual_seed(cfg.seed)
        self.model = RewardEnsemble(feature_dim(num_agents), cfg.members, cfg.hidden, cfg.output_scale)
        outcome = [self.model.outcome]
        mlps = [p for name, p in self.model.named_parameters() if name != "outcome"]
        self.optim = torch.optim.Adam([{"params": mlps}, {"params": outcome, "lr": cfg.outcome_lr}], lr=cfg.lr)
        self.segments = SegmentBuilder(cfg.segment_length, cfg.max_segments)
        self.rng = np.random.default_rng(cfg.seed + 17)
        self._lock = threading.RLock()
        self._nonce = secrets.token_hex(4)
        self._counter = 0
        self.queries: dict[str, Query] = {}
        self.ready: deque[str] = deque()
        self.expired: set[str] = set()
        self.answered: set[str] = set()
        self.labels: list[Label] = []
        self.version = 0
        self.env_steps = 0
        self.rounds = 0
        self._next_round_at = cfg.first_round_due  # PEBBLE: explore first
        self._labels_at_train = 0
        self._run_steps_seen = False
        self.rejected: dict[str, int] = {}
        self.holdout_accuracy = float("nan")
        self.train_accuracy = float("nan")
        self.last_loss = float("nan")
        self.arrival_value = self.collision_value = float("nan")
        self.teacher_agreement = float("nan")
        self.latest_weights: Message | None = None
        self.offered = 0
        self._round_deadline: float | None = None  # monotonic s: the open round trains with what it has then
        self._round_due_step: int | None = None  # env step the open round was due at (its deadline starts there)
        self._first_who: dict[str, str] = {}  # query id -> who labelled it first (second opinions come from others)
        self.opinions: list[tuple[str, str, str]] = []  # (query id, who, label) of second opinions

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
            labels = self.store.labels()
            stale = [lab for lab in labels if lab.features0.shape[-1] != self.model.in_dim]
            if stale:
                raise ValueError(f"label store {self.store.path}: {len(stale)} labels hold reward features of "
                                 f"another layout (e.g. query {stale[0].query_id}: {stale[0].features0.shape[-1]} "
                                 f"features, this model reads {self.model.in_dim}); they were written by another "
                                 "version of navistar")
            self.labels, self.answered = labels, self.store.query_ids()
            self._first_who = {lab.query_id: lab.who for lab in labels}
            self.opinions = self.store.opinions()
            self.version = int(self.store.get_meta("version", "0"))
            if labels:
                self._next_round_at = self.cfg.round_every_steps
        self._restore_published()
        if labels:
            log.info("reward model: reloaded %d labels, version %d", len(labels), self.version)
        return bool(labels) or self.version > 0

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
        self.latest_weights, self.version = message, version
        self._labels_at_train = int(values.get("labels", 0))
        self.holdout_accuracy = float(values.get("holdout_accuracy", float("nan")))
        self.arrival_value = float(values.get("arrival_value", float("nan")))
        self.collision_value = float(values.get("collision_value", float("nan")))
        log.info("reward model: serving the stored version %d at once (trained on %d labels)", version,
                 self._labels_at_train)

    # ------------------------------------------------------------- experience
    def add_transitions(self, arrays: Mapping[str, np.ndarray], actor_id: str) -> int:
        """Feed one ``transitions`` message's arrays; returns the segments it completed."""
        with self._lock:
            made = self.segments.add(arrays, actor_id)
            self.env_steps += len(np.asarray(arrays["step"]))
            return len(made)

    def observe_run_steps(self, env_steps: int) -> None:
        """The run's env-step count from elsewhere (the replay's inserts): rounds follow the run, not only
        the part of the stream this service happened to receive."""
        with self._lock:
            if not self._run_steps_seen and self.labels:  # restarted with labels: the usual pace from here on
                self._next_round_at += max(int(env_steps) - self.env_steps, 0)
            self._run_steps_seen = True
            self.env_steps = max(self.env_steps, int(env_steps))

    # ---------------------------------------------------------------- queries
    @property
    def live(self) -> int:
        return len(self.queries)

    def budget_left(self) -> int:
        return max(self.cfg.max_feedback - len(self.labels) - self.live, 0)

    def maybe_start_round(self, now: float | None = None) -> int:
        """Queue a feedback round if it is due; returns the queries added."""
        cfg = self.cfg
        now = time.monotonic() if now is None else now
        with self._lock:
            if self.env_steps < self._next_round_at - cfg.round_lead_steps or len(self.segments.pool) < 2:
                return 0
            n = min(cfg.queries_per_round - self.live, self.budget_left())
            due = self._next_round_at
            self._next_round_at = self.env_steps + cfg.round_every_steps
            if n <= 0:
                return 0
            pool = list(self.segments.pool)
        features = torch.stack([s.features for s in pool])
        valid = torch.stack([s.valid for s in pool])
        mode = cfg.selection if (self.rounds > 0 or self.labels) else "uniform"  # B-Pref: first round uniform
        pairs = select_pairs(mode, n, self.model if mode != "uniform" else None, features, valid, self.rng,
                             cfg.large_batch)
        with self._lock:
            for i, j in pairs:
                self._counter += 1
                qid = f"q{self._nonce}-{self._counter}"
                self.queries[qid] = Query(qid, pool[int(i)], pool[int(j)])
                self.ready.append(qid)
            self.rounds += 1
            # The deadline runs from the step the round is due (the learner waits from there), not from a
            # round_lead_steps head start.
            self._round_due_step = due
            self._round_deadline = now + cfg.round_deadline_s if self.env_steps >= due else None
            if self._round_deadline is not None:
                self._round_due_step = None
        return len(pairs)

    def add_query(self, left: Segment, right: Segment) -> str:
        """Queue one explicit pair (tests, benches); returns its id."""
        with self._lock:
            self._counter += 1
            qid = f"q{self._nonce}-{self._counter}"
            self.queries[qid] = Query(qid, left, right)
            self.ready.append(qid)
            return qid

    def expire_due(self, now: float | None = None) -> None:
        """Re-offer or expire every out query past its deadline (the service loop calls this every pass)."""
        with self._lock:
            self._expire_due(time.monotonic() if now is None else now)

    def _expire_due(self, now: float) -> None:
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

    def next_query(self, source_id: str, now: float | None = None) -> Message:
        """A ``preference_query`` for ``source_id``, or a ``no_query`` saying why not."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self._expire_due(now)
            while self.ready:
                q = self.queries.get(self.ready.popleft())
                if q is None or q.out:
                    continue
                q.offers += 1
                q.out = True
                q.deadline = now + self.cfg.query_timeout_s
                self.offered += 1
                return preference_query_message(q.id, q.offers, self.cfg.query_timeout_s, self.time_step,
                                                len(self.labels), self.cfg.max_feedback, q.left.arrays,
                                                q.right.arrays)
            reason = "budget spent" if self.budget_left() == 0 and not self.queries else "no query ready"
            return Message("no_query", {"reason": reason, "retry_after": 0.5})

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
            if qid in self.answered:
                first = self._first_who.get(qid)
                if first is None or first == who:
                    return self._reject(qid, "duplicate", "this query was already labelled")
                if sum(1 for q, _, _ in self.opinions if q == qid) >= OPINIONS_PER_QUERY:
                    return self._reject(qid, "duplicate", f"this query already has {OPINIONS_PER_QUERY} second "
                                                          "opinions")
                if not self.store.add_opinion(qid, who, label):
                    return self._reject(qid, "duplicate", "this query was already labelled by this labeller")
                self.opinions.append((qid, who, label))
                return label_ack_message(qid, True, "second_opinion", f"stored as {who}'s second opinion (the first "
                                         f"label, by {first}, is the one trained on)", len(self.labels))
            if qid in self.expired:
                return self._reject(qid, "expired", "the query expired after its last offer")
            q = self.queries.get(qid)
            if q is None:
                return self._reject(qid, "unknown", "no such query (never issued, or issued before a restart)")
            record = Label(qid, source, label, is_holdout(qid, self.cfg.holdout_fraction),
                           q.left.features.numpy(), q.right.features.numpy(), q.left.valid.numpy(),
                           q.right.valid.numpy(), time.time(), who if labeller else "", self._truth(q))
            if not self.store.add(record):  # durable before the ack
                self.answered.add(qid)
                return self._reject(qid, "duplicate", "this query was already labelled")
            self.answered.add(qid)
            self._first_who[qid] = who
            del self.queries[qid]
            self.labels.append(record)
            return label_ack_message(qid, True, "ok", f"stored from {who}", len(self.labels))

    def _truth(self, q: Query) -> str:
        """The scripted teacher's noiseless label of ``q`` (its ground-truth returns): what people's labels are
        compared with (``teacher_agreement/<who>`` in the status)."""
        r = segment_returns({k: np.stack([q.left.arrays[k], q.right.arrays[k]]) for k in self._TEACHER_KEYS},
                            self.cfg.teacher)
        return "equal" if r[0] == r[1] else ("right" if r[1] > r[0] else "left")

    def people(self) -> dict[str, dict[str, float]]:
        """Per labeller: ``labels`` stored (first labels), ``opinions`` (second opinions), ``teacher_agreement``
        (share of their left/right labels the ground truth decides the same way) and ``agreement`` (share of
        the shared queries, labelled by them and someone else, where both said the same; left/right only)."""
        with self._lock:
            firsts = {lab.query_id: (lab.who, lab.label, lab.truth) for lab in self.labels}
            opinions = list(self.opinions)
        out: dict[str, dict[str, float]] = {}
        truth_hits: dict[str, list[bool]] = {}
        for who, label, truth in firsts.values():
            out.setdefault(who, {"labels": 0.0, "opinions": 0.0})["labels"] += 1
            if label in ("left", "right") and truth in ("left", "right"):
                truth_hits.setdefault(who, []).append(label == truth)
        shared: dict[str, list[bool]] = {}
        for qid, who, label in opinions:
            out.setdefault(who, {"labels": 0.0, "opinions": 0.0})["opinions"] += 1
            first = firsts.get(qid)
            if first is None or label not in ("left", "right") or first[1] not in ("left", "right"):
                continue
            same = label == first[1]
            shared.setdefault(who, []).append(same)
            shared.setdefault(first[0], []).append(same)
            if first[2] in ("left", "right"):
                truth_hits.setdefault(who, []).append(label == first[2])
        for who, hits in truth_hits.items():
            out[who]["teacher_agreement"] = float(np.mean(hits))
        for who, hits in shared.items():
            out[who]["agreement"] = float(np.mean(hits))
            out[who]["shared"] = float(len(hits))
        return out

    def agreement_between_people(self) -> tuple[float, int]:
        """(share of agreeing pairs, pairs) over second opinions whose first label and the opinion are both
        left/right; NaN with none."""
        with self._lock:
            firsts = {lab.query_id: lab.label for lab in self.labels}
            pairs = [(firsts.get(q), label) for q, _, label in self.opinions]
        pairs = [(a, b) for a, b in pairs if a in ("left", "right") and b in ("left", "right")]
        return (float(np.mean([a == b for a, b in pairs])) if pairs else float("nan")), len(pairs)

    # --------------------------------------------------------------- training
    def _dataset(self, holdout: bool) -> tuple[torch.Tensor, ...] | None:
        rows = [lab for lab in self.labels if lab.label != "skip" and lab.holdout == holdout]
        if not rows:
            return None
        f = torch.from_numpy(np.stack([np.stack([r.features0, r.features1]) for r in rows]).astype(np.float32))
        v = torch.from_numpy(np.stack([np.stack([r.valid0, r.valid1]) for r in rows]).astype(np.float32))
        w = torch.tensor([LABEL_TARGETS[r.label] for r in rows], dtype=torch.float32)
        return f, v, w

    @torch.no_grad()
    def accuracy(self, f: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> float:
        """Share of non-equal labels whose preferred segment the ensemble-mean reward also prefers."""
        n = len(f)
        ret = self.model.segment_returns(f.flatten(0, 1), v.flatten(0, 1)).mean(0).reshape(n, 2)
        decided = w[:, 0] != w[:, 1]
        if not decided.any():
            return float("nan")
        agree = (ret[:, 1] > ret[:, 0]) == (w[:, 1] > w[:, 0])
        return float(agree[decided].float().mean())

    def train(self) -> Message | None:
        """One training round on all labels (eq. 19); returns the new version's ``weights`` message."""
        cfg = self.cfg
        with self._lock:
            self._labels_at_train = len(self.labels)
            train = self._dataset(holdout=False)
            held = self._dataset(holdout=True)
        if train is None:
            return None
        f, v, w = train
        n = len(f)
        self.model.train()
        decided = w[:, 0] != w[:, 1]
        for _ in range(cfg.train_epochs):
            perms = [torch.from_numpy(self.rng.permutation(n)) for _ in range(self.model.num_members)]
            losses, correct, counted, prior_penalty = [], 0.0, 0, 0.0
            for start in range(0, n, cfg.reward_batch):
                loss = 0.0
                for m in range(self.model.num_members):
                    idx = perms[m][start:start + cfg.reward_batch]
                    if cfg.outcome_prior:
                        r, prior = self.model.centred_returns_with_outcome_prior(
                            m, f[idx].flatten(0, 1), v[idx].flatten(0, 1), cfg.outcome_prior_margin)
                        loss = loss + prior
                        prior_penalty += float(prior.detach())
                    else:
                        r = self.model.centred_member_returns(m, f[idx].flatten(0, 1), v[idx].flatten(0, 1))
                    r = r.reshape(-1, 2)
                    loss = loss + bradley_terry_loss(r[:, 0], r[:, 1], w[idx])
                    with torch.no_grad():  # B-Pref: training accuracy from the batches themselves
                        d = decided[idx]
                        correct += float(((r[:, 1] > r[:, 0]) == (w[idx, 1] > w[idx, 0]))[d].sum())
                        counted += int(d.sum())
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                self.optim.step()
                losses.append(loss.item() / self.model.num_members)
            self.last_loss = float(np.mean(losses))
            self.train_accuracy = correct / counted if counted else float("nan")
            if self.train_accuracy > cfg.early_stop_accuracy and prior_penalty == 0.0:
                break
        self.model.eval()
        segments = [f] if held is None else [f, held[0]]
        masks = [v] if held is None else [v, held[1]]
        self.model.fit_statistics(torch.cat(segments).flatten(0, 1), torch.cat(masks).flatten(0, 1))
        if cfg.outcome_prior:  # the guarantee, on all labelled steps (the hinge above saw batches)
            self.model.project_outcomes(cfg.outcome_prior_margin)
        self.holdout_accuracy = self.accuracy(*held) if held is not None else float("nan")
        with torch.no_grad():  # what SAC will get for an arrival / a collision, in std of an ordinary step
            values = (self.model.outcome.mean(0) - self.model.baseline.mean()) / self.model.scale
        self.arrival_value, self.collision_value = (float(v) for v in values)
        with self._lock:
            self.version += 1
            self.latest_weights = weights_message("reward", self.version, self.model.numpy_parameters())
            stats = {"labels": self._labels_at_train, "holdout_accuracy": self.holdout_accuracy,
                     "arrival_value": self.arrival_value, "collision_value": self.collision_value}
            self.store.save_published(self.version, encode(self.latest_weights), json.dumps(stats))
        self.measure_teacher_agreement()
        log.info("reward model v%d: %d labels, loss %.3f, train acc %.3f, held-out acc %.3f, arrival %+.1f, "
                 "collision %+.1f (std of a step), teacher agreement %.3f", self.version, len(self.labels),
                 self.last_loss, self.train_accuracy, self.holdout_accuracy, self.arrival_value,
                 self.collision_value, self.teacher_agreement)
        wrong = [text for text, bad in ((f"arriving {self.arrival_value:+.1f}", self.arrival_value <= 0),
                                        (f"colliding {self.collision_value:+.1f}", self.collision_value >= 0)) if bad]
        if wrong:
            log.warning("reward model v%d pays %s std of an ordinary step: its sign disagrees with the teacher on "
                        "terminal outcomes (SAC is paid for the wrong thing)", self.version, " and ".join(wrong))
        return self.latest_weights

    _TEACHER_KEYS = ("robot", "next_robot", "next_agents", "next_visible", "valid", "terminated")

    @torch.no_grad()
    def measure_teacher_agreement(self, pairs: int = 2000) -> float:
        """How often the ensemble-mean r̂ orders two of the newest ``agreement_segments`` segments (the
        newest policy's behaviour) as the scripted teacher's ground truth does (pairs the ground truth ties
        skipped). The held-out accuracy says whether r̂ fits its labels; this says whether it ranks what SAC
        does now, which the labels of early rounds may not cover. Stored in :attr:`teacher_agreement`
        (NaN before the first version or with fewer than 2 segments)."""
        n = self.cfg.agreement_segments
        with self._lock:
            pool = list(self.segments.pool)[-n:] if n > 0 and self.latest_weights is not None else []
        self.teacher_agreement = float("nan")
        if len(pool) < 2:
            return self.teacher_agreement
        truth = segment_returns({k: np.stack([s.arrays[k] for s in pool]) for k in self._TEACHER_KEYS},
                                self.cfg.teacher)
        predicted = self.model.segment_returns(torch.stack([s.features for s in pool]),
                                               torch.stack([s.valid for s in pool])).mean(0).numpy()
        i, j = np.random.default_rng(self.version).integers(0, len(pool), (2, pairs))
        decided = truth[i] != truth[j]  # also drops i == j
        if not decided.any():
            return self.teacher_agreement
        agree = (predicted[i] > predicted[j]) == (truth[i] > truth[j])
        self.teacher_agreement = float(agree[decided].mean())
        return self.teacher_agreement

    def maybe_train(self, now: float | None = None) -> Message | None:
        now = time.monotonic() if now is None else now
        self.expire_due(now)  # on time, whether or not a source asks
        with self._lock:
            if self._round_deadline is None and self._round_due_step is not None and \
                    self.env_steps >= self._round_due_step:
                self._round_deadline = now + self.cfg.round_deadline_s  # a round queued ahead reached its step
                self._round_due_step = None
        if not self.labels:
            return None
        with self._lock:
            new = len(self.labels) - self._labels_at_train
            # The first model waits for its round to be answered (a model fit to its first two labels
            # misleads SAC for a whole round); after a restart with stored labels that is at once.
            first = self.latest_weights is None and not self.queries and not self.ready
            # ... but no longer than the round's deadline: a person who holds a query back, or labels slowly,
            # never holds up the learner (which waits for the first version) for more than round_deadline_s.
            late = self._round_deadline is not None and now >= self._round_deadline and new > 0
            if late:
                self._round_deadline = None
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
        people = self.people()
        s["labellers"] = float(len(people))
        for who, figures in list(people.items())[:PEOPLE_IN_STATUS]:
            for name, value in figures.items():
                s[f"{name}/{who}"[:64]] = value
        agreement, pairs = self.agreement_between_people()
        s["shared_queries"] = float(pairs)
        if pairs:
            s["people_agreement"] = agreement
        return s
