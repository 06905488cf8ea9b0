"""Failures are loud: full or read-only disks, a run that trains nothing (tmpfs mounts made by the test)."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.supervisor import Supervisor
from navistar.cli import main
from protocol import Keys
from runtime.files import WriteError
from tests.conftest import free_port

pytestmark = pytest.mark.cluster  # Zenoh sessions or role processes (run the fast tests with -m 'not cluster')


@pytest.fixture
def small_disk(tmp_path):
    """A 2 MiB tmpfs at tmp_path/disk (skipped where this machine does not let the test mount one)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mount)], capture_output=True,
                              text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"cannot mount a tmpfs here: {err}")
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-R", "-l", str(mount)], check=False)


def fill(disk: Path, leave: int = 0) -> None:
    """Fill ``disk`` until no more than about ``leave`` bytes are free."""
    fd = os.open(disk / "filler", os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError as err:
        assert err.errno == errno.ENOSPC
    finally:
        os.close(fd)
    if leave:
        size = (disk / "filler").stat().st_size
        os.truncate(disk / "filler", max(0, size - leave))


def remount_read_only(disk: Path) -> None:
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)


def test_train_on_a_full_disk_is_one_line_and_leaves_nothing(small_disk, capsys):
    fill(small_disk)
    run_dir = small_disk / "run"
    assert main(["train", "--run-dir", str(run_dir), "--no-progress"]) == 2  # refused at start, as bad input is
    err = capsys.readouterr().err
    assert err == f"navistar train: error: disk full writing {run_dir / 'config.json'}\n"
    assert not run_dir.exists()


def test_checkpoint_on_a_full_disk_keeps_the_previous_one(small_disk):
    from crowd_env import EnvConfig
    from learner import LearnerConfig, SacAgent, load_checkpoint
    from networks.config import EncoderConfig, MlpConfig

    agent = SacAgent(EnvConfig(), EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)),
                     LearnerConfig(actor_hidden=(8,), critic_hidden=(8,), batch_size=8, replay_capacity=8))
    path = agent.save_checkpoint(small_disk / "last.pt")
    before = path.read_bytes()
    fill(small_disk, leave=2048)
    agent.num_updates = 7
    with pytest.raises(WriteError, match=f"^disk full writing {path}$"):
        agent.save_checkpoint(path)
    assert path.read_bytes() == before and load_checkpoint(path)["agent"]["num_updates"] == 0
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "last.pt"]  # no temporary file left


def test_read_only_config_write_names_the_cause(small_disk):
    from navistar.training import TrainConfig

    remount_read_only(small_disk)
    with pytest.raises(WriteError, match=r"^read-only file system: cannot write .*config\.json$"):
        TrainConfig.quick().save(small_disk / "config.json")


def test_supervisor_survives_a_curve_it_cannot_write(small_disk, caplog):
    curve = small_disk / "cluster_curve.csv"
    sup = Supervisor(Keys("ro"), f"tcp/127.0.0.1:{free_port()}", [], progress=False, curve_path=curve,
                     curve_every_s=0.0)
    try:
        sup.monitor.log_curve()
        assert len(curve.read_text().splitlines()) == 2
        remount_read_only(small_disk)
        sup.monitor.log_curve()  # no exception: a warning, and training would go on
        sup.monitor.log_curve()
    finally:
        sup.shutdown()
    warnings = [r for r in caplog.records if "cannot write" in r.getMessage()]
    assert len(warnings) == 1, [r.getMessage() for r in caplog.records]


def test_a_run_without_actors_that_trains_nothing_fails(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--actors", "0", "--minutes", "0.15", "--run-dir",
           str(run_dir), "--no-progress", "--set", "encoder.kind=mlp", "--set", "reward.kind=handcrafted",
           "--set", "test_episodes=0"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "the run trained nothing (0 updates, 0 env steps)" in done.stderr


def test_replay_refuses_a_buffer_the_disk_cannot_hold(small_disk):
    from protocol.schemas import transition_bytes
    from replay.store import ReplayConfig, ReplayStore

    with pytest.raises(OSError, match=r"replay: 100,000 transitions need 35 MiB of memory-mapped storage in .* but "
                                      r"only 2 MiB are free; lower learner.replay_capacity"):
        ReplayStore(ReplayConfig(capacity=100_000, min_size_to_sample=1), small_disk / "replay",
                    transition_bytes=transition_bytes(1, 6))


def test_a_crash_looping_role_ends_the_run_with_its_reason(small_disk):
    """The replay cannot get its storage on a 2 MiB disk: after 3 quick exits the supervisor stops, says why."""
    run_dir = small_disk / "run"
    # A 5-minute budget that a working crash-loop check never reaches: on a loaded host the three starts of the
    # replay took 43 s of the 50 s once allowed inside a 1-minute budget, and 96 s beside another xdist worker.
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--minutes", "5", "--run-dir", str(run_dir),
           "--no-progress", "--set", "encoder.kind=mlp", "--set", "reward.kind=handcrafted", "--set", "test_episodes=0",
           "--set", "cluster.restart_delay_s=0.2", "--set", "learner.replay_capacity=100000"]
    started = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert done.returncode != 0
    assert time.monotonic() - started < 240  # not the whole 5-minute budget
    out = done.stdout + done.stderr
    assert "replay/replay-0 crash-loops (3 exits within 10 s of starting); not restarting it" in out, out
    assert "only 2 MiB are free; lower learner.replay_capacity" in out, out
    from tests.conftest import processes_mentioning

    assert processes_mentioning(str(run_dir)) == []


@pytest.mark.parametrize("failure", ["full", "read-only"])
def test_learner_stops_cleanly_when_its_checkpoint_can_no_longer_be_written(small_disk, failure):
    """Disk fills (or turns read-only) mid-run: the learner names the cause and the file, the previous checkpoint
    stays, the run exits 1 and no process outlives it (the supervisor survives its own failing curve writes)."""
    from learner import load_checkpoint
    from tests.conftest import processes_mentioning

    run_dir = small_disk / "run"
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--minutes", "2", "--run-dir", str(run_dir), "--no-progress",
           "--set", "encoder.kind=mlp", "--set", "reward.kind=handcrafted", "--set", "encoder.mlp_width=16",
           "--set", "learner.actor_hidden=[64]",
           "--set", "learner.critic_hidden=[64]", "--set", "learner.batch_size=32", "--set", "warmup_steps=200",
           "--set", "learner.replay_capacity=1000", "--set", "cluster.checkpoint_every_updates=20",
           "--set", "test_episodes=0", "--set", "cluster.num_actors=1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    last = run_dir / "checkpoints" / "last.pt"
    try:
        deadline = time.monotonic() + 60
        while not last.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert last.exists(), "no first checkpoint"
        time.sleep(0.5)
        before = load_checkpoint(last)["agent"]["num_updates"]
        size = last.stat().st_size
        if failure == "full":
            fill(small_disk, leave=min(size // 2, 48 * 1024))  # room for log lines, not for a checkpoint
        else:  # the run's files are open, so the disk cannot be remounted: make checkpoints/ a read-only bind mount
            folder = str(last.parent)
            subprocess.run(["mount", "--bind", folder, folder], check=True)
            subprocess.run(["mount", "-o", "remount,bind,ro", folder], check=True)
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out
    expected = f"disk full writing {last}" if failure == "full" else f"read-only file system: cannot write {last}"
    assert expected in out, out
    assert load_checkpoint(last)["agent"]["num_updates"] >= before  # still a whole, loadable checkpoint
    assert not [p for p in last.parent.iterdir() if ".tmp-" in p.name]  # no temporary file left
    assert processes_mentioning(str(run_dir)) == []


def test_a_role_that_cannot_start_exits_at_once_with_one_line(tmp_path):
    """A learner asked for a GPU this machine lacks exits 2 with the field named (no half-alive process)."""
    import torch

    from navistar.training import TrainConfig

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    run_dir = tmp_path / "run"
    TrainConfig.quick().with_overrides(["learner.device=cuda"]).save(run_dir / "config.json")
    cmd = [sys.executable, "-m", "navistar.cli", "learner", "--run-dir", str(run_dir), "--connect",
           f"tcp/127.0.0.1:{free_port()}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith("navistar learner: error: device: 'cuda' requested but")
