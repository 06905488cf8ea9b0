"""The replay store: a bounded TorchRL buffer on memory-mapped storage with a sample/insert rate limit.

Pure logic, no transport: :class:`replay.server.ReplayServer` wires it to Zenoh
and the serial runner calls it directly. Transitions are kept exactly as the
``transitions`` message carries them (one flat key per protocol array), so a
sample reply is the same schema the actors sent.

Rate limit (after Reverb's SampleToInsertRatio): a request for ``n`` samples is
granted only when the buffer holds ``min_size_to_sample`` transitions and
``samples + n <= samples_per_insert * inserts + error_buffer``. The learner is
told to retry shortly otherwise, so it cannot overfit a stalled stream, and
never starves once actors produce.

Persistence: the storage lives in memory-mapped files under ``directory``;
:meth:`save` writes a small JSON state (size, cursor, counters) atomically, and
:meth:`restore` on a new store in the same directory reloads the transitions
(the store is a :class:`runtime.interfaces.Saveable`).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

from protocol.codec import Message
from protocol.schemas import MAX_ACKED, MAX_ACKED_ID, TRANSITION_ARRAYS
from runtime.config import Config, doc
from runtime.files import atomic_write_text

log = logging.getLogger("navistar.replay")
STATE_FILE = "state.json"


@dataclass(frozen=True)
class ReplayConfig(Config):
    """Replay service settings."""

    capacity: int = field(default=200_000, metadata=doc("maximum transitions kept (oldest overwritten)"))
    min_size_to_sample: int = field(default=1_000, metadata=doc("transitions needed before any sample is served"))
    samples_per_insert: float = field(
        default=256.0,
        metadata=doc("max sampled transitions per inserted one (256 = 1 update/step at batch 256); 0 = off"),
    )
    error_buffer: float = field(
        default=25_600.0, metadata=doc("slack (transitions) around the samples_per_insert ratio")
    )
    snapshot_interval_s: float = field(
        default=60.0, metadata=doc("seconds between persisted snapshots (0 = only at exit)")
    )
    memory_mapped: bool = field(default=True, metadata=doc("keep the buffer in memory-mapped files (persistable)"))

    def validate(self) -> None:
        self._require(self.capacity > 0, "capacity", "must be > 0")
        self._require(0 < self.min_size_to_sample <= self.capacity, "min_size_to_sample", "must be in (0, capacity]")
        self._require(self.samples_per_insert >= 0, "samples_per_insert", "must be >= 0")
        self._require(self.error_buffer >= 0, "error_buffer", "must be >= 0")
        self._require(self.snapshot_interval_s >= 0, "snapshot_interval_s", "must be >= 0")


class ReplayStore:
    """Thread-safe insert/sample over a TorchRL ReplayBuffer; see module docstring."""

    def __init__(self, config: ReplayConfig, directory: str | Path | None = None, seed: int = 0,
                 transition_bytes: int | None = None) -> None:
        """``transition_bytes`` (protocol.schemas.transition_bytes of the run's shapes): with memory-mapped
        storage, the free space for the whole capacity is checked now and reserved at the first insert, so a
        full disk is an error naming the numbers instead of a SIGBUS when a page cannot be backed."""
        self.config = config
        self.directory = Path(directory) if directory is not None else None
        self.transition_bytes = transition_bytes
        self._reserved = False
        self.inserts = 0
        self.episodes = 0  # episodes whose last transition was inserted (terminated or truncated)
        self.samples = 0
        self.refusals = 0
        # Per actor, the seq of its newest stored message (and when): in the status as acked/<actor_id>, so each
        # actor can tell what it sent that is not stored yet (runtime.transport.ZenohReplayPace).
        self.acked: dict[str, tuple[int, float]] = {}
        # What the status acknowledges: with a snapshot, the acked seqs as of the newest one (what a kill cannot
        # take back: an actor keeps every message until then, and resends those after it to a restarted replay).
        self.durable_acked: dict[str, int] = {}
        # Per actor, the sent_at of its recently stored messages by seq: a resent copy of one is dropped.
        self._recent: dict[str, dict[int, float]] = {}
        # Messages an actor numbered but that have not arrived (a seq skipped: sent while this replay was down, or
        # stored after its last snapshot and lost with it), each with its transitions (estimated as the message
        # that showed the gap); a resent one fills its gap. All of it persists, so a restart sees the gaps.
        self._missing: dict[str, dict[int, int]] = {}
        self.missed_messages = 0
        self.missed_transitions = 0
        self.recovered_messages = 0  # missing messages an actor resent
        self.duplicates = 0  # resent messages that were stored already (dropped)
        self._lock = threading.Lock()
        self._generator = torch.Generator().manual_seed(seed)
        self._started = time.monotonic()
        previous = self._previous_state()
        # A new generation of files: restore() copies the previous one's transitions in before removing it.
        self._generation = (previous["generation"] + 1) if previous else 0
        self.buffer = ReplayBuffer(storage=self._make_storage(), batch_size=1)
        # On-policy reads (recent()): insert number k sits at storage position (k - _offset) % capacity, and
        # its policy_version is kept here too, so a scan for fresh transitions reads 8 bytes per transition.
        self._offset = 0
        self._versions = np.zeros(config.capacity, np.int64)

    # ---------------------------------------------------------------- storage
    def _generation_dir(self, generation: int) -> Path:
        assert self.directory is not None
        return self.directory / f"storage-{generation}"

    def _make_storage(self):
        if self.config.memory_mapped and self.directory is not None:
            path = self._generation_dir(self._generation)
            shutil.rmtree(path, ignore_errors=True)
            self._check_free_space()
            return LazyMemmapStorage(self.config.capacity, scratch_dir=str(path))
        return LazyTensorStorage(self.config.capacity)

    def _needed_bytes(self) -> int:
        return self.config.capacity * (self.transition_bytes or 0)

    def _check_free_space(self) -> None:
        if not self.transition_bytes or self.directory is None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        free = shutil.disk_usage(self.directory).free
        if self._needed_bytes() > free:
            raise OSError(errno.ENOSPC, f"replay: {self.config.capacity:,} transitions need "
                                        f"{self._needed_bytes() / 2**20:,.0f} MiB of memory-mapped storage in "
                                        f"{self.directory} but only {free / 2**20:,.0f} MiB are free; lower "
                                        "learner.replay_capacity or free space")

    def _reserve_storage(self) -> None:
        """Allocate the memory-mapped files' blocks now (posix_fallocate): later writes cannot hit a full disk."""
        self._reserved = True
        if not self.transition_bytes or not self.config.memory_mapped or self.directory is None:
            return
        for file in self._generation_dir(self._generation).rglob("*.memmap"):
            fd = os.open(file, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, file.stat().st_size)
            except OSError as err:
                raise OSError(err.errno, f"replay: cannot reserve {file.stat().st_size / 2**20:,.1f} MiB for "
                                         f"{file} ({err.strerror}); lower learner.replay_capacity or free space"
                              ) from err
            finally:
                os.close(fd)

    def _previous_state(self) -> dict | None:
        if self.directory is None or not (self.directory / STATE_FILE).exists():
            return None
        try:
            state = json.loads((self.directory / STATE_FILE).read_text())
            if not isinstance(state, dict) or not {"generation", "size", "cursor", "inserts", "samples"} <= set(state):
                raise ValueError("missing keys")
            return state
        except (OSError, ValueError) as err:
            log.warning("ignoring unreadable replay state %s (%s)", self.directory / STATE_FILE, err)
            return None

    def restore(self) -> bool:
        """Reload the transitions and counters the folder's previous store saved (False: none, or this store
        has restored or saved already, which made the folder's state its own)."""
        state = self._previous_state()
        if state is None or state["generation"] >= self._generation:
            return False
        self._reload(state)
        return True

    def _reload(self, state: dict) -> None:
        old_dir = self._generation_dir(state["generation"])
        size, cursor = int(state["size"]), int(state["cursor"])
        if size > 0:
            old = TensorDict.load_memmap(str(old_dir))
            # Oldest first, so the ring buffer keeps the same eviction order.
            order = (np.r_[cursor:size, 0:cursor] if size == old.batch_size[0] else np.arange(size))
            keep = order[-self.config.capacity:]
            kept = old[torch.as_tensor(keep)].clone()
            self.buffer.extend(kept)
            self._versions[:len(keep)] = kept["policy_version"].numpy()
        self.inserts, self.samples = int(state["inserts"]), int(state["samples"])
        self._offset = self.inserts - len(self.buffer)  # the reloaded transitions fill positions 0..size-1
        self.episodes = int(state.get("episodes", 0))  # a state file from before episodes were counted: 0
        # What each actor had stored by the snapshot: the next message it sends shows what went missing since.
        acked, missing = state.get("acked", {}), state.get("missing", {})
        if isinstance(acked, dict) and isinstance(missing, dict):
            self.acked = {str(a): (int(seq), time.monotonic()) for a, seq in acked.items() if isinstance(seq, int)}
            self._missing = {str(a): {int(seq): int(n) for seq, n in gaps.items()} for a, gaps in missing.items()
                             if isinstance(gaps, dict)}
        self.missed_messages = int(state.get("missed_messages", 0))
        self.missed_transitions = int(state.get("missed_transitions", 0))
        log.info("replay reloaded %d transitions from %s", len(self.buffer), old_dir)
        self.save()
        shutil.rmtree(old_dir, ignore_errors=True)

    def save(self) -> None:
        """Persist size/cursor/counters atomically (the data itself is already in the memmap files)."""
        if self.directory is None or not self.config.memory_mapped:
            return
        with self._lock:
            state = {
                "generation": self._generation, "size": len(self.buffer),
                "cursor": int(self.buffer.writer.state_dict()["_cursor"]) if len(self.buffer) else 0,
                "inserts": self.inserts, "samples": self.samples, "episodes": self.episodes,
                "acked": {a: seq for a, (seq, _) in self.acked.items()},
                "missing": {a: {str(seq): n for seq, n in gaps.items()} for a, gaps in self._missing.items() if gaps},
                "missed_messages": self.missed_messages, "missed_transitions": self.missed_transitions,
            }
        atomic_write_text(self.directory / STATE_FILE, json.dumps(state))
        self.durable_acked = dict(state["acked"])  # a kill from here on keeps these

    @property
    def persists(self) -> bool:
        """Whether a restart reloads what this store holds (else its acknowledgements need not wait for a snapshot)."""
        return self.directory is not None and self.config.memory_mapped and self.config.snapshot_interval_s > 0

    # ------------------------------------------------------------ insert/sample
    def insert(self, message: Message) -> int:
        """Store the transitions of a validated ``transitions`` message; returns how many."""
        td = TensorDict({name: torch.from_numpy(np.array(message.arrays[name])) for name in TRANSITION_ARRAYS},
                        batch_size=[len(message.arrays["reward"])])
        with self._lock:
            if not self._accept(message.meta, td.batch_size[0]):
                return 0
            self.buffer.extend(td)
            positions = (np.arange(self.inserts, self.inserts + td.batch_size[0]) - self._offset) % self.config.capacity
            self._versions[positions] = message.arrays["policy_version"]
            self.inserts += td.batch_size[0]
            self.episodes += int(np.count_nonzero(np.logical_or(message.arrays["terminated"],
                                                                message.arrays["truncated"])))
            if not self._reserved:  # the lazy storage's files exist from the first extend on
                self._reserve_storage()
        return td.batch_size[0]

    def _accept(self, meta: dict, transitions: int, max_gap: int = 10_000, recent: int = 1024) -> bool:
        """Book an actor's message by its seq (under the lock); False: a resent copy of one stored already.

        A higher seq is the next message (the seqs it skipped are missing until resent); a lower one is a resent
        missing message, a resent copy of a stored one (the same seq and sent_at, to a replay that follows an
        earlier one in its folder: dropped) or the first of an actor that restarted (its seqs start at 0 again);
        a program that sends one message again and again (bench/ingest.py) is stored every time by a first
        replay."""
        actor_id, seq, sent_at = meta["actor_id"], int(meta["seq"]), float(meta["sent_at"])
        previous = self.acked.get(actor_id)
        missing = self._missing.setdefault(actor_id, {})
        stored = self._recent.setdefault(actor_id, {})
        if previous is not None and seq <= previous[0]:
            if seq in missing:
                self.missed_transitions -= missing.pop(seq)
                self.missed_messages -= 1
                self.recovered_messages += 1
                stored[seq] = sent_at
                return True
            if self._generation > 0 and stored.get(seq) == sent_at:  # only a restarted replay is resent to
                self.duplicates += 1
                return False
            missing.clear()  # a restarted actor: what its previous life never delivered stays counted
            stored.clear()
        elif previous is not None and seq > previous[0] + 1:
            gap = seq - previous[0] - 1
            self.missed_messages += gap
            self.missed_transitions += gap * transitions
            for skipped in range(max(previous[0] + 1, seq - max_gap), seq):  # (a bounded record of which)
                missing[skipped] = transitions
            log.warning("replay: %d message(s) of %s have not arrived (seq %d-%d: sent while this replay was down, "
                        "or stored after its last snapshot); about %d transitions, unless it resends them", gap,
                        actor_id, previous[0] + 1, seq - 1, gap * transitions)
        self.acked.pop(actor_id, None)  # re-inserted last: the dict stays ordered by recency
        self.acked[actor_id] = (seq, time.monotonic())
        stored[seq] = sent_at
        if len(stored) > recent:
            del stored[next(iter(stored))]
        return True

    def refusal(self, batch_size: int) -> tuple[str, float] | None:
        """Why a sample of ``batch_size`` may not be served now (reason, retry-after seconds), or None."""
        cfg = self.config
        if len(self.buffer) < cfg.min_size_to_sample:
            return f"min_size: {len(self.buffer)} of {cfg.min_size_to_sample} transitions", 0.2
        allowed = cfg.samples_per_insert * self.inserts + cfg.error_buffer
        if cfg.samples_per_insert > 0 and self.samples + batch_size > allowed:
            return "rate_limit: samples_per_insert reached; waiting for more experience", 0.02
        return None

    def sample(self, batch_size: int) -> Message:
        """A ``sample`` reply with ``batch_size`` uniformly drawn transitions, or ``sample_refused``."""
        with self._lock:
            refused = self.refusal(batch_size)
            if refused is not None:
                self.refusals += 1
                return Message("sample_refused", {"reason": refused[0], "retry_after": refused[1]})
            index = torch.randint(0, len(self.buffer), (batch_size,), generator=self._generator)
            batch = self.buffer.storage[index]
            self.samples += batch_size
            meta = {"replay_size": len(self.buffer), "inserts": self.inserts, "samples": self.samples,
                    "episodes": self.episodes}
        return Message("sample", meta, {name: batch[name].numpy() for name in TRANSITION_ARRAYS})

    def recent(self, after: int, min_version: int, max_count: int) -> Message:
        """An on-policy read (PPO): up to ``max_count`` of the transitions of insert numbers ``after``,
        ``after`` + 1, ... (the first transition ever inserted is number 0) whose ``policy_version`` >=
        ``min_version``, oldest first, as a ``sample`` whose ``cursor`` is the insert number the scan reached
        (the next read's ``after``); ``sample_refused`` if there is none (yet).

        What a read scans counts as consumed, matched or not (``samples`` grows to ``samples_per_insert`` x the
        cursor): ahead() then holds actors back once they are ``error_buffer`` transitions past what the learner
        has read, e.g. while it trains on a rollout and everything they would collect is of the old version.
        Transitions overwritten before they were read are skipped.
        """
        with self._lock:
            start, end = max(after, self.inserts - len(self.buffer)), self.inserts
            if start < end:
                positions = (np.arange(start, end) - self._offset) % self.config.capacity
                fresh = np.flatnonzero(self._versions[positions] >= min_version)
                taken = fresh[:max_count]
                cursor = start + int(taken[-1]) + 1 if len(fresh) > max_count else end
                if self.config.samples_per_insert > 0:
                    self.samples = max(self.samples, int(cursor * self.config.samples_per_insert))
            if start >= end or not len(taken):
                self.refusals += 1
                return Message("sample_refused", {"reason": f"no_recent: no transition of policy version >= "
                                                            f"{min_version} after insert {after} yet",
                                                  "retry_after": 0.02})
            batch = self.buffer.storage[torch.as_tensor(positions[taken])]
            meta = {"replay_size": len(self.buffer), "inserts": self.inserts, "samples": self.samples,
                    "episodes": self.episodes, "cursor": cursor}
        return Message("sample", meta, {name: batch[name].numpy() for name in TRANSITION_ARRAYS})

    def ahead(self) -> float:
        """Transitions inserted beyond what the sampling side can use at ``samples_per_insert`` (plus slack).

        Positive values tell actors to pause (Reverb blocks such inserts); before the buffer
        reaches ``min_size_to_sample`` inserting is always welcome.
        """
        cfg = self.config
        if cfg.samples_per_insert <= 0:
            return 0.0
        usable = max(cfg.min_size_to_sample, (self.samples + cfg.error_buffer) / cfg.samples_per_insert)
        return self.inserts - usable

    def stats(self) -> dict[str, float]:
        elapsed = max(time.monotonic() - self._started, 1e-9)
        with self._lock:  # ahead and the acknowledgements from the same moment
            stats = {
                "ahead": self.ahead(),
                "size": float(len(self.buffer)), "inserts": float(self.inserts), "samples": float(self.samples),
                "episodes": float(self.episodes), "refusals": float(self.refusals),
                "missed_messages": float(self.missed_messages), "missed_transitions": float(self.missed_transitions),
                "recovered_messages": float(self.recovered_messages), "generation": float(self._generation),
                "inserts_per_s": self.inserts / elapsed, "samples_per_insert": self.samples / max(self.inserts, 1),
            }
            # The most recently heard actors (a status holds <= 128 entries of <= 64-character keys); one left
            # out paces itself on its own send times instead (runtime.transport.SentLedger). A persisting store
            # acknowledges what its newest snapshot holds: what a kill cannot take back.
            acked = self.durable_acked if self.persists else {a: seq for a, (seq, _) in self.acked.items()}
            recent = [(a, seq) for a, seq in reversed(acked.items()) if len(a) <= MAX_ACKED_ID][:MAX_ACKED]
        stats.update({f"acked/{actor_id}": float(seq) for actor_id, seq in recent})
        return stats
