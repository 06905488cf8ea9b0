"""The observation-encoder interface every policy/value network builds on.

An encoder maps a batch of environment observations (see
``crowd_env.observation`` for the layout) to one feature vector per sample:

    agents  float (B, T, N+1, 5)   [px, py, vx, vy, radius], agent 0 = robot
    visible bool  (B, T, N+1)      observability mask (robot always visible)
    robot   float (B, 8)           [gx, gy, vx, vy, v_pref, radius, cos h, sin h]
    ->      float (B, feature_dim)

Masked (invisible) agents must not influence the output.
"""

from __future__ import annotations

import torch
from torch import nn


class ObservationEncoder(nn.Module):
    """Base class; subclasses set ``feature_dim`` and implement ``forward``."""

    feature_dim: int

    def forward(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError
