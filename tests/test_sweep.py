"""navistar benchmark's cells as independent runs (navistar/sweep.py): the cell list is a function of the
spec, a local pool of two workers trains and evaluates cells into one table, resumes, retries a failed cell
and reruns a killed worker's; several seeds give a mean and a 95 % interval. The Slurm array is in
test_deploy.py, the Indexed Job in test_kubernetes.py."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from crowd_env.config import preset
from navistar.sweep import SweepSpec, cell_dir, mean_ci95, merge, sweep_cells
from runtime.config import ConfigError
from tests.conftest import processes_mentioning, trained_run

REPO = Path(__file__).resolve().parents[1]
# A training run of a few seconds in one process (the sweep's --serial), on the paper's environment.
TINY_TRAIN = ["encoder.kind=mlp", "encoder.mlp_width=16", "learner.actor_hidden=[16]", "learner.critic_hidden=[16]",
              "learner.batch_size=32", "warmup_steps=100", "num_envs=4", "eval_interval=0", "cluster.num_actors=1",
              "env.history_length=1"]
SMALL_EVAL = ["--episodes", "2", "--num-envs", "2", "--no-progress"]


def benchmark(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "navistar.cli", "benchmark", *argv], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def sets(overrides: list[str]) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_the_cells_are_a_function_of_the_spec_alone():
    spec = SweepSpec(settings=("humans10", "fov90", "fov360"), train=("cadrl", "mlp-handcrafted"), seeds=(1, 0))
    names = [c.name for c in sweep_cells(spec)]
    # settings in Table I's order, humans10 evaluated as fov360 once; methods and seeds in the spec's order
    assert names == ["orca-fov90", "orca-fov360",
                     "cadrl-fov90-seed1", "cadrl-fov90-seed0", "cadrl-fov360-seed1", "cadrl-fov360-seed0",
                     "mlp-handcrafted-fov90-seed1", "mlp-handcrafted-fov90-seed0",
                     "mlp-handcrafted-fov360-seed1", "mlp-handcrafted-fov360-seed0"]
    again = SweepSpec.from_dict(json.loads(json.dumps(spec.to_dict())))  # as a worker reads sweep.json
    assert [c.name for c in sweep_cells(again)] == names
    for changes, field in (({"seeds": (0, 0)}, "seeds"), ({"train": ("rgl",)}, "train"),
                           ({"settings": ("fov45",)}, "settings"), ({"minutes": 0.0}, "minutes"),
                           ({"train": ("cadrl",), "overrides": ("learner.nosuch=1",)}, "--set: learner.nosuch")):
        with pytest.raises(ConfigError, match=field):
            SweepSpec(**changes)


def test_bad_sweep_input_is_refused_in_one_line_and_nothing_is_lost(tmp_path):
    out = tmp_path / "sweep"
    planned = benchmark("--out", str(out), "--plan", "--settings", "fov90", *SMALL_EVAL)
    assert planned.returncode == 0, planned.stderr
    assert "planned 1 cells" in planned.stdout and (out / "cells.txt").read_text() == "orca-fov90\n"
    spec = (out / "sweep.json").read_text()
    for argv, text in ((["--seeds", "0", "0", "--train", "cadrl"], "seeds: must be distinct"),
                       (["--train", "cadrl", "--set", "learner.nosuch=1"], "--set: learner.nosuch: unknown field"),
                       (["--cell-index", "1"], "--cell-index: the sweep has cells 0..0, got 1"),
                       (["--workers", "-1"], "--workers: must be >= 0"),
                       (["--settings", "fov90", "--episodes", "3"], "holds a sweep with episodes=2"),
                       (["--merge", "--plan"], "choose one")):
        done = benchmark("--out", str(out), *argv)
        error = done.stderr.strip().splitlines()[-1]  # (after argparse's usage, for its own checks)
        assert done.returncode == 2 and text in error and "error" in error, (argv, done.stderr)
        assert "Traceback" not in done.stderr, done.stderr
    assert (out / "sweep.json").read_text() == spec  # the refused invocations changed nothing
    empty = benchmark("--out", str(tmp_path / "none"), "--cell-index", "0")
    assert empty.returncode == 2 and "holds no sweep" in empty.stderr, empty.stderr


def test_several_seeds_give_the_mean_and_a_95_percent_interval(tmp_path):
    mean, half = mean_ci95([0.5, 0.7, 0.9])
    assert mean == pytest.approx(0.7) and half == pytest.approx(4.303 * 0.2 / math.sqrt(3))
    assert mean_ci95([3.0]) == (3.0, None)  # one seed: no interval
    assert mean_ci95([1.0, 3.0])[1] == pytest.approx(12.706 * math.sqrt(2) / math.sqrt(2))

    # Three seeds of CADRL in fov90 with known scores, as their cells leave them; ORCA's cell never ran.
    spec = SweepSpec(settings=("fov90",), train=("cadrl",), seeds=(0, 1, 2), episodes=2)
    cells = sweep_cells(spec)
    for cell, score in zip(cells[1:], (10.0, 20.0, 30.0), strict=True):
        folder = cell_dir(tmp_path, cell)
        folder.mkdir(parents=True)
        (folder / "result.json").write_text(json.dumps({
            "cell": cell.name, **cell.to_dict(), "label": "CADRL", "fov_deg": 90.0, "num_humans": 10, "episodes": 2,
            "success_rate": score / 100, "collision_rate": 0.0, "timeout_rate": 1 - score / 100, "nav_time": None,
            "discomfort_frequency": 0.1, "social_score": score, "checkpoint": f"{folder}/run/last.pt",
            "updates_per_s": score / 10}))
    merge(tmp_path, spec, cells, progress=False)
    (row,) = read_csv(tmp_path / "table1.csv")
    assert (row["method"], row["seeds"], float(row["social_score"])) == ("CADRL", "3", 20.0)
    assert float(row["social_score_ci95"]) == pytest.approx(4.303 * 10 / math.sqrt(3))
    assert float(row["success_rate_ci95"]) == pytest.approx(4.303 * 0.1 / math.sqrt(3))
    assert row["nav_time"] == "" and float(row["updates_per_s"]) == 2.0  # no arrival: no navigation time
    assert len(read_csv(tmp_path / "table1_runs.csv")) == 3
    table = (tmp_path / "table1.md").read_text()
    assert "| CADRL | 20.0 ± 24.8 / 62.7 |" in table, table
    assert "orca-fov90: not run yet" in table  # the missing cell is named


def test_two_workers_train_and_evaluate_cells_into_one_table_resume_and_retry_a_failed_one(tmp_path):
    runs = tmp_path / "runs"
    trained_run(runs / "found", preset("paper", fov_deg=90.0, history_length=1))
    good = (runs / "found" / "checkpoints" / "last.pt").read_bytes()
    (runs / "found" / "checkpoints" / "last.pt").write_bytes(b"not a checkpoint")  # its evaluation fails
    out = tmp_path / "bench"
    argv = ["--out", str(out), "--settings", "fov90", "--runs", str(runs), "--train", "mlp-handcrafted",
            "--seeds", "0", "1", "--serial", "--minutes", "2", *sets([*TINY_TRAIN, "total_env_steps=200"]),
            "--workers", "2", *SMALL_EVAL]
    started = time.monotonic()
    first = benchmark(*argv)
    assert first.returncode == 1, first.stdout[-3000:] + first.stderr[-3000:]
    cells = (out / "cells.txt").read_text().split()
    assert cells == ["orca-fov90", "mlp-handcrafted-fov90-seed0", "mlp-handcrafted-fov90-seed1"]
    (found,) = [p.name for p in (out / "cells").iterdir() if p.name.startswith("run-found-")]
    failed = json.loads((out / "cells" / found / "failed.json").read_text())
    assert failed["log"] == str(out / "cells" / found / "cell.log") and "Error" in failed["reason"], failed
    assert f"{found}: failed: {failed['reason']}" in first.stderr and failed["log"] in first.stderr, first.stderr
    assert "Traceback" in (out / "cells" / found / "cell.log").read_text()  # the whole story is in its log
    runs_rows = {r["cell"]: r for r in read_csv(out / "table1_runs.csv")}
    assert set(runs_rows) == set(cells)
    for seed in (0, 1):  # each trained run's own speed, from its curve
        row = runs_rows[f"mlp-handcrafted-fov90-seed{seed}"]
        assert int(row["updates"]) > 0 and float(row["updates_per_s"]) > 0 and row["seed"] == str(seed), row
        assert f"mlp-handcrafted-fov90-seed{seed}: done in" in first.stdout and "updates/s" in first.stdout
    table = {(r["method"], r["setting"]): r for r in read_csv(out / "table1.csv")}
    assert set(table) == {("ORCA", "fov90"), ("MLP+SAC (handcrafted reward)", "fov90")}
    mlp = table[("MLP+SAC (handcrafted reward)", "fov90")]
    assert mlp["seeds"] == "2" and mlp["social_score_ci95"] != "" and float(mlp["updates_per_s"]) > 0
    assert f"{found}: failed" in (out / "table1.md").read_text()
    print(f"first sweep: {time.monotonic() - started:.0f} s")

    done_before = {c: (out / "cells" / c / "result.json").stat().st_mtime_ns for c in cells}
    (runs / "found" / "checkpoints" / "last.pt").write_bytes(good)  # the cause fixed: the next run retries it
    second = benchmark(*argv)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    assert "3 cells done" in second.stdout and "1 to run" in second.stdout, second.stdout
    assert f"running {found} again; last time it failed" in second.stdout
    assert {c: (out / "cells" / c / "result.json").stat().st_mtime_ns for c in cells} == done_before  # not rerun
    assert not (out / "cells" / found / "failed.json").exists()
    methods = {r["method"] for r in read_csv(out / "table1.csv")}
    assert methods == {"ORCA", "MLP+SAC (handcrafted reward)", "MLP+SAC (handcrafted reward) [found]"}, methods

    third = benchmark(*argv)
    assert third.returncode == 0 and "4 cells done" in third.stdout and "0 to run" in third.stdout, third.stdout


def test_a_killed_workers_cell_is_reported_and_run_again(tmp_path):
    out = tmp_path / "bench"
    # A cell that trains 12 s: long enough to be killed in the middle
    argv = ["--out", str(out), "--settings", "fov90", "--train", "mlp-handcrafted", "--serial", "--minutes", "0.2",
            *sets([*TINY_TRAIN, "total_env_steps=100000000"]), "--workers", "2", *SMALL_EVAL]
    proc = subprocess.Popen([sys.executable, "-m", "navistar.cli", "benchmark", *argv], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    attempt = out / "cells" / "mlp-handcrafted-fov90-seed0" / "attempt.json"
    try:
        deadline = time.monotonic() + 120
        while not attempt.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        pid = json.loads(attempt.read_text())["pid"]
        time.sleep(2.0)  # in its training
        os.kill(pid, signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1, stdout[-2000:] + stderr[-2000:]
    reason = f"its worker (pid {pid}) was killed by SIGKILL"
    assert f"mlp-handcrafted-fov90-seed0: failed: {reason}" in stdout + stderr, stdout + stderr
    assert reason in (out / "table1.md").read_text()
    assert [r["method"] for r in read_csv(out / "table1.csv")] == ["ORCA"]  # the rest merged all the same
    assert processes_mentioning(str(out)) == []

    again = benchmark(*argv)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert f"running mlp-handcrafted-fov90-seed0 again; last time it failed: {reason}" in again.stdout
    assert {r["method"] for r in read_csv(out / "table1.csv")} == {"ORCA", "MLP+SAC (handcrafted reward)"}


def test_a_stopped_pool_stops_its_workers_and_says_so(tmp_path):
    """SIGTERM to `navistar benchmark --workers 2` (as a job scheduler stops it) stops every worker: none is
    left behind, the interrupted cell says it was interrupted, not killed, and the next invocation runs it."""
    out = tmp_path / "bench"
    argv = ["--out", str(out), "--settings", "fov90", "--train", "mlp-handcrafted", "--serial", "--minutes", "0.2",
            *sets([*TINY_TRAIN, "total_env_steps=100000000"]), "--workers", "2", *SMALL_EVAL]
    # The pool stops its workers with SIGINT. Started in the background (bash `cmd &`) the pool has SIGINT ignored,
    # inherited through exec; its workers must hear SIGINT anyway (a worker still in its imports once ignored it
    # and trained its cell to the end). So the pool starts here with SIGINT ignored (conftest restores ours).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    proc = subprocess.Popen([sys.executable, "-m", "navistar.cli", "benchmark", *argv], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    attempt = out / "cells" / "mlp-handcrafted-fov90-seed0" / "attempt.json"
    try:
        deadline = time.monotonic() + 120
        while not attempt.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)
        proc.send_signal(signal.SIGTERM)  # the pool alone: its workers hear of it from the pool
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted with" in stderr, stdout[-2000:] + stderr[-2000:]
    assert processes_mentioning(str(out)) == []
    failed = json.loads((attempt.parent / "failed.json").read_text())
    assert failed["reason"].startswith("interrupted"), failed
    again = benchmark(*argv)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "running mlp-handcrafted-fov90-seed0 again; last time it failed: interrupted" in again.stdout
