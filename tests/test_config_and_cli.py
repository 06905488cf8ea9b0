"""The shared config mechanism and the command line."""

from __future__ import annotations

import json

import pytest

from crowd_env.config import EnvConfig, preset
from navistar.cli import main
from runtime.config import ConfigError, describe


def test_round_trip_through_json(tmp_path):
    cfg = preset("paper-fov90", robot_visible=True)
    cfg.save(tmp_path / "env.json")
    assert EnvConfig.load(tmp_path / "env.json") == cfg


def test_unknown_and_nested_fields_are_named():
    with pytest.raises(ConfigError, match=r"^colour: unknown field"):
        EnvConfig.from_dict({"colour": "red"})
    with pytest.raises(ConfigError, match=r"^reward\.discomfort_dist: must be >= 0"):
        EnvConfig.from_dict({"reward": {"discomfort_dist": -1}})
    with pytest.raises(ConfigError, match=r"^reward\.bonus: unknown field"):
        EnvConfig().with_overrides(["reward.bonus=3"])


def test_overrides_parse_values():
    cfg = EnvConfig().with_overrides(["num_humans=10", "robot_visible=true", "reward.success=5", "arena_size=[22,20]"])
    assert (cfg.num_humans, cfg.robot_visible, cfg.reward.success, cfg.arena_size) == (10, True, 5.0, (22.0, 20.0))
    with pytest.raises(ConfigError, match="key=value"):
        EnvConfig().with_overrides(["num_humans"])


def test_describe_documents_every_field():
    lines = describe(EnvConfig)
    assert any(line.startswith("reward.success = 10.0  # ") for line in lines)
    assert all("  # " in line and not line.endswith("# ") for line in lines)


def test_config_lists_a_presets_values_beside_the_fields_defaults(capsys):
    """`navistar config` prints every field's default and points at the preset navistar train starts from;
    --preset prints that preset's values (the quick preset trains the learned reward, the default is handcrafted)."""
    assert main(["config"]) == 0
    defaults = capsys.readouterr().out
    assert 'reward.kind = "handcrafted"  # ' in defaults and "navistar config --preset quick" in defaults
    assert main(["config", "--preset", "quick"]) == 0
    quick = capsys.readouterr().out
    assert 'reward.kind = "learned"  # ' in quick and "reward.outcome_bound = 30.0  # " in quick
    assert quick.count("\n") == defaults.count("\n")  # the same fields, other values
    assert main(["config", "--preset", "quick", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["reward"]["kind"] == "learned"


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for command in ("evaluate", "render", "config"):
        assert command in out


def test_evaluate_orca_writes_json(tmp_path, capsys):
    path = tmp_path / "orca.json"
    assert main(["evaluate", "--policy", "orca", "--episodes", "6", "--humans", "3", "--fov", "180",
                 "--no-progress", "--json", str(path)]) == 0
    assert "social score F_SC" in capsys.readouterr().out
    data = json.loads(path.read_text())
    for key in ("success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_frequency",
                "social_score", "min_separation", "path_length"):
        assert key in data
    assert data["episodes"] == 6 and data["env"]["fov_deg"] == 180.0
    assert data["success_rate"] + data["collision_rate"] + data["timeout_rate"] == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--humans", "0"], "num_humans: must be > 0"), (["--fov", "361"], "fov_deg"),
     (["--set", "time_step=-1"], "time_step"), (["--policy", "magic"], "--policy"),
     (["--set", "nonsense"], "key=value")],
)
def test_evaluate_bad_input_is_a_clear_error(argv, message, capsys):
    assert main(["evaluate", "--episodes", "1", "--no-progress", *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["evaluate", "--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
    (["evaluate", "--num-envs", "-5"], "argument --num-envs: must be >= 1, got -5"),
    (["render", "--cases", "-1"], "argument --cases: a case index is >= 0, got -1"),
])
def test_bad_counts_are_usage_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_a_run_config_from_an_older_navistar_loads_without_its_retired_fields(tmp_path, caplog):
    from navistar.training import TrainConfig

    data = TrainConfig.quick().to_dict()
    path = tmp_path / "config.json"
    path.write_text(json.dumps({**data, "checkpoint_interval": 10_000, "torch_threads": 2}))
    assert TrainConfig.load(path) == TrainConfig.quick()
    assert "checkpoint_interval (= 10000) is no longer a field and is ignored: checkpoints follow" in caplog.text
    assert "cluster.learner_torch_threads" in caplog.text
    path.write_text(json.dumps({**data, "checkpoint_intervall": 1}))  # a typo is still an error
    with pytest.raises(ConfigError, match="checkpoint_intervall: unknown field"):
        TrainConfig.load(path)


def test_render_writes_gif(tmp_path, capsys):
    assert main(["render", "--cases", "0", "--humans", "2", "--out", str(tmp_path)]) == 0
    gifs = list(tmp_path.glob("*.gif"))
    assert len(gifs) == 1 and gifs[0].stat().st_size > 1000


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--set", "learner.batch_size=100000"], "learner.batch_size: must be <= 65,536 (the most transitions one "
                                                 "sample message carries"),
        (["--set", "num_envs=100000"], "num_envs: must be in [1, 4096], got 100000"),
        (["--set", "num_envs=4000", "--set", "cluster.send_every=40"],
         "num_envs: num_envs x cluster.send_every = 160,000 transitions per message exceeds"),
        (["--set", "env.history_length=64", "--set", "env.num_humans=100", "--set", "env.circle_radius=12",
          "--set", "learner.batch_size=256"], "learner.batch_size: must be <= 246 (the most transitions one sample "
                                              "message carries with T=64 and 101 agents"),
    ],
)
def test_train_refuses_configs_beyond_the_protocols_limits(argv, message, tmp_path, capsys):
    """Checked before anything starts (was: a learner that hung or actors that idled for the whole budget)."""
    assert main(["train", "--run-dir", str(tmp_path / "run"), "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "run").exists()


def test_resume_needs_a_run_with_a_checkpoint(tmp_path, capsys):
    from navistar.training import TrainConfig

    assert main(["train", "--resume", "--run-dir", str(tmp_path)]) == 2
    assert "holds no run (no config.json)" in capsys.readouterr().err
    TrainConfig.quick().save(tmp_path / "config.json")
    assert main(["train", "--resume", "--run-dir", str(tmp_path)]) == 2
    assert "has no checkpoint yet (checkpoints/last.pt)" in capsys.readouterr().err
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "logs").exists()


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"\xff\xfe\x00binary\x89PNG", "not a JSON config (the file is not UTF-8 text)"),
     (b"[1, 2, 3]", "a config must be a JSON object, got list"),
     (b"{nope", "not valid JSON")],
)
def test_a_garbage_config_file_is_one_line(content, message, tmp_path, capsys):
    path = tmp_path / "garbage.json"
    path.write_bytes(content)
    assert main(["train", "--config", str(path), "--run-dir", str(tmp_path / "run")]) == 2
    assert main(["evaluate", "--env-config", str(path), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(message in line for line in err), err


def test_evaluate_the_robot_that_stands_still(tmp_path, capsys):
    """--policy still never moves: it never arrives (so no path length or navigation time is averaged)."""
    path = tmp_path / "still.json"
    assert main(["evaluate", "--policy", "still", "--episodes", "4", "--humans", "3", "--no-progress",
                 "--json", str(path)]) == 0
    assert "Stand still" in capsys.readouterr().out
    data = json.loads(path.read_text())
    assert data["success_rate"] == 0.0 and data["path_length"] is None and data["nav_time"] is None
    assert data["collision_rate"] + data["timeout_rate"] == pytest.approx(1.0)
