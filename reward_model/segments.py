"""Trajectory segments cut from the transition stream.

Transitions arrive in ``transitions`` messages mixing several environments;
:class:`SegmentBuilder` groups them by ``(actor_id, episode_id)``, orders them
by ``step`` and cuts each episode into consecutive, non-overlapping windows of
``L`` steps. The last window of an episode (the one that shows the collision,
the arrival or the timeout) is emitted when the episode ends, padded to ``L``
with ``valid = 0`` steps. Only the newest history slot of each observation is
kept (T = 1): that is what queries carry and what the reward features read.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch

from networks.reward import arrays_features

SEGMENT_KEYS = ("agents", "visible", "robot", "action", "next_agents", "next_visible", "next_robot",
                "terminated", "truncated")


@dataclass
class Segment:
    id: int
    actor_id: str
    episode_id: int
    start_step: int
    arrays: dict[str, np.ndarray]  # SEGMENT_KEYS + "valid", leading dim L
    features: torch.Tensor  # (L, F)
    valid: torch.Tensor  # (L,) float {0, 1}

    @property
    def steps(self) -> int:
        return int(self.valid.sum())


def _newest(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for k in SEGMENT_KEYS:
        v = np.asarray(arrays[k])
        out[k] = v[:, -1:] if k in ("agents", "visible", "next_agents", "next_visible") else v
    return out


def make_segment(seg_id: int, actor_id: str, episode_id: int, rows: dict[str, np.ndarray], length: int) -> Segment:
    """A segment from ``k <= length`` consecutive rows (arrays with leading dim k), padded to ``length``."""
    k = len(rows["action"])
    valid = np.zeros(length, np.float32)
    valid[:k] = 1
    arrays = {}
    for name, v in rows.items():
        if k < length:
            v = np.concatenate([v, np.repeat(v[-1:], length - k, 0)])
            if name in ("terminated", "truncated"):
                v = v.copy()
                v[k:] = 0
        arrays[name] = np.ascontiguousarray(v)
    arrays["valid"] = valid.astype(np.uint8)
    return Segment(seg_id, actor_id, episode_id, 0, arrays, arrays_features(arrays), torch.from_numpy(valid))


class SegmentBuilder:
    """Cuts incoming transitions into segments; keeps the newest ``max_segments`` in :attr:`pool`."""

    def __init__(self, length: int, max_segments: int = 5000, max_open_episodes: int = 4096) -> None:
        self.length = length
        self.pool: deque[Segment] = deque(maxlen=max_segments)
        self._open: OrderedDict[tuple[str, int], list[dict[str, np.ndarray]]] = OrderedDict()
        self._max_open = max_open_episodes
        self._ids = itertools.count()
        self.transitions = 0
        self.segments_made = 0

    def add(self, arrays: Mapping[str, np.ndarray], actor_id: str) -> list[Segment]:
        """Add the rows of one ``transitions`` message; returns the segments completed by them."""
        rows = _newest(arrays)
        episode = np.asarray(arrays["episode_id"])
        step = np.asarray(arrays["step"])
        done = (np.asarray(arrays["terminated"]) != 0) | (np.asarray(arrays["truncated"]) != 0)
        self.transitions += len(episode)
        made = []
        for i in np.lexsort((step, episode)):
            key = (actor_id, int(episode[i]))
            chunks = self._open.get(key)
            if chunks is None:
                chunks = self._open[key] = []
                while len(self._open) > self._max_open:  # an actor vanished mid-episode: forget its oldest
                    self._open.popitem(last=False)
            chunks.append({k: v[i] for k, v in rows.items()})
            if len(chunks) == self.length or done[i]:
                stacked = {k: np.stack([c[k] for c in chunks]) for k in chunks[0]}
                seg = make_segment(next(self._ids), actor_id, key[1], stacked, self.length)
                seg.start_step = int(step[i]) - len(chunks) + 1
                made.append(seg)
                if done[i]:
                    del self._open[key]
                else:
                    self._open[key] = []
        self.pool.extend(made)
        self.segments_made += len(made)
        return made
