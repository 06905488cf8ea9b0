"""The SAC agent: shared encoder, actor/critic heads, update step, acting and checkpoints."""

from __future__ import annotations

import copy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SoftUpdate

from crowd_env.config import EnvConfig
from learner.buffer import OBS_KEYS, obs_to_tensors
from learner.checkpoint import load_checkpoint as _read_checkpoint
from learner.checkpoint import save_checkpoint as _write_checkpoint
from learner.config import LearnerConfig
from learner.rewards import EnvironmentReward, RewardFunction, relabel
from learner.sac import ACTOR_FEATURES, FEATURES, build_actor, build_loss, build_qvalue
from networks.config import EncoderConfig, build_encoder

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]


class SacAgent:
    """Soft actor-critic with one observation encoder shared by actor and critics.

    The encoder is trained by the critic loss only; the actor reads detached
    features (SAC-AE / DrQ style, see docs/learner.md). A Polyak-averaged copy
    of the encoder feeds the target Q heads.
    """

    def __init__(
        self,
        env_config: EnvConfig,
        encoder_config: EncoderConfig | None = None,
        learner_config: LearnerConfig | None = None,
        reward_fn: RewardFunction | None = None,
    ) -> None:
        self.env_config = env_config
        self.encoder_config = encoder_config or EncoderConfig()
        self.config = cfg = learner_config or LearnerConfig()
        v_pref = env_config.robot_v_pref
        self.encoder = build_encoder(self.encoder_config, env_config.history_length, env_config.num_humans + 1)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False).eval()
        feature_dim = self.encoder.feature_dim
        self.actor = build_actor(feature_dim, cfg.actor_hidden, v_pref)
        self.loss = build_loss(self.actor, build_qvalue(feature_dim, cfg.critic_hidden), cfg, v_pref)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        self.actor_params = list(self.loss.actor_network_params.values(True, True))
        self.critic_params = [
            *self.loss.qvalue_network_params.values(True, True), *self.encoder.parameters()
        ]
        # Fused Adam: one kernel per optimiser instead of a dozen small ops per parameter tensor.
        self.actor_optim = torch.optim.Adam(self.actor_params, lr=cfg.actor_lr, fused=True)
        self.critic_optim = torch.optim.Adam(self.critic_params, lr=cfg.critic_lr, fused=True)
        self.alpha_optim = torch.optim.Adam([self.loss.log_alpha], lr=cfg.alpha_lr, fused=True)
        self.reward_fn: RewardFunction = reward_fn or EnvironmentReward()
        self.num_updates = 0
        self.loaded_reward_version = 0  # of the checkpoint this agent resumed; kept in later checkpoints

    # ------------------------------------------------------------------ reward
    def set_reward_function(self, reward_fn: RewardFunction) -> None:
        """Use ``reward_fn`` for every later update (no replay relabelling needed)."""
        if not isinstance(reward_fn, RewardFunction):
            raise TypeError(f"reward_fn: expected a RewardFunction (callable with .version), got {reward_fn!r}")
        self.reward_fn = reward_fn

    # ------------------------------------------------------------------ acting
    def encode(self, td: TensorDictBase, target: bool = False) -> torch.Tensor:
        encoder = self.target_encoder if target else self.encoder
        return encoder(td.get("agents"), td.get("visible"), td.get("robot"))

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """Actions (B, 2) float32 for a batched observation dict (or (2,) for a single one)."""
        single = np.ndim(obs["robot"]) == 1
        if single:
            obs = {k: np.asarray(obs[k])[None] for k in OBS_KEYS}
        tensors = obs_to_tensors(obs)
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            features = self.encoder(tensors["agents"], tensors["visible"], tensors["robot"])
        finally:
            self.encoder.train(was_training)
        td = TensorDict({ACTOR_FEATURES: features}, batch_size=[features.shape[0]])
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            action = self.actor(td).get("action").numpy()
        return action[0] if single else action

    def policy(self, deterministic: bool = True) -> Policy:
        """A batched ``obs -> actions`` callable (for ``navistar.evaluation.evaluate_policy``)."""
        return lambda obs: self.act(obs, deterministic=deterministic)

    @torch.no_grad()
    def q_values(self, batch: TensorDictBase) -> torch.Tensor:
        """Q of every head for the batch's (obs, action): (num_qvalue_nets, B); eval mode."""
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            features = self.encode(batch)
        finally:
            self.encoder.train(was_training)
        qnet = self.loss.qvalue_network
        out = []
        for i in range(self.config.num_qvalue_nets):
            td = TensorDict({FEATURES: features, "action": batch.get("action")}, batch_size=batch.batch_size)
            with self.loss.qvalue_network_params[i].to_module(qnet):
                out.append(qnet(td).get("state_action_value").squeeze(-1))
        return torch.stack(out)

    @property
    def alpha(self) -> float:
        return float(self.loss.log_alpha.detach().exp())

    @torch.no_grad()
    def reset_critic(self) -> None:
        """Re-initialise the Q heads, their targets and their optimiser state (PEBBLE after pre-training).

        The encoder is kept: the actor reads its features, and re-drawing them would
        throw away the pre-trained policy along with the Q values of the old reward.
        """
        cfg = self.config
        fresh = build_loss(self.actor, build_qvalue(self.encoder.feature_dim, cfg.critic_hidden), cfg,
                           self.env_config.robot_v_pref)
        for container in ("qvalue_network_params", "target_qvalue_network_params"):
            ours = getattr(self.loss, container)
            for key, value in fresh.qvalue_network_params.items(True, True):
                ours.get(key).data.copy_(value.data)
        for param in self.loss.qvalue_network_params.values(True, True):
            self.critic_optim.state.pop(param, None)  # fresh Adam moments for the heads; the encoder's stay

    # ------------------------------------------------------------------ update
    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One SAC gradient step on ``batch`` (transitions, see learner.buffer); returns stats."""
        cfg = self.config
        reward = relabel(self.reward_fn, batch, cfg.reward_scale)
        self.encoder.train()
        features = self.encode(batch)
        nxt = batch.get("next")
        with torch.no_grad():
            next_actor_features = self.encode(nxt)
            next_features = self.encode(nxt, target=True)
        td = TensorDict(
            {
                FEATURES: features,
                ACTOR_FEATURES: features.detach(),
                "action": batch.get("action"),
                "next": {
                    FEATURES: next_features,
                    ACTOR_FEATURES: next_actor_features,
                    "reward": reward,
                    "done": nxt.get("done"),
                    "terminated": nxt.get("terminated"),
                },
            },
            batch_size=batch.batch_size,
        )
        # Critic (Q heads + encoder).
        loss_q, meta = self.loss.qvalue_v2_loss(td)
        self.critic_optim.zero_grad(set_to_none=True)
        loss_q.backward()
        stats = {"loss_qvalue": float(loss_q.detach()), "td_error": float(meta["td_error"].mean())}
        stats["grad_norm_critic"] = self._clip(self.critic_params)
        self.critic_optim.step()

        # Actor and temperature, on detached features (no gradient into the encoder).
        if self.num_updates % cfg.actor_update_interval == 0:
            td_actor = td.select(FEATURES, ACTOR_FEATURES).detach()
            loss_actor, meta_actor = self.loss.actor_loss(td_actor)
            self.actor_optim.zero_grad(set_to_none=True)
            loss_actor.backward()
            stats["grad_norm_actor"] = self._clip(self.actor_params)
            self.actor_optim.step()
            log_prob = meta_actor["log_prob"]
            loss_alpha = self.loss.alpha_loss(log_prob).mean()
            self.alpha_optim.zero_grad(set_to_none=True)
            loss_alpha.backward()
            self.alpha_optim.step()
            stats.update(loss_actor=float(loss_actor.detach()), loss_alpha=float(loss_alpha.detach()),
                         entropy=float(-log_prob.mean()))

        self.num_updates += 1
        if self.num_updates % cfg.target_update_interval == 0:
            self.target_updater.step()
            self._update_target_encoder()
        stats.update(alpha=self.alpha, reward_mean=float(reward.mean()),
                     reward_version=float(self.reward_fn.version))
        return stats

    def _clip(self, params: list[torch.Tensor]) -> float:
        if self.config.max_grad_norm > 0:
            return float(torch.nn.utils.clip_grad_norm_(params, self.config.max_grad_norm))
        grads = [p.grad for p in params if p.grad is not None]
        return float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))) if grads else 0.0

    @torch.no_grad()
    def _update_target_encoder(self) -> None:
        target = list(self.target_encoder.parameters())
        online = list(self.encoder.parameters())
        if target:
            torch._foreach_lerp_(target, online, self.config.tau)
        for tb, ob in zip(self.target_encoder.buffers(), self.encoder.buffers(), strict=True):
            tb.copy_(ob)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {
            "encoder": self.encoder.state_dict(),
            "target_encoder": self.target_encoder.state_dict(),
            "loss": self.loss.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "alpha_optim": self.alpha_optim.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.encoder.load_state_dict(state["encoder"])
        self.target_encoder.load_state_dict(state["target_encoder"])
        self.loss.load_state_dict(state["loss"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.alpha_optim.load_state_dict(state["alpha_optim"])
        self.num_updates = int(state["num_updates"])

    def save_checkpoint(self, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
        """Atomically write configs, weights, optimisers, temperature and counters (+ ``extra``)."""
        return _write_checkpoint(
            {
                "env_config": self.env_config.to_dict(),
                "encoder_config": self.encoder_config.to_dict(),
                "learner_config": self.config.to_dict(),
                "agent": self.state_dict(),
                # A resumed learner still waiting for reward weights keeps the version it was trained with.
                "reward_version": max(int(self.reward_fn.version), self.loaded_reward_version),
                "extra": extra or {},
            },
            path,
        )

    def load_checkpoint(self, path: str | Path) -> dict[str, Any]:
        """Restore this agent from ``path`` (same configs required).

        Returns the ``extra`` dict, with ``reward_version``: the reward version it was trained with last.
        """
        payload = _read_checkpoint(path)
        for key, mine in (("env_config", self.env_config), ("encoder_config", self.encoder_config),
                          ("learner_config", self.config)):
            if payload[key] != mine.to_dict():
                raise ValueError(f"checkpoint {str(path)!r}: {key} differs from this agent's")
        self.load_state_dict(payload["agent"])
        self.loaded_reward_version = int(payload.get("reward_version", 0))
        return {**payload["extra"], "reward_version": self.loaded_reward_version}

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, reward_fn: RewardFunction | None = None
    ) -> tuple[SacAgent, dict[str, Any]]:
        """Rebuild the agent a checkpoint describes; returns ``(agent, extra)``."""
        payload = _read_checkpoint(path)
        agent = cls(
            EnvConfig.from_dict(payload["env_config"]),
            EncoderConfig.from_dict(payload["encoder_config"]),
            LearnerConfig.from_dict(payload["learner_config"]),
            reward_fn=reward_fn,
        )
        agent.load_state_dict(payload["agent"])
        return agent, payload["extra"]


def load_policy(checkpoint: str | Path, deterministic: bool = True) -> tuple[Policy, EnvConfig]:
    """``(policy, env_config)`` from a checkpoint: a batched obs -> actions callable, CPU, eval mode."""
    agent, _ = SacAgent.from_checkpoint(checkpoint)
    return agent.policy(deterministic=deterministic), agent.env_config
