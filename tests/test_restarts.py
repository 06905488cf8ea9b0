"""Restarts that lose nothing and say everything (issue 31): policy versions across a learner restart, a learner
that survives a read-only run folder, resumed accounting."""

from __future__ import annotations

import logging

import pytest
import torch

from crowd_env import EnvConfig
from learner import LearnerConfig, SacAgent
from learner.config import LearnerLoopConfig
from learner.main import LearnerLoop
from learner.service import LearnerWorker
from networks.config import EncoderConfig
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0)
ENCODER = EncoderConfig(kind="mlp", mlp_width=8)
LEARNER = LearnerConfig(actor_hidden=(16,), critic_hidden=(16,), batch_size=16, replay_capacity=256)


@pytest.fixture(scope="module")
def hub():
    return random_experience(ENV, 128, seed=3)


def learner_loop(hub, checkpoint, writer=None, publish_every: int = 5) -> LearnerLoop:
    torch.manual_seed(0)
    agent = SacAgent(ENV, ENCODER, LEARNER)
    worker = LearnerWorker(agent, hub, hub, publish_every=publish_every, sample_timeout_s=0.0)
    cfg = LearnerLoopConfig(checkpoint_every_updates=20, checkpoint_every_s=1e9, publish_every=publish_every,
                            log_every_updates=1)
    return LearnerLoop(agent, worker, cfg, checkpoint, report=lambda state, stats: None,
                       reject=lambda kind, text: None, writer=writer)


def steps(loop: LearnerLoop, n: int) -> None:
    for _ in range(n):
        assert loop.step()


def test_policy_versions_never_go_back_across_learner_restarts(hub, tmp_path):
    """A learner killed 15 updates after its checkpoint restarts from it: its weights must still be newer than
    what the actors hold (they ignore a version they have passed), so they act with them at once."""
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    actor_weights = hub.weights_source("policy")  # what an actor keeps: the newest version it has seen
    first = learner_loop(hub, checkpoint)
    steps(first, 35)  # checkpoint at 20; versions 5 ... 35 published
    assert actor_weights.latest().meta["version"] == 35
    del first  # SIGKILL: no final checkpoint

    second = learner_loop(hub, checkpoint)
    assert second.restore() and second.agent.num_updates == 20
    assert second.stats()["policy_version"] == 35  # what the actors hold: no negative policy lag while it catches up
    steps(second, 5)  # the first publication of the restarted learner
    fresh = actor_weights.latest()
    assert fresh is not None and fresh.meta["version"] > 35
    steps(second, 15)  # 40 updates: checkpoint, its version offset kept in it
    version = actor_weights.latest().meta["version"]
    del second

    published = checkpoint.with_name("published.json")
    published.unlink()  # even without the record the checkpoint's offset keeps later versions above its own
    third = learner_loop(hub, checkpoint)
    assert third.restore() and third.agent.num_updates == 40
    steps(third, 5)
    assert actor_weights.latest().meta["version"] > version


def test_a_fresh_learner_restarted_before_its_first_checkpoint_continues_the_versions(hub, tmp_path):
    checkpoint = tmp_path / "checkpoints" / "last.pt"
    first = learner_loop(hub, checkpoint)
    steps(first, 5)
    assert not checkpoint.exists()
    second = learner_loop(hub, checkpoint)
    assert not second.restore()  # nothing to resume from ...
    steps(second, 5)
    assert second.worker.policy_version > 5  # ... but its versions still pass its predecessor's


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the raw writer's thread dies
def test_a_tensorboard_writer_that_fails_costs_curve_points_not_the_learner(hub, tmp_path, caplog):
    """The run folder turns read-only (or full) under TensorBoard's open event file: the learner warns once,
    trains on, and writes TensorBoard again when the disk is back."""
    from torch.utils.tensorboard import SummaryWriter

    from learner.main import GuardedWriter

    tb = tmp_path / "tb"
    raw = SummaryWriter(str(tb))
    raw.add_scalar("x", 1.0, 0)
    raw.flush()
    events = next(tb.glob("events.out.tfevents.*"))
    events.unlink()
    events.mkdir()  # every later flush of this event file fails with an OSError, as on a read-only disk
    raw.add_scalar("x", 2.0, 1)
    with pytest.raises(OSError):
        raw.flush()  # what killed the learner (issue 31)

    broken = SummaryWriter(str(tb))
    broken_events = next(p for p in tb.glob("events.out.tfevents.*") if p != events)
    broken_events.unlink()
    broken_events.mkdir()
    reopened: list[SummaryWriter] = []

    def reopen() -> SummaryWriter:
        reopened.append(SummaryWriter(str(tmp_path / "tb2")))
        return reopened[-1]

    writer = GuardedWriter(broken, reopen=reopen, retry_s=0.0)
    loop = learner_loop(hub, tmp_path / "checkpoints" / "last.pt", writer=writer)
    with caplog.at_level(logging.WARNING, logger="navistar.learner"):
        for _ in range(3):
            assert loop.step()
            writer.flush()
    warnings = [r.getMessage() for r in caplog.records if "TensorBoard write failed" in r.getMessage()]
    assert len(warnings) == 1 and "training continues" in warnings[0], warnings
    assert loop.agent.num_updates == 3 and reopened  # trained on; a new writer replaced the broken one
    writer.close()
    assert any((tmp_path / "tb2").glob("events.out.tfevents.*"))
