"""The policy head shared by the learner and the actors: tanh-normal over [vx, vy] on encoder features."""

from __future__ import annotations

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

ACTOR_FEATURES = "actor_features"
ACTION_DIM = 2


def action_spec(v_pref: float) -> Bounded:
    return Bounded(-v_pref, v_pref, shape=(ACTION_DIM,), dtype=torch.float32)


def build_actor(feature_dim: int, hidden: tuple[int, ...], v_pref: float) -> ProbabilisticActor:
    """Tanh-normal policy over [vx, vy] in [-v_pref, v_pref]^2, reading ``actor_features``."""
    net = nn.Sequential(
        MLP(in_features=feature_dim, out_features=2 * ACTION_DIM, num_cells=list(hidden), activation_class=nn.ReLU),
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
