"""Inspect a trained STAR policy: its attention maps at one step of an episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from crowd_env.cases import Case
from crowd_env.sim import CrowdSimBatch
from learner.agent import SacAgent
from learner.batches import obs_to_tensors
from networks.star import StarEncoder
from runtime.config import ConfigError


def render_attention(checkpoint: str | Path, case_index: int = 0, step: int = 10, out: str | Path = "attention.png",
                     stream: str = "test") -> Path:
    """Play ``case_index`` with the checkpoint's deterministic policy for ``step`` steps (or until the
    episode ends) and write the encoder's attention maps at that observation to ``out`` (PNG)."""
    from networks.attention_plot import plot_attention_maps

    if step < 0:
        raise ConfigError(f"--step: must be >= 0, got {step}")
    agent, _ = SacAgent.from_checkpoint(checkpoint, device="cpu")
    if not isinstance(agent.encoder, StarEncoder):
        raise ConfigError(f"{checkpoint}: encoder kind is {agent.encoder_config.kind!r}; attention maps need 'star'")
    sim = CrowdSimBatch(agent.env_config, 1, autoreset=False)
    obs = sim.reset([Case(stream, case_index)])
    for _ in range(step):
        result = sim.step(agent.act(obs, deterministic=True))
        if result.episodes:
            break
        obs = sim.obs
    tensors = obs_to_tensors({k: np.asarray(v) for k, v in obs.items()})
    agent.encoder.eval()
    with torch.no_grad():
        _, maps = agent.encoder(tensors["agents"], tensors["visible"], tensors["robot"], return_attention=True)
    return Path(plot_attention_maps(maps, 0, out))
