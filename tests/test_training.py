"""The serial placement: a tiny run end to end, resume, presets and config checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from navistar.builders import load_policy
from navistar.runners.serial import train
from navistar.training import TRAIN_PRESETS, TrainConfig
from runtime.config import ConfigError

TINY = {
    "env": {"time_limit": 5.0},
    "encoder": {"kind": "mlp", "mlp_width": 16},
    "learner": {"actor_hidden": [32], "critic_hidden": [32], "batch_size": 32, "replay_capacity": 2000},
    "total_env_steps": 240,
    "num_envs": 4,
    "warmup_steps": 64,
    "updates_per_step": 0.25,
    "eval_interval": 120,
    "eval_episodes": 2,
    "test_episodes": 2,
    "eval_num_envs": 2,
    "cluster": {"publish_every": 10, "num_actors": 1},
}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    config = TrainConfig.from_dict(TINY)
    return config, run_dir, train(config, run_dir, progress=False)


def test_tiny_run_writes_everything(tiny_run):
    config, run_dir, summary = tiny_run
    assert summary["env_steps"] == 240  # 15 messages of num_envs x send_every = 16 transitions
    # Updates start once warmup_steps transitions are stored: (240 - 64) * 0.25 ~ 44.
    assert 40 <= summary["updates"] <= 48
    assert json.loads((run_dir / "replay" / "state.json").read_text())["inserts"] >= 240  # resumable
    assert (run_dir / "checkpoints" / "last.pt").is_file()
    assert (run_dir / "checkpoints" / "best.pt").is_file()
    assert TrainConfig.load(run_dir / "config.json") == config
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    rows = (run_dir / "curve.csv").read_text().splitlines()
    assert rows[0].startswith("wall_time_s,env_steps") and len(rows) == 3
    test = json.loads((run_dir / "test.json").read_text())
    assert test["episodes"] == 2 and 0.0 <= test["success_rate"] <= 1.0
    assert "success rate" in summary["test_table"]
    assert summary["val"]["episodes"] == 2


def test_an_episode_budget_stops_the_run(tmp_path):
    """total_episodes (the paper's budget is 10^4 episodes): the replay counts episode ends, the learner stops."""
    config = TrainConfig.from_dict({**TINY, "total_env_steps": 1_000_000, "total_episodes": 6, "eval_interval": 0,
                                    "test_episodes": 0})
    summary = train(config, tmp_path / "run", progress=False)
    replay_state = json.loads((tmp_path / "run" / "replay" / "state.json").read_text())
    assert replay_state["episodes"] >= 6 and summary["env_steps"] < 1_000  # 4 envs x 20-step episodes: ~ 2 rounds
    assert summary["updates"] > 0  # stopped by the learner's budget check, which reads the replay's count
    with pytest.raises(ConfigError, match=r"^total_episodes:"):
        TrainConfig.from_dict({"total_episodes": 0})


def test_load_policy_from_run(tiny_run):
    _, run_dir, _ = tiny_run
    policy, env_cfg = load_policy(run_dir / "checkpoints" / "last.pt")
    assert env_cfg.time_limit == 5.0
    T, n = env_cfg.history_length, env_cfg.num_humans + 1
    obs = {"agents": np.zeros((3, T, n, 5), np.float32), "visible": np.ones((3, T, n), np.int8),
           "robot": np.zeros((3, 8), np.float32)}
    actions = policy(obs)
    assert actions.shape == (3, 2)
    np.testing.assert_array_equal(actions, policy(obs))  # deterministic


def test_resume_continues_the_run(tiny_run):
    config, run_dir, first = tiny_run
    longer = config.replace(total_env_steps=320, test_episodes=0)
    summary = train(longer, run_dir, resume=True, progress=False)
    assert summary["env_steps"] == 320
    assert summary["episodes"] > 0
    # The replay store persisted with the run: updates go on at once at the replay ratio, (320 - 240) * 0.25.
    assert first["updates"] + 16 <= summary["updates"] <= first["updates"] + 24
    assert summary["wall_time_s"] > first["wall_time_s"]


def test_resume_guards(tiny_run, tmp_path):
    config, run_dir, _ = tiny_run
    with pytest.raises(FileExistsError):
        train(config, run_dir, progress=False)
    with pytest.raises(FileNotFoundError):
        train(config, tmp_path / "empty", resume=True, progress=False)
    changed = config.with_overrides(["learner.gamma=0.9"])
    with pytest.raises(ConfigError, match=r"^learner:"):
        train(changed, run_dir, resume=True, progress=False)


def test_presets_and_validation():
    quick = TrainConfig.quick()
    assert quick.env.num_humans == 5 and quick.env.circle_radius == 4.0 and quick.env.fov_deg == 360.0
    assert TrainConfig.preset("quick", seed=3).seed == 3
    assert set(TRAIN_PRESETS) >= {"default", "quick", "quick-mlp"}
    # The default training is STAR (the method); the MLP encoder is the named ablation on the same settings.
    assert quick.encoder.kind == "star" and quick.encoder.star.spatial_layers == quick.encoder.star.cross_layers == 1
    # ...on NaviSTAR's learned reward with the scripted teacher (the handcrafted reward is the ablation switch),
    # its outcomes scaled by their learned ratio from the handcrafted reward's scale (docs/reward_model.md,
    # "How large the outcomes are").
    assert (quick.reward.kind, quick.reward.scripted_teacher, quick.reward.outcome_scaling,
            quick.reward.outcome_bound) == ("learned", True, "ratio", 30.0)
    from navistar.cli import build_parser

    assert build_parser().parse_args(["train"]).preset == "quick"  # what `navistar train` trains
    ablation = TrainConfig.preset("quick-mlp")
    assert ablation.encoder.kind == "mlp" and ablation.env == quick.env and ablation.reward == quick.reward
    assert ablation.updates_per_step == quick.updates_per_step and ablation.time_budget_s == quick.time_budget_s
    with pytest.raises(ConfigError, match=r"^preset:"):
        TrainConfig.preset("nope")
    with pytest.raises(ConfigError, match=r"^updates_per_step:"):
        TrainConfig(updates_per_step=0.0)
    with pytest.raises(ConfigError, match=r"^learner\.gamma:"):
        TrainConfig.from_dict({"learner": {"gamma": 2.0}})
    assert TrainConfig.from_dict(json.loads(quick.to_json())) == quick
    paper = TrainConfig.preset("navistar")  # the paper's method and scenario
    assert (paper.encoder.kind, paper.encoder.star.d_model, paper.reward.kind) == ("star", 128, "learned")
    assert (paper.env.num_humans, paper.env.circle_radius, paper.env.goal_distance) == (10, 8.0, 18.0)
    # the paper's training settings (lr 4e-5, 10^4 episodes) and PEBBLE's exploration after the ORCA warm-up
    assert (paper.learner.actor_lr, paper.learner.critic_lr, paper.total_episodes) == (4e-5, 4e-5, 10_000)
    assert paper.reward.unsupervised_steps - paper.warmup_steps == 4_000
    assert paper.reward.first_round_due > paper.warmup_steps  # the first labels compare explored behaviour
    with pytest.raises(ConfigError, match="unknown training preset 'paper'"):
        TrainConfig.preset("paper")


def test_the_paper_cpu_preset_is_the_paper_scenario_with_a_window_a_human_like_teacher_and_a_step_budget():
    from reward_model.config import TeacherConfig

    cfg, quick = TrainConfig.preset("paper-cpu"), TrainConfig.quick()
    assert (cfg.env.num_humans, cfg.env.circle_radius, cfg.env.goal_distance, cfg.env.fov_deg) == (10, 8.0, 18.0,
                                                                                                    360.0)
    assert cfg.env.history_length >= 4  # the temporal stage has several keys
    assert cfg.encoder == quick.encoder and cfg.reward.kind == "learned"
    assert cfg.reward.teacher == TeacherConfig.named("human")
    # machine-independent: the env-step budget binds, no wall clock
    assert cfg.time_budget_s is None and cfg.total_env_steps == 40_000
    t1 = TrainConfig.preset("paper-cpu").with_overrides(["env.history_length=1"])  # the ablation, equal updates
    assert t1.total_env_steps * t1.updates_per_step == cfg.total_env_steps * cfg.updates_per_step


def test_serial_learned_reward_with_pebble_pre_training(tmp_path, caplog):
    """reward.kind=learned in one process: explore on state entropy, then the first r̂ resets the Q heads."""
    from learner.checkpoint import load_checkpoint

    config = TrainConfig.from_dict({**TINY, "total_env_steps": 480, "reward": {
        "kind": "learned", "segment_length": 5, "first_round_steps": 0, "unsupervised_steps": 160,
        "round_every_steps": 80, "queries_per_round": 20, "train_every_labels": 20, "train_epochs": 3,
        "hidden": [16]}})
    with caplog.at_level("INFO", logger="navistar"):
        summary = train(config, tmp_path, progress=False)
    resets = [r for r in caplog.records if "Q heads re-initialised" in r.getMessage()]
    assert len(resets) == 1
    assert summary["reward_model"]["labels"] >= 20
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["reward_version"] >= 1
    assert (tmp_path / "reward_model" / "labels.sqlite").is_file()

    caplog.clear()  # resuming a learner already trained on r̂: no exploration phase, no second reset
    with caplog.at_level("INFO", logger="navistar"):
        resumed = train(config.replace(total_env_steps=560, test_episodes=0), tmp_path, resume=True, progress=False)
    assert resumed["env_steps"] == 560
    assert not [r for r in caplog.records if "Q heads re-initialised" in r.getMessage()]
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt")["reward_version"] >= 1


def test_resume_honours_a_new_budget_and_says_so(tmp_path, capsys):
    from navistar.cli import main

    config_path = tmp_path / "tiny.json"
    TrainConfig.from_dict(TINY).save(config_path)
    run_dir = tmp_path / "run"
    assert main(["train", "--serial", "--no-progress", "--config", str(config_path), "--run-dir", str(run_dir)]) == 0
    capsys.readouterr()
    assert main(["train", "--serial", "--no-progress", "--resume", "--minutes", "0.01", "--run-dir", str(run_dir)]) == 0
    out = capsys.readouterr().out
    assert "--resume: the run's total budget is now 0.01 min (wall time summed over resumes; it was none)" in out
    assert TrainConfig.load(run_dir / "config.json").time_budget_s == pytest.approx(0.6)


def test_ctrl_c_inside_an_update_stops_between_steps_with_a_checkpoint(tmp_path, monkeypatch):
    """A SIGINT that lands inside TorchRL's actor loss (inside its exploration-type context manager, which turns
    an exception there into "Converting a tensordict to boolean value") stops the run at the next step: the
    update finishes, the checkpoint is written, KeyboardInterrupt names the signal, and the run resumes."""
    import signal

    from torchrl.objectives import SACLoss

    original = SACLoss.actor_loss
    calls = []

    def interrupted_actor_loss(self, tensordict):
        calls.append(1)
        if len(calls) == 3:  # a Ctrl-C arriving in the middle of the third update
            signal.raise_signal(signal.SIGINT)
        return original(self, tensordict)

    monkeypatch.setattr(SACLoss, "actor_loss", interrupted_actor_loss)
    config = TrainConfig.from_dict({**TINY, "total_env_steps": 1_000_000, "eval_interval": 0, "test_episodes": 0})
    before = signal.getsignal(signal.SIGINT)  # Python's default_int_handler, or SIG_IGN under a background job
    with pytest.raises(KeyboardInterrupt, match="stopped by SIGINT"):
        train(config, tmp_path / "run", progress=False)
    assert signal.getsignal(signal.SIGINT) is before  # restored
    checkpoint = tmp_path / "run" / "checkpoints" / "last.pt"
    assert checkpoint.is_file()
    monkeypatch.setattr(SACLoss, "actor_loss", original)
    summary = train(config.replace(total_env_steps=400), tmp_path / "run", resume=True, progress=False)
    assert summary["updates"] >= 3
