"""One runner, two placements: the same short run serially and as a cluster of processes agrees.

Same seed, same roles: the actor's warm-up transitions (ORCA actions on the same training cases)
are identical in both replays, and both keep the replay ratio and write the same run folder.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from deploy.monitor import RunMonitor
from navistar.cluster import launch
from navistar.runners.hooks import final_test
from navistar.runners.serial import train
from protocol.schemas import TRANSITION_ARRAYS
from replay.store import ReplayStore
from tests.conftest import free_port, tiny

pytestmark = pytest.mark.cluster

WARMUP = 200


def stored(run_dir, cfg) -> dict[str, np.ndarray]:
    from navistar.cluster import replay_config

    store = ReplayStore(replay_config(cfg), run_dir / "replay")
    assert store.restore()  # the run's memory-mapped transitions
    data = store.buffer.storage[np.arange(WARMUP)]
    return {name: data[name].numpy() for name in TRANSITION_ARRAYS}


def test_serial_and_cluster_placements_agree(tmp_path):
    # 2,000 env steps, not fewer: a cluster start can overshoot the replay ratio (actors outrun the replay's
    # ingest before its status shows it; CI once stored 1,428 before the learner's second update, and a learner
    # that sees its env budget reached at its first batch stops there). An open bug: issue 12's note.
    cfg = tiny(total_env_steps=2_000, warmup_steps=WARMUP, updates_per_step=0.25, eval_interval=600,
               eval_episodes=2, test_episodes=2, eval_num_envs=2).with_overrides(
        ["cluster.num_actors=1", "cluster.security=off", f"cluster.listen=tcp/127.0.0.1:{free_port()}"])
    serial = train(cfg, tmp_path / "serial", progress=False)
    code, summary = launch(cfg, tmp_path / "cluster", run_id="placements", progress=False)
    assert code == 0, summary
    final_test(cfg, tmp_path / "cluster", progress=False)  # what `navistar train` does after the cluster ends

    # The same first transitions: warm-up actions on the same case stream (actor-0's seed in both).
    a, b = stored(tmp_path / "serial", cfg), stored(tmp_path / "cluster", cfg)
    for name in ("agents", "robot", "action", "reward", "episode_id", "step", "terminated"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert (a["policy_version"] == 0).all() and np.abs(a["agents"]).sum() > 0 and len(set(a["episode_id"])) >= 4

    # Both honour the replay ratio (updates_per_step x batch samples per insert, plus the same slack).
    for run, updates in (("serial", serial["updates"]), ("cluster", summary["updates"])):
        state = json.loads((tmp_path / run / "replay" / "state.json").read_text())
        assert state["inserts"] >= 2_000
        assert state["samples"] <= cfg.updates_per_step * cfg.learner.batch_size * state["inserts"] + \
            cfg.cluster.error_buffer_batches * cfg.learner.batch_size
        assert updates >= 0.5 * cfg.updates_per_step * (state["inserts"] - WARMUP), (run, updates, state)
        # The same hooks: validation rows (every 600 env steps), best.pt, the final test.
        rows = (tmp_path / run / "curve.csv").read_text().splitlines()
        assert rows[0].startswith("wall_time_s,env_steps,updates,val_success_rate") and len(rows) >= 2, run
        assert (tmp_path / run / "checkpoints" / "best.pt").is_file(), run
        events = EventAccumulator(str(tmp_path / run / "tb")).Reload()  # the learner's own writer, closed with it
        assert "val/success_rate" in events.Tags()["scalars"], (run, events.Tags()["scalars"])
        assert json.loads((tmp_path / run / "test.json").read_text())["episodes"] == 2, run
        # The same monitor: the run's status curve, its last row the final status with the validation in it.
        with open(tmp_path / run / "cluster_curve.csv") as fh:
            status = list(csv.DictReader(fh))
        assert tuple(status[0]) == RunMonitor.CURVE_COLUMNS, run
        assert float(status[-1]["env_steps"]) >= 2_000 and float(status[-1]["val_success_rate"]) >= 0, run
