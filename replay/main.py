"""``navistar replay``: the replay service of a cluster (a :class:`replay.store.ReplayStore` served over
Zenoh by :class:`replay.server.ReplayServer`). The serial runner holds the same store in-process."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from protocol import Keys
from protocol.schemas import transition_bytes
from replay.server import ReplayServer
from replay.store import ReplayConfig, ReplayStore
from runtime.node import Node
from runtime.session import ZenohConfig

log = logging.getLogger("navistar.replay")


def run_replay(cfg: ReplayConfig, directory: Path, expected_dims: tuple[int, int], keys: Keys,
               zenoh_cfg: ZenohConfig, node_id: str = "replay-0") -> int:
    """Serve until the supervisor's stop; the transitions persist in ``directory`` (memory-mapped)."""
    # Indexed writes/gathers are tiny; with several OpenMP threads on a busy machine they cost ~1000x more.
    torch.set_num_threads(1)
    store = ReplayStore(cfg, directory, transition_bytes=transition_bytes(*expected_dims))
    store.restore()  # a restarted or resumed replay goes on with what it had saved
    server = ReplayServer(store, Node("replay", node_id, keys, zenoh_cfg), expected_dims=expected_dims)
    log.info("replay serving with %d stored transitions", len(server.store.buffer))
    server.serve()
    return 0
