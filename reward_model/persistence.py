"""What the reward model commits to its :class:`~reward_model.store.LabelStore` and gets back after a restart.

:class:`LabelBook` holds the labels (the first label of a query, trained on) and second
opinions (another person's label of the same query, compared, never trained on), in
memory and on disk: a label is in the store before the service acknowledges it.
:class:`PublishedFigures` is what the store keeps beside a published version's frame,
so a restarted service serves that version, with its figures, before any retraining.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from reward_model.store import Label, LabelStore


class LabelBook:
    """Committed labels and second opinions, and who labelled each query first (see the module docstring)."""

    def __init__(self, store: LabelStore) -> None:
        self.store = store
        self.labels: list[Label] = []
        self.answered: set[str] = set()  # query ids with a first label (stored, or refused as already stored)
        self.first_who: dict[str, str] = {}  # query id -> who labelled it first (second opinions come from others)
        self.opinions: list[tuple[str, str, str]] = []  # (query id, who, label) of second opinions

    def reload(self, features: int) -> bool:
        """Read the store's labels and opinions into this empty book; False if it holds no labels. Raises
        ValueError for labels whose reward features are not ``features`` wide (another navistar's layout)."""
        labels = self.store.labels()
        stale = [lab for lab in labels if lab.features0.shape[-1] != features]
        if stale:
            raise ValueError(f"label store {self.store.path}: {len(stale)} labels hold reward features of "
                             f"another layout (e.g. query {stale[0].query_id}: {stale[0].features0.shape[-1]} "
                             f"features, this model reads {features}); they were written by another "
                             "version of navistar")
        self.labels, self.answered = labels, self.store.query_ids()
        self.first_who = {lab.query_id: lab.who for lab in labels}
        self.opinions = self.store.opinions()
        return bool(labels)

    def add(self, record: Label, who: str) -> bool:
        """Commit a query's first label (durable before the ack); False if the store already holds one."""
        stored = self.store.add(record)
        self.answered.add(record.query_id)
        if not stored:
            return False
        self.first_who[record.query_id] = who
        self.labels.append(record)
        return True

    def opinions_of(self, query_id: str) -> int:
        return sum(1 for q, _, _ in self.opinions if q == query_id)

    def add_opinion(self, query_id: str, who: str, label: str) -> bool:
        """Commit a second opinion; False if ``who`` already gave one on this query."""
        if not self.store.add_opinion(query_id, who, label):
            return False
        self.opinions.append((query_id, who, label))
        return True


@dataclass(frozen=True)
class PublishedFigures:
    """A published version's figures, stored with its frame (``stats`` of the store's ``published`` row)."""

    labels: int  # labels it was trained on
    holdout_accuracy: float
    arrival_value: float
    collision_value: float

    def to_json(self) -> str:
        return json.dumps({"labels": self.labels, "holdout_accuracy": self.holdout_accuracy,
                           "arrival_value": self.arrival_value, "collision_value": self.collision_value})

    @classmethod
    def from_values(cls, values: dict) -> PublishedFigures:
        """From the stored row's ``json.loads``-ed text (which raises ValueError for a damaged row)."""
        return cls(int(values.get("labels", 0)), float(values.get("holdout_accuracy", float("nan"))),
                   float(values.get("arrival_value", float("nan"))), float(values.get("collision_value", float("nan"))))
