"""Released policies (navistar export-policy): a checkpoint's acting weights alone act as the checkpoint does."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from crowd_env import EnvConfig
from crowd_env.sim import CrowdSimBatch
from learner.checkpoint import CheckpointError, load_checkpoint
from navistar.builders import agent_from_checkpoint, make_agent
from navistar.training import TrainConfig
from networks.config import EncoderConfig, MlpConfig, StarConfig

ENV = EnvConfig(num_humans=3, history_length=2)


@pytest.mark.parametrize("encoder", [EncoderConfig(kind="star", star=StarConfig(d_model=8, num_heads=2, ff_dim=8)),
                                     EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)), EncoderConfig(kind="sarl")])
def test_a_released_policy_acts_as_its_checkpoint_and_cannot_resume(tmp_path, encoder):
    learner = TrainConfig().learner.replace(actor_hidden=(8,), critic_hidden=(8,))
    agent = make_agent(ENV, encoder, learner, seed=3)
    checkpoint = agent.save_checkpoint(tmp_path / "best.pt")
    released = agent.save_policy(tmp_path / "policy.pt")
    assert released.stat().st_size < checkpoint.stat().st_size
    assert "agent" not in load_checkpoint(released) and load_checkpoint(released)["policy"]
    obs = CrowdSimBatch(ENV, 4).reset()
    actions = [agent_from_checkpoint(path, device="cpu")[0].act(obs, deterministic=True)
               for path in (checkpoint, released)]
    np.testing.assert_array_equal(actions[0], actions[1])
    fresh = make_agent(ENV, encoder, learner, seed=4)
    with pytest.raises(CheckpointError, match=r"a released policy .* no run can continue it"):
        fresh.load_checkpoint(released)


def test_export_policy_writes_a_release_and_refuses_to_overwrite_one(tmp_path):
    agent = make_agent(ENV, EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)),
                       TrainConfig().learner.replace(actor_hidden=(8,), critic_hidden=(8,)), seed=0)
    checkpoint = agent.save_checkpoint(tmp_path / "run" / "best.pt")
    out = tmp_path / "release" / "mlp.pt"

    def export():
        return subprocess.run([sys.executable, "-m", "navistar.cli", "export-policy", str(checkpoint), str(out)],
                              capture_output=True, text=True, timeout=120)

    first = export()
    assert first.returncode == 0 and "released policy" in first.stdout, first.stderr
    assert load_checkpoint(out)["extra"]["released_from"] == "best.pt"
    again = export()
    assert again.returncode == 2 and "already exists" in again.stderr and again.stderr.count("\n") == 1
    evaluated = subprocess.run([sys.executable, "-m", "navistar.cli", "evaluate", str(out), "--episodes", "4",
                                "--no-progress"], capture_output=True, text=True, timeout=300)
    assert evaluated.returncode == 0 and "success rate" in evaluated.stdout, evaluated.stderr[-2000:]
