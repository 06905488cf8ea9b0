"""bench/table1_study.py: the study's accumulated rows become means and 95 % intervals per method and checkpoint
rule (constructed rows with known answers), never pooling rows of another preset or budget."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import table1_study

FIELDS = ("preset", "budget_env_steps", "policy", "method", "setting", "seed", "success_rate", "collision_rate",
          "timeout_rate", "nav_time", "discomfort_frequency", "social_score")


def _row(method: str, seed: str, success: float, policy: str = "last.pt", budget: str = "40000",
         preset: str = "paper-cpu") -> dict[str, str]:
    return {"preset": preset, "budget_env_steps": budget, "policy": policy, "method": method, "setting": "fov360",
            "seed": seed, "success_rate": str(success), "collision_rate": str(1 - success), "timeout_rate": "0",
            "nav_time": "", "discomfort_frequency": "0.1", "social_score": "50"}


def test_seeds_become_a_mean_and_a_students_t_interval(tmp_path):
    rows = [_row("NaviSTAR", "0", 0.6), _row("NaviSTAR", "1", 0.8), _row("NaviSTAR", "2", 1.0),
            _row("NaviSTAR", "0", 0.9, policy="best.pt (highest validation success, 100 val cases)"),
            _row("NaviSTAR", "3", 0.1, budget="80000"),  # another budget: never pooled with 40k
            _row("ORCA", "", 0.54, policy="")]
    path = tmp_path / "runs.csv"
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    out = tmp_path / "table.md"
    assert table1_study.main(["--runs", str(path), "--out", str(out)]) == 0
    entries = {(e["method"], e["checkpoint"], e["budget"]): e for e in table1_study.summarise(rows)}
    last = entries[("NaviSTAR", "last", "40000")]
    assert last["seeds"] == ["0", "1", "2"]
    mean, half = last["success_rate"]
    # mean 0.8, sample sd 0.2, t(0.975, 2 dof) = 4.303: half-width 4.303 * 0.2 / sqrt(3)
    assert mean == pytest.approx(0.8) and half == pytest.approx(4.303 * 0.2 / 3**0.5)
    assert last["nav_time"] is None  # no value in any seed: shown as "-"
    assert entries[("NaviSTAR", "best", "40000")]["success_rate"] == (pytest.approx(0.9), None)  # one seed
    assert entries[("NaviSTAR", "last", "80000")]["seeds"] == ["3"]
    assert entries[("ORCA", "-", "40000")]["seeds"] == []
    text = out.read_text()
    assert "| fov360 | NaviSTAR | last | 0, 1, 2 | 0.800 ± 0.497 |" in text and "| 0.900 |" in text


def test_an_unreadable_or_empty_runs_file_is_one_clear_error(tmp_path, capsys):
    for path, expected in ((tmp_path / "missing.csv", "cannot read"), (tmp_path / "empty.csv", "holds no rows")):
        if path.name == "empty.csv":
            path.write_text(",".join(FIELDS) + "\n")
        with pytest.raises(SystemExit) as stop:
            table1_study.main(["--runs", str(path), "--out", str(tmp_path / "t.md")])
        assert stop.value.code == 2 and expected in capsys.readouterr().err


def test_a_benchmark_folders_trained_cells_are_appended_once_with_their_best_checkpoint(tmp_path):
    """--append: a real (tiny) `navistar benchmark` cell becomes two rows (its last checkpoint as the benchmark
    tested it, its best.pt evaluated on the same cases), its best policy is released, and a second --append adds
    nothing."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    out, runs, release = tmp_path / "bench", tmp_path / "runs.csv", tmp_path / "policies"
    tiny = ["encoder.kind=mlp", "encoder.mlp.width=16", "learner.actor_hidden=[16]", "learner.critic_hidden=[16]",
            "learner.batch_size=32", "warmup_steps=100", "num_envs=4", "eval_interval=150", "eval_episodes=2",
            "env.history_length=1", "total_env_steps=300"]
    done = subprocess.run([sys.executable, "-m", "navistar.cli", "benchmark", "--out", str(out), "--settings", "fov90",
                           "--train", "mlp-handcrafted", "--baselines", "still", "--serial", "--minutes", "2",
                           *[a for o in tiny for a in ("--set", o)], "--episodes", "2", "--num-envs", "2",
                           "--no-progress"], cwd=root, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert (out / "cells" / "mlp-handcrafted-fov90-seed0" / "run" / "checkpoints" / "best.pt").is_file()
    argv = ["--runs", str(runs), "--out", str(tmp_path / "t.md"), "--append", str(out), "--commit", "abc1234",
            "--placement", "serial", "--release", str(release)]
    assert table1_study.main(argv) == 0
    *rows, still = table1_study.read_rows(runs)  # cells in name order: the evaluated baseline's row last
    assert still["cell"] == "still-fov90" and table1_study.checkpoint_rule(still["policy"]) == "-"
    assert still["placement"] == "evaluation only" and still["timeout_rate"] == "1.0" and still["seed"] == ""
    assert [table1_study.checkpoint_rule(r["policy"]) for r in rows] == ["last", "best"]
    assert {r["cell"] for r in rows} == {"mlp-handcrafted-fov90-seed0"} and {r["commit"] for r in rows} == {"abc1234"}
    assert rows[0]["budget_env_steps"] == "300" and rows[0]["episodes"] == "2" and rows[0]["seed"] == "0"
    assert float(rows[1]["eval_s"]) >= 0 and rows[1]["released_policy"].endswith("-best.pt")
    assert (release / Path(rows[1]["released_policy"]).name).is_file()
    assert table1_study.main(argv) == 0 and len(table1_study.read_rows(runs)) == 3  # nothing appended twice

    # The same cells trained with one more override (a T=1 ablation keeps the cell names): their own rows and
    # their own released file, not taken for the cells already there.
    import json
    import shutil

    ablation = tmp_path / "bench_t1"
    shutil.copytree(out, ablation)
    spec = json.loads((ablation / "sweep.json").read_text())
    spec["overrides"] = [*spec.get("overrides", []), "env.history_length=1"]
    (ablation / "sweep.json").write_text(json.dumps(spec))
    argv[argv.index(str(out))] = str(ablation)
    assert table1_study.main(argv) == 0
    rows = [r for r in table1_study.read_rows(runs) if r["cell"] != "still-fov90"]
    assert len(rows) == 4 and rows[2]["preset"] == rows[0]["preset"] + " env.history_length=1", rows
    assert rows[3]["released_policy"] != rows[1]["released_policy"]
    assert rows[3]["released_policy"].endswith("-mlp-handcrafted-fov90-seed0-best.pt")
    assert (release / Path(rows[3]["released_policy"]).name).is_file()
    # Spelt out where short (the study's names), hashed where long (the tiny run's eleven overrides).
    assert table1_study.release_name({"preset": "paper-cpu"}, "navistar-fov360-seed0") == \
        "paper_cpu-navistar-fov360-seed0-best.pt"
    t1 = {"preset": "paper-cpu", "overrides": ["env.history_length=1"]}
    assert table1_study.release_name(t1, "navistar-fov360-seed0") == \
        "paper_cpu-env_history_length_1-navistar-fov360-seed0-best.pt"


def test_the_claims_are_read_off_welch_intervals_with_baselines_as_constants():
    t1 = "paper-cpu env.history_length=1"
    rows = [_row("NaviSTAR", "0", 0.8), _row("NaviSTAR", "1", 0.9), _row("NaviSTAR", "2", 1.0),
            _row(table1_study.HANDCRAFTED, "0", 0.5), _row(table1_study.HANDCRAFTED, "1", 0.7),
            _row("ORCA", "", 0.54, policy=""), _row("ORCA", "", 0.54, policy="", preset=t1),
            _row("NaviSTAR", "0", 0.95, preset=t1), _row("NaviSTAR", "1", 0.85, preset=t1),
            _row("NaviSTAR", "2", 0.90, preset=t1),
            _row("NaviSRNN", "0", 0.3),  # one seed: no interval
            _row("NaviSTAR", "4", 0.1, budget="80000")]  # another budget: compared with nothing of 40k
    found = {(c["budget"], c["claim"]): c for c in table1_study.claims(rows)}
    # Welch: var/n 0.01/3 and 0.02/2, dof (0.01/3 + 0.01)^2 / ((0.01/3)^2/2 + 0.01^2/1) = 1.69 -> 1: t = 12.706
    hand = found[("40000", f"success ≥ {table1_study.HANDCRAFTED}")]
    assert hand["difference"] == pytest.approx(0.3)
    assert hand["half"] == pytest.approx(12.706 * (0.01 / 3 + 0.01) ** 0.5)
    assert hand["verdict"] == "not established (interval spans 0)"
    # ORCA is one evaluation: only NaviSTAR's spread counts (sd 0.1, t(2 dof) = 4.303).
    orca = found[("40000", "success ≥ ORCA")]
    assert orca["half"] == pytest.approx(4.303 * 0.1 / 3**0.5) and orca["verdict"] == "holds"
    assert found[("40000", "success ≥ 0.80 (Fig. 5)")]["verdict"] == "not established (interval spans 0)"
    # Discomfort is claimed lower: equal everywhere (0.1) and no spread, so it holds with a zero-width interval.
    assert found[("40000", f"discomfort ≤ {table1_study.HANDCRAFTED}")]["verdict"] == "holds"
    assert "| fov360 | NaviSTAR (env.history_length=1) | last | 0, 1, 2 |" in table1_study.markdown(
        table1_study.summarise(rows))  # the ablation's rows say what they changed
    ablation = found[("40000", "success: T = 4 ≥ T = 1 (its ablation)")]
    assert ablation["difference"] == pytest.approx(0.0) and ablation["other_seeds"] == "0, 1, 2"
    assert found[("40000", "success ≥ NaviSRNN")]["verdict"] == "not established (one seed)"
    # The T = 1 variant is never the subject of a claim, and the 80k run is compared with its own budget only.
    assert {c["preset"] for c in table1_study.claims(rows)} == {"paper-cpu"}
    assert set(k[1] for k in found if k[0] == "80000") == {"success ≥ ORCA", "success ≥ 0.80 (Fig. 5)"}
    assert found[("80000", "success ≥ ORCA")]["verdict"] == "not established (one seed)"
    # A claim read the other way round: a clearly worse NaviSTAR is contradicted.
    assert table1_study.verdict(-0.5, 0.1) == "contradicted"
    assert table1_study.verdict(0.2, 0.1, higher_is_claimed=False) == "contradicted"
