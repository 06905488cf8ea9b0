"""deploy/monitor.RunMonitor alone (both placements feed it): counters that never go back, the final row."""

from __future__ import annotations

import csv

from deploy.monitor import RunMonitor


def test_counters_never_go_back_across_restarts_and_what_was_redone_is_counted(tmp_path):
    monitor = RunMonitor(tmp_path / "curve.csv", curve_every_s=3600.0, progress=False)
    monitor.record_status("learner", "learner-0", "running", {"updates": 100.0})
    monitor.record_status("actor", "actor-0", "running", {"env_steps": 500.0})
    monitor.log_curve()
    # Both restarted: the learner from a checkpoint at 60 updates, the actor counting from 0 again.
    monitor.record_status("learner", "learner-0", "running", {"updates": 60.0})
    monitor.record_status("actor", "actor-0", "running", {"env_steps": 10.0})
    s = monitor.summary()
    assert (s["updates"], s["learner_updates_lost"], s["env_steps"]) == (100.0, 40.0, 510.0)
    monitor.record_status("learner", "learner-0", "running", {"updates": 130.0})
    assert (monitor.summary()["updates"], monitor.summary()["learner_updates_lost"]) == (130.0, 40.0)
    monitor.close()  # the last row, though curve_every_s has not passed
    with open(tmp_path / "curve.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["updates"]) for r in rows] == [100.0, 130.0]
    assert float(rows[-1]["learner_updates_lost"]) == 40.0 and float(rows[-1]["env_steps"]) == 510.0
