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
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss

from learner.config import LearnerConfig

FEATURES = "features"
ACTOR_FEATURES = "actor_features"
ACTION_DIM = 2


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


def action_spec(v_pref: float) -> Bounded:
    return Bounded(-v_pref, v_pref, shape=(ACTION_DIM,), dtype=torch.float32)


def build_actor(feature_dim: int, hidden: tuple[int, ...], v_pref: float) -> ProbabilisticActor:
    """Tanh-normal policy over [vx, vy] in [-v_pref, v_pref]^2, reading ``actor_features``."""
    net = nn.Sequential(
        MLP(in_features=feature_dim, out_features=2 * ACTION_DIM, num_cells=list(hidden),
            activation_class=nn.ReLU),
        NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
    )
    module = TensorDictModule(net, in_keys=[ACTOR_FEATURES], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=action_spec(v_pref),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -v_pref, "high": v_pref},
        return_log_prob=True,
    )


def build_qvalue(feature_dim: int, hidden: tuple[int, ...]) -> ValueOperator:
    return ValueOperator(QHead(feature_dim, hidden), in_keys=[FEATURES, "action"])


def build_loss(actor: ProbabilisticActor, qvalue: ValueOperator, cfg: LearnerConfig, v_pref: float) -> SACLoss:
    """SAC v2 (no V network): twin Q heads (vmap'ed), target Q heads, learned temperature."""
    loss = SACLoss(
        actor,
        qvalue,
        num_qvalue_nets=cfg.num_qvalue_nets,
        loss_function=cfg.loss_function,
        alpha_init=cfg.alpha_init,
        target_entropy="auto" if cfg.target_entropy is None else cfg.target_entropy,
        action_spec=action_spec(v_pref),
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss
