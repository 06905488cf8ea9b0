"""Baseline encoder: per-agent MLP, masked mean/max pooling over agents, MLP over time (flattened)."""

from __future__ import annotations

import torch
from torch import nn

from networks.base import ObservationEncoder


class MlpEncoder(ObservationEncoder):
    """Deep-sets style baseline: no attention, no graph; for ablations and speed comparisons."""

    def __init__(self, history_length: int, width: int = 128, agent_features: int = 5, robot_features: int = 8):
        super().__init__()
        self.agent_net = nn.Sequential(nn.Linear(agent_features, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.head = nn.Sequential(
            nn.Linear(2 * width * history_length + robot_features, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU()
        )
        self.feature_dim = width

    def forward(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        mask = visible.unsqueeze(-1).to(agents.dtype)  # (B, T, N+1, 1)
        h = self.agent_net(agents) * mask
        count = mask.sum(dim=2).clamp_min(1.0)
        mean = h.sum(dim=2) / count
        # Invisible agents are excluded from the max by a large negative fill.
        maxed = h.masked_fill(mask == 0, -1e9).amax(dim=2)
        maxed = torch.where(maxed < -1e8, torch.zeros_like(maxed), maxed)
        pooled = torch.cat([mean, maxed], dim=-1).flatten(1)  # (B, T * 2W)
        return self.head(torch.cat([pooled, robot], dim=-1))
