"""Issue 29's pieces that need no long run: the stand-still row of Table I, the ranking on the unambiguous metrics,
the controls of what preferences add (presets and benchmark methods), F_SC's terms, and the learning-curves figure."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from crowd_env.config import SPARSE_REWARD, EnvConfig, preset
from navistar.benchmark import run_benchmark
from navistar.curves import band, read_run
from navistar.sweep import SETTINGS, SweepSpec, sweep_cells, train_config
from navistar.table1 import BASELINES, METHOD_CHANGES, TRAINABLE, method_of, rank_key, ranks
from navistar.training import TRAIN_PRESETS, TrainConfig
from reward_model.config import NO_OUTCOME_PRIOR
from runtime.config import ConfigError, flat_fields


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ------------------------------------------------------------------------------------------- the stand-still row
def test_the_stand_still_row_is_evaluated_like_orca_and_ranked_on_the_unambiguous_metrics(tmp_path):
    out = tmp_path / "bench"
    rows = run_benchmark(out, settings=("fov90",), baselines=("orca", "still"), episodes=4, num_envs=4,
                         progress=False, workers=0)
    assert (out / "cells.txt").read_text().split() == ["orca-fov90", "still-fov90"]
    still = next(r for r in rows if r["method"] == BASELINES["still"])
    assert float(still["success_rate"]) == 0.0 and still["nav_time"] == ""  # never arrives
    assert float(still["timeout_rate"]) + float(still["collision_rate"]) == 1.0
    assert still["checkpoint"] == "" and still["paper_social_score"] == ""  # not the paper's row
    table = (out / "table1.md").read_text()
    assert f"| {BASELINES['still']} | {float(still['social_score']):.1f} / — |" in table, table
    assert "**Ranked on the unambiguous metrics**" in table
    stored = {r["method"]: r for r in read_csv(out / "table1.csv")}
    assert set(stored) == {"ORCA", BASELINES["still"]} and {r["rank"] for r in stored.values()} <= {"1", "2"}
    assert sorted(stored, key=lambda m: rank_key(stored[m]))[0] == next(m for m, r in stored.items()
                                                                        if r["rank"] == "1")
    # The stand-still robot's run is its own row in the per-cell table too; a second call evaluates nothing.
    assert {r["cell"] for r in read_csv(out / "table1_runs.csv")} == {"orca-fov90", "still-fov90"}
    again = run_benchmark(out, settings=("fov90",), baselines=("orca", "still"), episodes=4, num_envs=4,
                          progress=False, workers=0)
    assert {r["method"] for r in again} == {"ORCA", BASELINES["still"]}


def test_the_ranking_orders_by_success_then_collisions_then_discomfort_then_time():
    rows = [{"method": "a", "setting": "fov90", "success_rate": 0.9, "collision_rate": 0.1,
             "discomfort_frequency": 0.2, "nav_time": 20.0},
            {"method": "b", "setting": "fov90", "success_rate": 0.9, "collision_rate": 0.05,
             "discomfort_frequency": 0.3, "nav_time": 25.0},
            {"method": "c", "setting": "fov90", "success_rate": 0.0, "collision_rate": 0.0,
             "discomfort_frequency": 0.0, "nav_time": None},  # the stand-still robot: last despite no collision
            {"method": "d", "setting": "fov90", "success_rate": 0.9, "collision_rate": 0.05,
             "discomfort_frequency": 0.3, "nav_time": 25.0},  # ties b
            {"method": "e", "setting": "fov360", "success_rate": 0.1, "collision_rate": 0.9,
             "discomfort_frequency": 0.5, "nav_time": 30.0}]  # alone in its setting
    assert ranks(rows) == [3, 1, 4, 1, 1]


def test_bad_baselines_are_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"baselines: unknown \['rgl'\]"):
        SweepSpec(baselines=("rgl",))
    with pytest.raises(ConfigError, match="baselines: names a method twice"):
        SweepSpec(baselines=("still", "still"))
    with pytest.raises(ConfigError, match="the sweep has no cell"):
        SweepSpec(baselines=())
    # An older sweep.json (no baselines) reads as ORCA only: its cells are the ones it planned.
    old = {k: v for k, v in SweepSpec(settings=("fov90",)).to_dict().items() if k != "baselines"}
    assert [c.name for c in sweep_cells(SweepSpec.from_dict(old))] == ["orca-fov90"]
    assert [c.name for c in sweep_cells(SweepSpec(settings=("fov90",), baselines=("still",), train=("navistar",)))] \
        == ["still-fov90", "navistar-fov90-seed0"]


def test_the_benchmark_cli_takes_the_stand_still_baseline(tmp_path, capsys):
    from navistar.cli import main

    out = tmp_path / "plan"
    assert main(["benchmark", "--out", str(out), "--plan", "--settings", "fov90", "--baselines", "orca", "still",
                 "--episodes", "2"]) == 0
    assert (out / "cells.txt").read_text() == "orca-fov90\nstill-fov90\n"
    with pytest.raises(SystemExit):
        main(["benchmark", "--out", str(out), "--baselines", "rgl"])
    assert "invalid choice: 'rgl'" in capsys.readouterr().err
    # 'none' is the trained rows only, as the flag with no method is; beside a method it is refused.
    for none in (["none"], []):
        none_out = tmp_path / f"none{len(none)}"
        assert main(["benchmark", "--out", str(none_out), "--plan", "--settings", "fov90", "--train", "navistar",
                     "--baselines", *none]) == 0
        assert (none_out / "cells.txt").read_text() == "navistar-fov90-seed0\n"
    assert main(["benchmark", "--out", str(out), "--plan", "--baselines", "none", "orca"]) == 2
    assert "--baselines none cannot be combined with methods (got none orca)" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ the controls
def test_the_control_presets_are_paper_cpu_with_one_change_each():
    base = flat_fields(TrainConfig.preset("paper-cpu").to_dict())
    expected = {
        "paper-cpu-sparse": {"reward.kind": "handcrafted", **{f"env.reward.{k}": v for k, v in SPARSE_REWARD.items()}},
        "paper-cpu-no-prior": {f"reward.{k}": v for k, v in NO_OUTCOME_PRIOR.items()},
        "paper-cpu-handcrafted": {"reward.kind": "handcrafted"},
    }
    for name, changes in expected.items():
        assert name in TRAIN_PRESETS
        cfg = TrainConfig.preset(name)
        mine = flat_fields(cfg.to_dict())
        differing = {k: mine[k] for k in mine if mine[k] != base[k]}
        assert differing == {k: v for k, v in changes.items() if base[k] != v}, (name, differing)
        assert cfg.total_env_steps == 40_000 and cfg.env.history_length == 4 and cfg.time_budget_s is None
    sparse = TrainConfig.preset("paper-cpu-sparse").env.reward
    assert sparse.outcome_only and (sparse.success, sparse.collision, sparse.timeout) == (1.0, -0.25, 0.0)
    assert not TrainConfig.preset("paper-cpu").env.reward.outcome_only


def test_the_controls_are_benchmark_methods_with_rows_of_their_own():
    spec = SweepSpec(settings=("fov360",), preset="paper-cpu", train=("navistar", "star-handcrafted", "star-sparse",
                                                                       "navistar-no-prior"))
    fov360 = next(s for s in SETTINGS if s.name == "fov360")
    labels = {m: method_of(train_config(spec, m, fov360, 0)) for m in spec.train}
    assert labels == {"navistar": "NaviSTAR", "star-handcrafted": "STAR+SAC (handcrafted reward)",
                      "star-sparse": "STAR+SAC (sparse reward)",
                      "navistar-no-prior": "NaviSTAR (no outcome prior, no outcome dominance)"}
    # The benchmark's cells train what the presets train (in the setting's environment, with the cell's seed).
    for method, name in (("star-sparse", "paper-cpu-sparse"), ("navistar-no-prior", "paper-cpu-no-prior"),
                         ("star-handcrafted", "paper-cpu-handcrafted")):
        cell = train_config(spec, method, fov360, 0)
        own = TrainConfig.preset(name)
        assert (cell.env.reward, cell.reward, cell.encoder) == (own.env.reward, own.reward, own.encoder), method
    assert set(METHOD_CHANGES) <= set(TRAINABLE)
    # One switch alone says which.
    one = TrainConfig.preset("paper-cpu").with_overrides(["reward.outcome_prior=false"])
    assert method_of(one) == "NaviSTAR (no outcome prior)"


def test_the_sparse_reward_pays_only_how_an_episode_ends():
    from crowd_env.orca_policy import OrcaPolicy
    from crowd_env.sim import CrowdSimBatch

    env = EnvConfig.from_dict({**preset("crowdnav").to_dict(), "reward": SPARSE_REWARD})
    sim = CrowdSimBatch(env, 8, autoreset=True)
    sim.reset()
    policy, ended, paid = OrcaPolicy(env), [], {"success": 1.0, "collision": -0.25, "timeout": 0.0}
    for _ in range(200):
        step = sim.step(policy(sim.obs))
        running = step.outcome == 0
        assert np.all(step.reward[running] == 0.0)  # no progress, no discomfort: nothing between
        for i, summary in step.episodes:
            assert step.reward[i] == paid[summary.outcome], summary.outcome
            ended.append(summary.outcome)
    assert "success" in ended


def test_the_learned_reward_without_prior_and_dominance_trains_in_one_process(tmp_path):
    from learner.checkpoint import load_checkpoint
    from navistar.runners.serial import train

    cfg = TrainConfig.from_dict({
        "env": {"time_limit": 5.0}, "encoder": {"kind": "mlp", "mlp_width": 16},
        "learner": {"actor_hidden": [32], "critic_hidden": [32], "batch_size": 32, "replay_capacity": 2000},
        "total_env_steps": 320, "num_envs": 4, "warmup_steps": 64, "updates_per_step": 0.25, "eval_interval": 160,
        "eval_episodes": 2, "test_episodes": 0, "eval_num_envs": 2, "cluster": {"publish_every": 10, "num_actors": 1},
        "reward": {"kind": "learned", **NO_OUTCOME_PRIOR, "segment_length": 5, "first_round_steps": 0,
                   "round_every_steps": 80, "queries_per_round": 20, "train_every_labels": 20, "train_epochs": 3,
                   "hidden": [16]}})
    learned = cfg.reward.learned_reward(cfg.env.num_humans + 1, discounted_horizon=cfg.discounted_horizon)
    assert learned.step_clip is None and learned.outcome_bound is None  # r̂ as it is
    summary = train(cfg, tmp_path, progress=False)
    assert summary["reward_model"]["labels"] >= 20
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["reward_version"] >= 1
    assert method_of(TrainConfig.load(tmp_path / "config.json")) == "MLP+SAC (learned reward) (no outcome prior, " \
                                                                      "no outcome dominance)"
    run = read_run(tmp_path)  # validation wrote its curve, the return included
    assert [r["env_steps"] for r in run.rows] == [160.0, 320.0] and all("val_return" in r for r in run.rows)


# --------------------------------------------------------------------------------------------------- F_SC terms
def test_social_terms_add_up_to_the_score():
    from crowd_env.orca_policy import StandStillPolicy
    from navistar.evaluation import run_episodes
    from navistar.metrics import FSC_READINGS, social_score, social_terms

    env = TrainConfig.preset("paper-cpu").env
    episodes = run_episodes(StandStillPolicy(env), env, 16, num_envs=8, progress=False)
    for reading in FSC_READINGS:
        t = social_terms(episodes, reading=reading)
        assert t["f_time"] == 0.0 and t["failure_rate"] == 1.0  # never arrives
        assert 100 * (0.35 * t["f_time"] + 0.65 * t["f_scc"] - 0.25 * t["failure_rate"]) == pytest.approx(
            social_score(episodes, reading=reading))
        if t["intensity"] is not None:
            assert t["f_scc"] == pytest.approx(1 - 0.5 * (t["intensity"] + t["scc_term"]))
            assert t["intensity"] > 1 / (1 + np.e)  # sigmoid(x - 1) > sigmoid(-1) for x > 0: the ceiling's root


# ---------------------------------------------------------------------------------------------- learning curves
def _run(folder, cfg, points):
    folder.mkdir(parents=True)
    cfg.save(folder / "config.json")
    with open(folder / "curve.csv", "w") as fh:
        fh.write("wall_time_s,env_steps,updates,val_success_rate,val_collision_rate,val_timeout_rate,val_nav_time,"
                 "val_social_score,val_return\n")
        for steps, success, ret in points:
            fh.write(f"1,{steps},{steps // 4},{success},0,0,,,{ret}\n")


def test_the_curves_figure_is_the_mean_over_seeds_with_their_range(tmp_path, capsys):
    navistar = TrainConfig.preset("paper-cpu")
    _run(tmp_path / "a" / "s0", navistar.replace(seed=0), [(10_000, 0.2, -5.0), (20_000, 0.6, 1.0),
                                                            (30_000, 0.8, 4.0)])
    _run(tmp_path / "a" / "s1", navistar.replace(seed=1), [(10_000, 0.4, -3.0), (20_000, 0.8, 3.0)])
    _run(tmp_path / "b" / "t1", navistar.with_overrides(["env.history_length=1"]), [(10_000, 0.1, -8.0),
                                                                                   (20_000, 0.3, -2.0)])
    _run(tmp_path / "b" / "hc", TrainConfig.preset("paper-cpu-handcrafted"), [(10_000, 0.5, 2.0), (20_000, 0.9, 6.0)])
    (tmp_path / "b" / "no-validation").mkdir()
    (tmp_path / "b" / "no-validation" / "curve.csv").write_text("wall_time_s,env_steps,updates,val_success_rate\n")
    steps, mean, low, high = band([read_run(tmp_path / "a" / "s0"), read_run(tmp_path / "a" / "s1")],
                                  "val_success_rate")
    assert steps == [10_000, 20_000]  # up to the shorter run's last validation
    assert mean == pytest.approx([0.3, 0.7]) and low == pytest.approx([0.2, 0.6]) and high == pytest.approx([0.4, 0.8])

    from navistar.cli import main

    png = tmp_path / "fig" / "curves.png"
    assert main(["curves", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "NaviSTAR, fov360 [env.history_length=1]: 1 run(s)" in printed, printed
    assert "NaviSTAR, fov360 [env.history_length=4]: 2 run(s)" in printed, printed
    assert "STAR+SAC (handcrafted reward), fov360: 1 run(s)" in printed and "without a validation row" in printed
    import matplotlib.image

    image = matplotlib.image.imread(png)
    assert png.stat().st_size > 20_000 and image.shape[1] > 1000  # two panels
    assert len(np.unique(image.reshape(-1, image.shape[-1]), axis=0)) > 50  # lines, band, text: not a blank canvas

    assert main(["curves", str(tmp_path / "nowhere")]) == 2
    assert "curves:" in capsys.readouterr().err
    assert main(["curves", str(tmp_path / "b" / "no-validation"), "--out", str(tmp_path / "x.png")]) == 2
    assert "no validation rows" in capsys.readouterr().err
    assert main(["curves", str(tmp_path / "a"), "--out", str(tmp_path / "b" / "hc" / "curve.csv" / "x.png")]) == 2
    assert "--out: cannot write" in capsys.readouterr().err


def test_a_resumed_run_keeps_its_curve_columns(tmp_path):
    from navistar.runners.hooks import CURVE_COLUMNS, Validation

    old = ",".join(CURVE_COLUMNS[:-1])  # a curve written before val_return
    (tmp_path / "curve.csv").write_text(old + "\n1,100,25,0.5,0,0.5,,40\n")
    validation = Validation(TrainConfig.from_dict({"eval_interval": 100}), tmp_path)
    assert validation.columns == tuple(old.split(",")) and validation.best == 0.5 and validation.next_at == 200
    (tmp_path / "new").mkdir()
    fresh = Validation(TrainConfig.from_dict({"eval_interval": 100}), tmp_path / "new")
    assert fresh.columns == CURVE_COLUMNS and json.dumps(CURVE_COLUMNS).count("val_return") == 1


def test_the_benchmark_draws_its_trained_cells_curves(tmp_path):
    from navistar.sweep import cell_dir, merge

    spec = SweepSpec(settings=("fov360",), baselines=("still",), train=("navistar",), seeds=(0, 1), episodes=2,
                     preset="paper-cpu")
    cells = sweep_cells(spec)
    fov360 = next(s for s in SETTINGS if s.name == "fov360")
    for cell, scores in zip(cells, ((0.0, 0.0), (0.3, 0.7), (0.5, 0.9)), strict=True):
        folder = cell_dir(tmp_path, cell)
        checkpoint = ""
        if cell.method != "still":  # as a trained cell leaves its run: config, curve (the checkpoint is not read)
            _run(folder / "run", train_config(spec, cell.method, fov360, cell.seed),
                 [(10_000, scores[0], 0.0), (20_000, scores[1], 1.0)])
            checkpoint = str(folder / "run" / "checkpoints" / "last.pt")
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "result.json").write_text(json.dumps({
            "cell": cell.name, **cell.to_dict(), "label": "NaviSTAR" if checkpoint else BASELINES["still"],
            "fov_deg": 360.0, "num_humans": 10, "episodes": 2, "success_rate": scores[1], "collision_rate": 0.0,
            "timeout_rate": 1 - scores[1], "nav_time": None, "discomfort_frequency": 0.1, "social_score": 30.0,
            "checkpoint": checkpoint}))
    merge(tmp_path, spec, cells, progress=False)
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    table = {r["method"]: r for r in read_csv(tmp_path / "table1.csv")}
    assert (table["NaviSTAR"]["rank"], table[BASELINES["still"]]["rank"]) == ("1", "2")
