"""The STAR+PPO baseline's agent: TorchRL's ClipPPOLoss over the shared observation encoder.

PPO learns from the transitions of its current policy only. One iteration (run by
:class:`learner.service.OnPolicyWorker`): the learner publishes policy version v, reads the
transitions the actors made with v from the replay, :meth:`PpoAgent.prepare` computes their values,
behaviour log-probabilities and GAE advantages once, then :meth:`PpoAgent.update` takes one minibatch
step at a time, ``ppo.epochs`` passes over the rollout; then v + (updates made) is published and the
rollout dropped. The actor head is SAC's tanh-normal one, so actors act with either learner's weights
unchanged. The encoder feeds both heads and is trained by both losses (SAC's is trained by the critic
only); it runs without dropout, since the probability ratio must compare one function. docs/baselines.md.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import ClipPPOLoss

from crowd_env.config import EnvConfig
from learner.agent import EncoderActorAgent
from learner.batches import OBS_KEYS
from learner.config import LearnerConfig
from learner.rewards import EnvironmentReward, RewardFunction, relabel
from networks.actor import ACTOR_FEATURES, build_actor
from networks.config import EncoderConfig
from networks.encoders import build_encoder

FEATURES = "features"
LOG_PROB = "action_log_prob"  # the behaviour policy's log-probability of the action taken


def successors(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """For each transition of a rollout, the row of the next transition of its episode (-1: not in the rollout).

    Episode ids are unique per actor only, and a transition does not name its actor; the next transition
    of an episode is the one with the same ``episode_id``, ``step`` + 1 and, as its observation, exactly
    this one's next observation (the actor copies that array), which no other actor's transition has.
    """
    def key(episode: int, step: int, agents: np.ndarray, robot: np.ndarray) -> tuple:
        return episode, step, agents.tobytes(), robot.tobytes()

    episode, step = arrays["episode_id"], arrays["step"]
    rows = {key(episode[i], step[i], arrays["agents"][i], arrays["robot"][i]): i for i in range(len(step))}
    return np.array([rows.get(key(episode[i], step[i] + 1, arrays["next_agents"][i], arrays["next_robot"][i]), -1)
                     for i in range(len(step))], np.int64)


def gae(reward: np.ndarray, value: np.ndarray, next_value: np.ndarray, terminated: np.ndarray,
        truncated: np.ndarray, step: np.ndarray, successor: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """Generalised advantage estimates of a rollout of transitions in any order (all arrays (B,)).

    delta = r + gamma V(s') (0 after a collision or an arrival) - V(s); the advantage adds gamma lambda times
    the successor's advantage while the episode goes on and its next transition is in the rollout; otherwise
    the estimate stops at V(s'), as at a timeout (whose s' is the last observation).
    """
    advantage = reward + gamma * (1.0 - terminated) * next_value - value
    chained = (successor >= 0) & (terminated == 0) & (truncated == 0)
    for s in np.unique(step[chained])[::-1]:  # a successor's step is one more: its advantage is final already
        rows = np.flatnonzero(chained & (step == s))
        advantage[rows] += gamma * lam * advantage[successor[rows]]
    return advantage


class PpoAgent(EncoderActorAgent):
    """PPO (clipped surrogate, value loss, optional entropy bonus) with one encoder shared by actor and critic."""

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig | None = None,
                 learner_config: LearnerConfig | None = None, reward_fn: RewardFunction | None = None) -> None:
        self.env_config = env_config
        self.encoder_config = encoder_config or EncoderConfig()
        self.config = cfg = learner_config or LearnerConfig(algorithm="ppo")
        self.device = cfg.resolved_device()
        self.v_pref = env_config.robot_v_pref
        self.encoder = build_encoder(self.encoder_config, env_config.history_length, env_config.num_humans + 1)
        self.encoder.to(self.device).eval()  # no dropout (see the module docstring)
        self.actor = build_actor(self.encoder.feature_dim, cfg.actor_hidden, self.v_pref).to(self.device)
        self.critic = ValueOperator(MLP(in_features=self.encoder.feature_dim, out_features=1,
                                        num_cells=list(cfg.critic_hidden), activation_class=nn.ReLU),
                                    in_keys=[FEATURES]).to(self.device)
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=cfg.ppo.clip,
                                entropy_bonus=cfg.ppo.entropy_coeff > 0, entropy_coeff=cfg.ppo.entropy_coeff or None,
                                critic_coeff=cfg.ppo.critic_coeff or None, normalize_advantage=True,
                                functional=False)
        self.loss.set_keys(sample_log_prob=LOG_PROB)
        self._encode_online, self._encode_target = self._maybe_compile(self.encoder), None
        self.params = [*self.actor.parameters(), *self.critic.parameters(), *self.encoder.parameters()]
        self.optimizer = torch.optim.Adam([
            {"params": list(self.actor.parameters()), "lr": cfg.actor_lr},
            {"params": [*self.critic.parameters(), *self.encoder.parameters()], "lr": cfg.critic_lr},
        ])
        self.reward_fn: RewardFunction = reward_fn or EnvironmentReward()
        self.num_updates = 0
        self.loaded_reward_version = 0

    def _inside(self, action: torch.Tensor) -> torch.Tensor:
        # A tanh-normal puts no density on the bounds, where a float32 sample can land: score them just inside.
        bound = self.v_pref * (1.0 - 1e-5)
        return action.clamp(-bound, bound)

    @torch.no_grad()
    def prepare(self, batch: TensorDictBase, arrays: dict[str, np.ndarray]) -> TensorDict:
        """The rollout ``batch`` (learner.batches; ``arrays``: the same transitions in the protocol's layout)
        with what the minibatch updates read: ``action_log_prob``, ``advantage`` and ``value_target``."""
        cfg = self.config
        reward = relabel(self.reward_fn, batch, cfg.reward_scale).squeeze(-1).cpu().numpy()
        batch = batch.to(self.device)
        features, next_features = self.encode(batch), self.encode(batch.get("next"))
        value = self.critic(TensorDict({FEATURES: features}, batch_size=batch.batch_size)).get("state_value")
        next_value = self.critic(TensorDict({FEATURES: next_features}, batch_size=batch.batch_size)).get("state_value")
        action = self._inside(batch.get("action"))
        dist = self.actor.get_dist(TensorDict({ACTOR_FEATURES: features}, batch_size=batch.batch_size))
        advantage = gae(reward, value.squeeze(-1).cpu().numpy(), next_value.squeeze(-1).cpu().numpy(),
                        np.asarray(arrays["terminated"], np.float32), np.asarray(arrays["truncated"], np.float32),
                        np.asarray(arrays["step"]), successors(arrays), cfg.gamma, cfg.ppo.gae_lambda)
        advantage = torch.as_tensor(advantage, dtype=torch.float32, device=self.device).unsqueeze(-1)
        return TensorDict({**{k: batch.get(k) for k in OBS_KEYS}, "action": action, LOG_PROB: dist.log_prob(action),
                           "advantage": advantage, "value_target": advantage + value,
                           "reward": torch.as_tensor(reward, device=self.device)},
                          batch_size=batch.batch_size)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One PPO step on a minibatch of a prepared rollout (:meth:`prepare`)."""
        batch = batch.to(self.device)
        features = self.encode(batch)
        td = TensorDict({FEATURES: features, ACTOR_FEATURES: features, "action": batch.get("action"),
                         LOG_PROB: batch.get(LOG_PROB), "advantage": batch.get("advantage"),
                         "value_target": batch.get("value_target")}, batch_size=batch.batch_size)
        out = self.loss(td)
        present = set(out.keys())  # (a TensorDict has no `in`)
        total = sum(out[k] for k in ("loss_objective", "loss_critic", "loss_entropy") if k in present)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        stats = {k: out[k].detach() for k in ("loss_objective", "loss_critic", "entropy", "kl_approx",
                                              "clip_fraction", "explained_variance") if k in present}
        stats["grad_norm"] = self._clip(self.params)
        self.optimizer.step()
        self.num_updates += 1
        stats["reward_mean"] = batch.get("reward").float().mean()
        values = torch.stack([v.float().mean().reshape(()) for v in stats.values()]).tolist()
        return {**dict(zip(stats, values, strict=True)), "reward_version": float(self.reward_fn.version)}

    @torch.no_grad()
    def reset_critic(self) -> None:
        """Re-draw the value head and forget its optimiser moments."""
        for layer in self.critic.modules():
            if isinstance(layer, nn.Linear):
                layer.reset_parameters()
        for param in self.critic.parameters():
            self.optimizer.state.pop(param, None)

    def state_dict(self) -> dict[str, Any]:
        return {"encoder": self.encoder.state_dict(), "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(), "optimizer": self.optimizer.state_dict(),
                "num_updates": self.num_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.encoder.load_state_dict(state["encoder"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
