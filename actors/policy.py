"""The actor's copies of a policy, loaded from ``weights`` messages: an encoder + tanh-normal head (SAC, PPO) or
a value network's lookahead (CADRL, SARL). Which one a run uses is its method builder's choice
(``navistar.builders``); the weight names and the head's acting are :mod:`networks.policy`'s, shared with the
learner."""

from __future__ import annotations

import numpy as np
import torch

from crowd_env.config import EnvConfig
from networks.actor import build_actor
from networks.config import EncoderConfig
from networks.encoders import build_encoder
from networks.policy import encoder_actor_modules, policy_state, sample_action, value_modules
from protocol.codec import Message
from protocol.messages import fingerprint


class _LoadsWeights:
    """Installs ``weights`` messages into the parts :meth:`policy_modules` names (networks.policy)."""

    fingerprint: str
    version: int

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        raise NotImplementedError

    def _float_state(self) -> dict[str, torch.Tensor]:
        return policy_state(self.policy_modules())

    def load_weights(self, message: Message) -> None:
        """Install a ``weights`` message; ValueError if it was made for another architecture."""
        if message.meta["fingerprint"] != self.fingerprint:
            raise ValueError(f"weights v{message.meta['version']}: architecture fingerprint "
                             f"{message.meta['fingerprint']} does not match this policy's {self.fingerprint}")
        with torch.no_grad():
            for name, tensor in self._float_state().items():
                tensor.copy_(torch.from_numpy(np.array(message.arrays[name])))
        self.version = int(message.meta["version"])


class NetworkPolicy(_LoadsWeights):
    """Inference-only policy network; weights named ``encoder.*`` and ``actor.*`` (networks.policy)."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig, actor_hidden: tuple[int, ...]) -> None:
        self.encoder = build_encoder(encoder_config, env_config.history_length, env_config.num_humans + 1).eval()
        self.actor = build_actor(self.encoder.feature_dim, actor_hidden, env_config.robot_v_pref)
        self.fingerprint = fingerprint({k: tuple(v.shape) for k, v in self._float_state().items()})
        self.version = 0

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        return encoder_actor_modules(self.encoder, self.actor)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        features = self.encoder(torch.from_numpy(np.asarray(obs["agents"], dtype=np.float32)),
                                torch.from_numpy(np.asarray(obs["visible"]) != 0),
                                torch.from_numpy(np.asarray(obs["robot"], dtype=np.float32)))
        return sample_action(self.actor, features, deterministic).numpy()


class ValuePolicy(_LoadsWeights):
    """A value-network baseline's copy (CADRL / SARL; weights named ``value.*``): one-step lookahead, exploring
    epsilon-greedily on the schedule of ``encoder_config`` while training (``deterministic=False``)."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig, gamma: float, seed: int = 0) -> None:
        from networks.value import LookaheadPolicy, build_value_network

        self.encoder_config = encoder_config
        self.value = build_value_network(encoder_config.kind).eval()
        self.lookahead = LookaheadPolicy(self.value, env_config, gamma, seed=seed)
        self.fingerprint = fingerprint({k: tuple(v.shape) for k, v in self._float_state().items()})
        self.version = 0

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        return value_modules(self.value)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        epsilon = 0.0 if deterministic else self.encoder_config.epsilon(self.version)
        return self.lookahead.act(torch.from_numpy(np.asarray(obs["agents"], dtype=np.float32)),
                                  torch.from_numpy(np.asarray(obs["visible"]) != 0),
                                  torch.from_numpy(np.asarray(obs["robot"], dtype=np.float32)), epsilon).numpy()
