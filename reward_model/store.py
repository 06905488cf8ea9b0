"""Durable label storage: SQLite in WAL mode with ``synchronous=FULL`` (every commit is fsync'ed).

A label is committed before the reward model acknowledges it, so an acknowledged
label survives a SIGKILL or power loss right after the ack. Each row holds the
two segments' reward features (float32, C order, no pickle) so a restarted
service retrains on every label without the segments it has long dropped.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA = """
CREATE TABLE IF NOT EXISTS labels (
    query_id TEXT PRIMARY KEY,
    source TEXT NOT NULL,
    label TEXT NOT NULL,
    created REAL NOT NULL,
    holdout INTEGER NOT NULL,
    length INTEGER NOT NULL,
    dim INTEGER NOT NULL,
    features0 BLOB NOT NULL,
    features1 BLOB NOT NULL,
    valid0 BLOB NOT NULL,
    valid1 BLOB NOT NULL,
    labeller TEXT NOT NULL DEFAULT '',
    truth TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS opinions (
    query_id TEXT NOT NULL,
    labeller TEXT NOT NULL,
    label TEXT NOT NULL,
    created REAL NOT NULL,
    PRIMARY KEY (query_id, labeller)
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS published (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    version INTEGER NOT NULL,
    frame BLOB NOT NULL,
    stats TEXT NOT NULL
);
"""


_COLUMNS = ("query_id, source, label, created, holdout, length, dim, features0, features1, valid0, valid1, "
            "labeller, truth")


@dataclass
class Label:
    query_id: str
    source: str
    label: str  # left | right | equal | skip
    holdout: bool
    features0: np.ndarray  # (L, F) float32
    features1: np.ndarray
    valid0: np.ndarray  # (L,) float32 in {0, 1}
    valid1: np.ndarray
    created: float = 0.0
    labeller: str = ""  # who answered: the source id, or ``person@source`` for a source serving several
    truth: str = ""  # the scripted teacher's ground-truth label of the pair (agreement, never trained on)

    @property
    def who(self) -> str:
        return self.labeller or self.source


class LabelStore:
    """Labels in ``path`` (SQLite); ``path=None`` keeps them in memory only (tests, serial runs)."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path is not None else None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(self.path) if self.path else ":memory:", check_same_thread=False,
                                   isolation_level=None)
        self._lock = threading.Lock()
        with self._lock:
            if self.path is not None:
                self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(SCHEMA)
            have = {row[1] for row in self._db.execute("PRAGMA table_info(labels)")}
            for column in ("labeller", "truth"):  # a store written before these columns: add them
                if column not in have:
                    self._db.execute(f"ALTER TABLE labels ADD COLUMN {column} TEXT NOT NULL DEFAULT ''")

    def add(self, label: Label) -> bool:
        """Durably insert ``label``; False if its query id is already stored (nothing written)."""
        f0 = np.ascontiguousarray(label.features0, dtype="<f4")
        f1 = np.ascontiguousarray(label.features1, dtype="<f4")
        row = (label.query_id, label.source, label.label, label.created or time.time(), int(label.holdout),
               f0.shape[0], f0.shape[1], f0.tobytes(), f1.tobytes(),
               np.ascontiguousarray(label.valid0, dtype="<f4").tobytes(),
               np.ascontiguousarray(label.valid1, dtype="<f4").tobytes(), label.labeller, label.truth)
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.execute(f"INSERT INTO labels ({_COLUMNS}) VALUES ({','.join('?' * len(row))})", row)
                self._db.execute("COMMIT")
            except sqlite3.IntegrityError:
                self._db.execute("ROLLBACK")
                return False
        return True

    def labels(self) -> list[Label]:
        with self._lock:
            rows = self._db.execute(f"SELECT {_COLUMNS} FROM labels ORDER BY created, query_id").fetchall()
        out = []
        for qid, source, label, created, holdout, length, dim, f0, f1, v0, v1, labeller, truth in rows:
            out.append(Label(qid, source, label, bool(holdout), np.frombuffer(f0, "<f4").reshape(length, dim),
                             np.frombuffer(f1, "<f4").reshape(length, dim), np.frombuffer(v0, "<f4"),
                             np.frombuffer(v1, "<f4"), created, labeller, truth))
        return out

    def add_opinion(self, query_id: str, labeller: str, label: str) -> bool:
        """Durably keep another person's label of an already labelled query (agreement between people; never
        trained on); False if this person already gave one."""
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._db.execute("INSERT INTO opinions VALUES (?,?,?,?)", (query_id, labeller, label, time.time()))
                self._db.execute("COMMIT")
            except sqlite3.IntegrityError:
                self._db.execute("ROLLBACK")
                return False
        return True

    def opinions(self) -> list[tuple[str, str, str]]:
        """(query id, labeller, label) of every second opinion."""
        with self._lock:
            return [tuple(r) for r in self._db.execute("SELECT query_id, labeller, label FROM opinions "
                                                        "ORDER BY created")]

    def query_ids(self) -> set[str]:
        with self._lock:
            return {r[0] for r in self._db.execute("SELECT query_id FROM labels")}

    def count(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0])

    def get_meta(self, key: str, default: str | None = None) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return row[0] if row else default

    def set_meta(self, key: str, value: str) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (key, value))

    def save_published(self, version: int, frame: bytes, stats: str) -> None:
        """Durably keep the newest published reward version: its encoded ``weights`` frame and stats (JSON),
        with the version counter, in one transaction (a restarted service publishes it at once)."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("INSERT OR REPLACE INTO published VALUES (1, ?, ?, ?)", (version, frame, stats))
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('version', ?)", (str(version),))
            self._db.execute("COMMIT")

    def published(self) -> tuple[int, bytes, str] | None:
        """(version, frame, stats JSON) of the newest published reward version, or None."""
        with self._lock:
            row = self._db.execute("SELECT version, frame, stats FROM published WHERE id = 1").fetchone()
        return (int(row[0]), bytes(row[1]), str(row[2])) if row else None

    def checkpoint(self) -> None:
        """Fold the write-ahead log into the database file (everything in it is committed already)."""
        if self.path is not None:
            with self._lock:
                self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def close(self) -> None:
        with self._lock:
            self._db.close()
