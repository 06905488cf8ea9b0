"""What the learner and the actors share of a policy: its weight names and how the actor head acts.

The learner publishes a policy's parameters by these names (``learner.service.policy_parameters``) and the
actors' copies (``actors.policy``) load them by the same names, so the names are spelled here only:

* an encoder under the tanh-normal actor head (SAC, PPO): ``encoder.*`` and ``actor.*``;
* a value-network baseline (CADRL, SARL): ``value.*``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from networks.actor import ACTOR_FEATURES


def encoder_actor_modules(encoder: nn.Module, actor: nn.Module) -> dict[str, nn.Module]:
    """The named parts of an encoder + actor-head policy."""
    return {"encoder": encoder, "actor": actor}


def value_modules(value: nn.Module) -> dict[str, nn.Module]:
    """The named part of a value-network policy."""
    return {"value": value}


def policy_state(modules: dict[str, nn.Module]) -> dict[str, torch.Tensor]:
    """The floating-point tensors of ``modules`` (their state dicts), named ``<part>.<tensor>``."""
    state = {f"{part}.{name}": tensor for part, module in modules.items()
             for name, tensor in module.state_dict().items()}
    return {name: tensor for name, tensor in state.items() if tensor.dtype.is_floating_point}


def sample_action(actor: nn.Module, features: torch.Tensor, deterministic: bool) -> torch.Tensor:
    """The actor head's action for ``features``: its mode (``deterministic``) or a sample."""
    td = TensorDict({ACTOR_FEATURES: features}, batch_size=[features.shape[0]])
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        return actor(td).get("action")
