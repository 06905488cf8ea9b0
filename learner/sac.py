"""The TorchRL pieces of the learner: actor and Q heads on encoder features, and the SAC loss.

The observation encoder is *not* part of these modules: the agent encodes the
batch once, writes the features into the TensorDict and the heads read them
(see docs/learner.md, "Encoder sharing"):

    "features"        encoder(obs), with gradient  -> read by the Q heads
    "actor_features"  the same features, detached  -> read by the actor
    ("next", "features")        target encoder(next obs)  -> target Q heads
    ("next", "actor_features")  online encoder(next obs)  -> next action

Because the Q heads are small MLPs on a feature vector, TorchRL's vmap over
the stacked twin-Q parameters applies to them only; the encoder (attention,
dropout) never runs under vmap.
"""

from __future__ import annotations

import torch
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import SACLoss

from learner.config import LearnerConfig
from networks.actor import ACTION_DIM, ACTOR_FEATURES, action_spec, build_actor

__all__ = ["ACTOR_FEATURES", "FEATURES", "QHead", "build_actor", "build_loss", "build_qvalue"]

FEATURES = "features"


class QHead(nn.Module):
    """Q(features, action) -> (B, 1)."""

    def __init__(self, feature_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.net = MLP(
            in_features=feature_dim + ACTION_DIM, out_features=1, num_cells=list(hidden),
            activation_class=nn.ReLU,
        )

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([features, action], dim=-1))


def build_qvalue(feature_dim: int, hidden: tuple[int, ...]) -> ValueOperator:
    return ValueOperator(QHead(feature_dim, hidden), in_keys=[FEATURES, "action"])


def build_loss(actor: ProbabilisticActor, qvalue: ValueOperator, cfg: LearnerConfig, v_pref: float) -> SACLoss:
    """SAC v2 (no V network): twin Q heads (vmap'ed), target Q heads, learned temperature."""
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=cfg.sac.num_qvalue_nets,
        loss_function=cfg.sac.loss_function,
        alpha_init=cfg.sac.alpha_init,
        target_entropy="auto" if cfg.sac.target_entropy is None else cfg.sac.target_entropy,
        action_spec=action_spec(v_pref),
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss
