"""The actor's copy of the policy: encoder + tanh-normal head, loaded from ``weights`` messages."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crowd_env.config import EnvConfig
from networks.actor import ACTOR_FEATURES, build_actor
from networks.config import EncoderConfig, build_encoder
from protocol.codec import Message
from protocol.messages import fingerprint


class NetworkPolicy:
    """Inference-only policy network; weights named ``encoder.*`` and ``actor.*`` (see learner.service)."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig, actor_hidden: tuple[int, ...]) -> None:
        self.encoder = build_encoder(encoder_config, env_config.history_length, env_config.num_humans + 1).eval()
        self.actor = build_actor(self.encoder.feature_dim, actor_hidden, env_config.robot_v_pref)
        self.fingerprint = fingerprint({k: tuple(v.shape) for k, v in self._float_state().items()})
        self.version = 0

    def _float_state(self) -> dict[str, torch.Tensor]:
        state = {f"encoder.{k}": v for k, v in self.encoder.state_dict().items()}
        state.update({f"actor.{k}": v for k, v in self.actor.state_dict().items()})
        return {k: v for k, v in state.items() if v.dtype.is_floating_point}

    def load_weights(self, message: Message) -> None:
        """Install a ``weights`` message; ValueError if it was made for another architecture."""
        if message.meta["fingerprint"] != self.fingerprint:
            raise ValueError(f"weights v{message.meta['version']}: architecture fingerprint "
                             f"{message.meta['fingerprint']} does not match this policy's {self.fingerprint}")
        state = self._float_state()
        with torch.no_grad():
            for name, tensor in state.items():
                tensor.copy_(torch.from_numpy(np.array(message.arrays[name])))
        self.version = int(message.meta["version"])

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        features = self.encoder(torch.from_numpy(np.asarray(obs["agents"], dtype=np.float32)),
                                torch.from_numpy(np.asarray(obs["visible"]) != 0),
                                torch.from_numpy(np.asarray(obs["robot"], dtype=np.float32)))
        td = TensorDict({ACTOR_FEATURES: features}, batch_size=[features.shape[0]])
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            return self.actor(td).get("action").numpy()


class ValuePolicy:
    """A value-network baseline's copy (CADRL / SARL; weights named ``value.*``): one-step lookahead, exploring
    epsilon-greedily on the schedule of ``encoder_config`` while training (``deterministic=False``)."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig, gamma: float, seed: int = 0) -> None:
        from networks.value import LookaheadPolicy, build_value_network

        self.encoder_config = encoder_config
        self.value = build_value_network(encoder_config.kind).eval()
        self.lookahead = LookaheadPolicy(self.value, env_config, gamma, seed=seed)
        self.fingerprint = fingerprint({f"value.{k}": tuple(v.shape) for k, v in self.value.state_dict().items()})
        self.version = 0

    def load_weights(self, message: Message) -> None:
        """Install a ``weights`` message; ValueError if it was made for another architecture."""
        if message.meta["fingerprint"] != self.fingerprint:
            raise ValueError(f"weights v{message.meta['version']}: architecture fingerprint "
                             f"{message.meta['fingerprint']} does not match this policy's {self.fingerprint}")
        with torch.no_grad():
            for name, tensor in self.value.state_dict().items():
                tensor.copy_(torch.from_numpy(np.array(message.arrays[f"value.{name}"])))
        self.version = int(message.meta["version"])

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        epsilon = 0.0 if deterministic else self.encoder_config.epsilon(self.version)
        return self.lookahead.act(torch.from_numpy(np.asarray(obs["agents"], dtype=np.float32)),
                                  torch.from_numpy(np.asarray(obs["visible"]) != 0),
                                  torch.from_numpy(np.asarray(obs["robot"], dtype=np.float32)), epsilon).numpy()


def build_policy(env_config: EnvConfig, encoder_config: EncoderConfig, actor_hidden: tuple[int, ...],
                 gamma: float = 0.99, seed: int = 0) -> NetworkPolicy | ValuePolicy:
    """The actor's policy copy for the run's method: SAC's actor, or a value-network baseline's lookahead."""
    if encoder_config.is_value_network:
        return ValuePolicy(env_config, encoder_config, gamma, seed=seed)
    return NetworkPolicy(env_config, encoder_config, actor_hidden)
