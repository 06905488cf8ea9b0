"""The value-network baselines' learner (CADRL, SARL): V(s) by TD(0) on replayed transitions.

CrowdNav trains these networks in two stages: imitation of ORCA (regression on the discounted returns of
3,000 demonstration episodes), then RL, where each visited state's target is its reward plus the discounted
target network's value of the next one, ``gamma ** (dt * v_pref)`` per step, fitted by SGD (momentum 0.9)
on an MSE loss. Here both stages are that same TD(0) regression on the run's replay: the ORCA warm-up's
transitions come first (they evaluate ORCA, as the imitation targets do) and the actors' epsilon-greedy
lookahead transitions follow. The target network follows by Polyak averaging (``learner.tau``) instead of
a copy every 50 episodes. docs/baselines.md.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from crowd_env.config import EnvConfig
from learner.agent import AgentBase
from learner.batches import OBS_KEYS, obs_to_tensors
from learner.config import LearnerConfig
from learner.rewards import EnvironmentReward, RewardFunction, relabel
from networks.config import EncoderConfig
from networks.policy import value_modules
from networks.value import LookaheadPolicy, build_value_network


class ValueAgent(AgentBase):
    """A CADRL or SARL value network (``encoder.kind``), its target copy and SGD; acts by lookahead."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig | None = None,
                 learner_config: LearnerConfig | None = None, reward_fn: RewardFunction | None = None) -> None:
        self.env_config = env_config
        self.encoder_config = encoder_config or EncoderConfig(kind="sarl")
        if not self.encoder_config.is_value_network:
            raise ValueError(f"ValueAgent: encoder.kind must be cadrl or sarl, got {self.encoder_config.kind!r}")
        self.config = cfg = learner_config or LearnerConfig()
        self.device = cfg.resolved_device()
        self.value = build_value_network(self.encoder_config.kind).to(self.device)
        self.target_value = copy.deepcopy(self.value).requires_grad_(False).eval()
        self.optimizer = torch.optim.SGD(self.value.parameters(), lr=cfg.critic_lr, momentum=0.9)
        self.reward_fn: RewardFunction = reward_fn or EnvironmentReward()
        self.num_updates = 0
        self.loaded_reward_version = 0
        self.lookahead = LookaheadPolicy(self.value, env_config, cfg.gamma)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One TD(0) regression step: V(s) toward r + gamma V_target(s') (0 after a collision or arrival)."""
        cfg = self.config
        reward = relabel(self.reward_fn, batch, cfg.reward_scale).to(self.device)
        batch = batch.to(self.device)
        nxt = batch.get("next")
        with torch.no_grad():
            following = self.target_value(nxt.get("agents"), nxt.get("visible"), nxt.get("robot"))
            target = reward + cfg.gamma * following * (~nxt.get("terminated")).float()
        value = self.value(batch.get("agents"), batch.get("visible"), batch.get("robot"))
        loss = torch.nn.functional.mse_loss(value, target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.value.parameters(), cfg.max_grad_norm or float("inf"))
        self.optimizer.step()
        self.num_updates += 1
        if self.num_updates % cfg.target_update_interval == 0:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.target_value.parameters()), list(self.value.parameters()), cfg.tau)
        stats = torch.stack([loss.detach(), value.detach().mean(), grad_norm.float(), reward.mean()]).tolist()
        return {**dict(zip(("loss_value", "value_mean", "grad_norm_critic", "reward_mean"), stats, strict=True)),
                "reward_version": float(self.reward_fn.version)}

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        return value_modules(self.value)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """The best lookahead action (B, 2) (or (2,)); the learner's own acting never explores."""
        single = np.ndim(obs["robot"]) == 1
        if single:
            obs = {k: np.asarray(obs[k])[None] for k in OBS_KEYS}
        t = TensorDict(obs_to_tensors(obs), batch_size=[np.shape(obs["robot"])[0]]).to(self.device)
        self.value.eval()
        try:
            action = self.lookahead.act(t.get("agents"), t.get("visible"), t.get("robot")).cpu().numpy()
        finally:
            self.value.train()
        return action[0] if single else action

    @torch.no_grad()
    def reset_critic(self) -> None:
        """Re-draw the value network and its target (PEBBLE's critic reset, should a learned reward be used)."""
        fresh = build_value_network(self.encoder_config.kind).to(self.device)
        self.value.load_state_dict(fresh.state_dict())
        self.target_value.load_state_dict(fresh.state_dict())
        self.optimizer.state.clear()

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value.state_dict(), "target_value": self.target_value.state_dict(),
                "optimizer": self.optimizer.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.value.load_state_dict(state["value"])
        self.target_value.load_state_dict(state["target_value"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
