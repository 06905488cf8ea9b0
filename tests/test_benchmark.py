"""navistar benchmark: Table I cells from ORCA and trained runs found by their environment, resumable."""

from __future__ import annotations

import csv
import subprocess
import sys

from crowd_env.config import preset
from navistar.benchmark import run_benchmark
from navistar.table1 import PAPER_FSC, setting_of
from networks.config import EncoderConfig, MlpConfig, SrnnConfig
from tests.conftest import trained_run

SMALL_MLP = EncoderConfig(kind="mlp", mlp=MlpConfig(width=16))


def test_setting_of_names_the_paper_settings_only():
    assert setting_of(preset("paper", fov_deg=90.0)).name == "fov90"
    assert setting_of(preset("paper", num_humans=20)).name == "humans20"
    assert setting_of(preset("paper")).name == "fov360"  # humans10 is the same environment
    assert setting_of(preset("crowdnav")) is None
    assert setting_of(preset("paper", fov_deg=90.0, history_length=1)).name == "fov90"  # not a setting field


def test_benchmark_fills_cells_from_orca_and_found_runs_and_resumes(tmp_path, capsys):
    runs = tmp_path / "runs"
    trained_run(runs / "fov90-mlp", preset("paper", fov_deg=90.0, history_length=1))
    trained_run(runs / "elsewhere", preset("crowdnav", history_length=1))  # no Table I setting: not a cell
    small_srnn = EncoderConfig(kind="srnn", srnn=SrnnConfig(node_rnn=8, edge_rnn=8, embedding=8, attention=8,
                                                              output=8))
    trained_run(runs / "fov90-navisrnn", preset("paper", fov_deg=90.0, history_length=2), small_srnn, "learned")
    trained_run(runs / "fov90-sarl", preset("paper", fov_deg=90.0, history_length=1), EncoderConfig(kind="sarl"))
    out = tmp_path / "bench"
    rows = run_benchmark(out, settings=("fov90", "fov360", "humans10"), runs=runs, episodes=3, num_envs=3,
                         progress=False, workers=0)  # the cells in this process (the pool: test_sweep.py)
    cells = {(r["method"], r["setting"]) for r in rows}
    assert cells == {("ORCA", "fov90"), ("ORCA", "fov360"), ("ORCA", "humans10"),
                     ("MLP+SAC (handcrafted reward)", "fov90"), ("NaviSRNN", "fov90"), ("SARL", "fov90")}
    orca = {r["setting"]: r for r in rows if r["method"] == "ORCA"}
    assert float(orca["fov90"]["paper_social_score"]) == PAPER_FSC["ORCA"][0]
    # fov360 and humans10 are one evaluation shown under both halves' paper values
    assert orca["fov360"]["social_score"] == orca["humans10"]["social_score"]
    assert (float(orca["fov360"]["paper_social_score"]), float(orca["humans10"]["paper_social_score"])) == (27.4, 29.2)
    table = (out / "table1.md").read_text()
    assert "| NaviSTAR | — / 91.7 | — / 94.2 | — / 98.9 |" in table  # the paper's row, ours not run
    assert "MLP+SAC (handcrafted reward)" in table and (out / "table1.png").stat().st_size > 0
    navisrnn = next(r for r in rows if r["method"] == "NaviSRNN")  # the paper's NaviSRNN row, ours beside it
    assert f"| NaviSRNN | {float(navisrnn['social_score']):.1f} / 89.3 |" in table, table
    sarl = next(r for r in rows if r["method"] == "SARL")  # CrowdNav's value network, by lookahead
    assert f"| SARL | {float(sarl['social_score']):.1f} / 31.3 |" in table, table
    with open(out / "table1.csv") as fh:
        stored = list(csv.DictReader(fh))
    assert len(stored) == 5 and {r["episodes"] for r in stored} == {"3"}

    capsys.readouterr()
    again = run_benchmark(out, settings=("fov90", "fov360", "humans10"), runs=runs, episodes=3, num_envs=3,
                          progress=False, workers=0)
    printed = capsys.readouterr().out
    assert "5 cells done" in printed and "0 to run" in printed, printed
    with open(out / "table1.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 5  # nothing evaluated twice
    assert {(r["method"], r["setting"]) for r in again} == cells


def test_benchmark_refuses_bad_arguments_in_one_line():
    for argv, text in ((["--settings", "fov45"], "invalid choice: 'fov45'"),
                       (["--episodes", "0"], "--episodes: must be >= 1, got 0"),
                       (["--train", "rgl"], "invalid choice: 'rgl'")):
        done = subprocess.run([sys.executable, "-m", "navistar.cli", "benchmark", *argv], capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 2 and text in done.stderr and "Traceback" not in done.stderr, done.stderr


def test_a_training_run_the_user_interrupts_stops_the_benchmark_and_is_not_marked_trained(tmp_path, monkeypatch):
    """Ctrl-C / SIGTERM reaches the run's supervisor, which stops the cluster and reports it interrupted (tested
    in test_cluster.py); the benchmark then stops too, and the run is trained again (resumed) next time."""
    import pytest

    import navistar.cluster

    launched, launched_in = [], []

    def interrupted_launch(cfg, run_dir, **kwargs):
        launched.append(run_dir.name)
        launched_in.append(run_dir)
        return 0, {"interrupted": True, "updates": 0, "env_steps": 0}

    monkeypatch.setattr(navistar.cluster, "launch", interrupted_launch)
    with pytest.raises(KeyboardInterrupt, match="interrupted while training cadrl in fov90"):
        run_benchmark(tmp_path, settings=("fov90", "fov180"), train=("cadrl",), minutes=0.1, episodes=1,
                      progress=False, workers=0)
    assert launched == ["run"]  # the first cell's run folder, cells/cadrl-fov90-seed0/run; not the next setting
    assert launched_in == [tmp_path / "cells" / "cadrl-fov90-seed0" / "run"]
    assert not (tmp_path / "cells" / "cadrl-fov90-seed0" / "run" / "trained.json").exists()
