"""Learner agents: the shared base (reward function, acting, checkpoints) and the SAC agent (shared encoder,
actor/critic heads, update step); the value-network baselines' agent is learner.value."""

from __future__ import annotations

import contextlib
import copy
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import SoftUpdate

from crowd_env.config import EnvConfig
from learner.batches import OBS_KEYS, obs_to_tensors
from learner.checkpoint import CheckpointError
from learner.checkpoint import load_checkpoint as _read_checkpoint
from learner.checkpoint import save_checkpoint as _write_checkpoint
from learner.config import LearnerConfig
from learner.flat import FlatParameters, clip_flat_grads, flat_grad_norm
from learner.rewards import EnvironmentReward, RewardFunction, relabel
from learner.sac import ACTOR_FEATURES, FEATURES, build_actor, build_loss, build_qvalue
from networks.config import EncoderConfig
from networks.encoders import build_encoder
from networks.policy import encoder_actor_modules, sample_action
from runtime.config import flat_fields

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]
log = logging.getLogger("navistar.learner")


class AgentBase:
    """What every learner agent shares (SAC here, the value-network baselines in learner.value): the reward
    function it relabels batches with, acting as a policy, and checkpoints of configs + state.

    A subclass sets ``env_config``, ``encoder_config``, ``config`` (LearnerConfig), ``reward_fn``,
    ``num_updates`` and ``loaded_reward_version``, and implements ``update``, ``act``, ``reset_critic``,
    ``state_dict`` and ``load_state_dict``.
    """

    env_config: EnvConfig
    encoder_config: EncoderConfig
    config: LearnerConfig
    reward_fn: RewardFunction
    num_updates: int
    loaded_reward_version: int

    def __init__(self, env_config: EnvConfig, encoder_config: EncoderConfig | None = None,
                 learner_config: LearnerConfig | None = None, reward_fn: RewardFunction | None = None) -> None:
        raise NotImplementedError

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        raise NotImplementedError

    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        raise NotImplementedError

    def reset_critic(self) -> None:
        raise NotImplementedError

    def state_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def load_state_dict(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        """The named parts an actor's copy of the policy needs (networks.policy names their weights)."""
        raise NotImplementedError

    def set_reward_function(self, reward_fn: RewardFunction) -> None:
        """Use ``reward_fn`` for every later update (no replay relabelling needed)."""
        if not isinstance(reward_fn, RewardFunction):
            raise TypeError(f"reward_fn: expected a RewardFunction (callable with .version), got {reward_fn!r}")
        self.reward_fn = reward_fn

    def policy(self, deterministic: bool = True) -> Policy:
        """A batched ``obs -> actions`` callable (for ``navistar.evaluation.evaluate_policy``)."""
        return lambda obs: self.act(obs, deterministic=deterministic)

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

    def save_policy(self, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
        """Atomically write a **released policy**: the configs and only the weights acting needs
        (:meth:`policy_modules`; no critic, targets or optimiser state: STAR quick 0.55 MB of 4.26). It
        evaluates and renders like a checkpoint (:meth:`from_checkpoint`); it cannot resume training."""
        return _write_checkpoint(
            {
                "env_config": self.env_config.to_dict(),
                "encoder_config": self.encoder_config.to_dict(),
                "learner_config": self.config.to_dict(),
                "policy": {name: module.state_dict() for name, module in self.policy_modules().items()},
                "reward_version": max(int(self.reward_fn.version), self.loaded_reward_version),
                "extra": extra or {},
            },
            path,
        )

    def load_checkpoint(self, path: str | Path) -> dict[str, Any]:
        """Restore this agent from ``path`` (same configs required).

        Returns the ``extra`` dict, with ``reward_version``: the reward version it was trained with last.
        """
        payload = read_resumable(path, self.env_config, self.encoder_config, self.config)
        self.load_state_dict(payload["agent"])
        self.loaded_reward_version = int(payload.get("reward_version", 0))
        return {**payload["extra"], "reward_version": self.loaded_reward_version}

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, reward_fn: RewardFunction | None = None, device: str | None = None
    ) -> tuple[AgentBase, dict[str, Any]]:
        """Rebuild the agent a checkpoint describes; returns ``(agent, extra)``.

        ``device`` places it elsewhere than the checkpoint's ``learner.device`` (e.g. a GPU-trained
        policy evaluated on a laptop). Called on the agent class the checkpoint's method trains (a checkpoint of
        any method: ``navistar.builders.agent_from_checkpoint``).
        """
        if cls is AgentBase:
            raise TypeError("AgentBase.from_checkpoint: call it on an agent class; navistar.builders."
                            "agent_from_checkpoint picks the class a checkpoint's method trains")
        payload = _read_checkpoint(path)
        learner_config = LearnerConfig.from_dict(payload["learner_config"])
        if device is not None:
            learner_config = learner_config.replace(device=device)
        encoder_config = EncoderConfig.from_dict(payload["encoder_config"])
        agent = cls(EnvConfig.from_dict(payload["env_config"]), encoder_config, learner_config,
                          reward_fn=reward_fn)
        if is_released_policy(payload):  # acting weights only (save_policy): the rest stays as built
            modules = agent.policy_modules()
            if set(payload["policy"]) != set(modules):
                raise CheckpointError(f"checkpoint {str(path)!r}: a released policy with parts "
                                      f"{sorted(payload['policy'])}, but this method acts with {sorted(modules)}")
            for name, module in modules.items():
                module.load_state_dict(payload["policy"][name])
        else:
            agent.load_state_dict(payload["agent"])
        return agent, payload["extra"]


def read_resumable(path: str | Path, env: EnvConfig, encoder: EncoderConfig, learner: LearnerConfig) -> dict[str, Any]:
    """The verified checkpoint at ``path`` if a run of these configs can continue it; else a
    :class:`learner.checkpoint.CheckpointError` naming the fields that differ (e.g. a STAR checkpoint in an MLP run).
    A learner placement change (device, precision, compile) resumes the same run."""
    payload = _read_checkpoint(path)
    if is_released_policy(payload):
        raise CheckpointError(f"checkpoint {str(path)!r}: a released policy (the weights acting needs, no critic "
                              "or optimiser state): it evaluates and renders, but no run can continue it")
    placement = LearnerConfig.PLACEMENT_FIELDS
    for key, section, config in (("env_config", "env", env), ("encoder_config", "encoder", encoder),
                                 ("learner_config", "learner", learner)):
        theirs = payload.get(key)
        if not isinstance(theirs, dict):
            raise CheckpointError(f"checkpoint {str(path)!r}: it has no {key}")
        # Field by field, sections included (learner.sac.alpha_init), with a checkpoint's old names in their place now.
        theirs, mine = flat_fields(type(config).current_names(theirs)), flat_fields(config.to_dict())
        differ = sorted(name for name in set(theirs) | set(mine)
                        if not (key == "learner_config" and name in placement) and theirs.get(name) != mine.get(name))
        if differ:
            shown = ", ".join(f"{section}.{name}={theirs.get(name)!r} (run: {mine.get(name)!r})" for name in differ[:3])
            more = f" and {len(differ) - 3} more" if len(differ) > 3 else ""
            raise CheckpointError(f"checkpoint {str(path)!r}: another run's, this run cannot continue it: "
                                  f"{shown}{more}")
    return payload


def is_released_policy(payload: dict[str, Any]) -> bool:
    """Whether a checkpoint's ``payload`` is a released policy (:meth:`AgentBase.save_policy`), not a training
    checkpoint."""
    return "policy" in payload and "agent" not in payload


class EncoderActorAgent(AgentBase):
    """An agent that acts with an observation encoder and the tanh-normal actor head (SAC, PPO): its encoder
    passes (compiled and autocast as ``learner.compile`` / ``learner.precision`` say) and acting.

    A subclass sets ``device``, ``encoder``, ``actor``, ``_encode_online`` and ``_encode_target``."""

    device: torch.device
    encoder: torch.nn.Module
    actor: torch.nn.Module
    _encode_online: Callable[..., torch.Tensor]
    _encode_target: Callable[..., torch.Tensor] | None
    compile_failures: list[str]  # what learner.compile could not compile (and runs eagerly instead)

    def _maybe_compile(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` compiled as ``learner.compile`` says (fixed shapes: the update's batch size never changes).

        The compile happens at the first call. If it fails (no C compiler, an unsupported operator) the learner
        warns once and goes on with ``fn`` eagerly: the same maths, so a run never dies of its speed-up. The
        functions compiled here are pure (no state changes), so running the failed call again eagerly is safe.
        """
        if not hasattr(self, "compile_failures"):
            self.compile_failures = []
        if self.config.compile == "off":
            return fn
        if self.config.compile == "default" and self.device.type == "cpu":
            # A C++ wrapper calls the kernels instead of Python: measured 1.38-1.41x over eager where the Python
            # wrapper gave 1.22x (STAR quick, 1 thread), for a longer first compile (inductor caches it on disk).
            compiled = torch.compile(fn, dynamic=False, options={"cpp_wrapper": True})
        else:
            compiled = torch.compile(fn, mode=self.config.compile, dynamic=False)
        state = {"first": True, "fn": compiled}

        def call(*args: Any) -> Any:
            if not state["first"]:
                return state["fn"](*args)
            state["first"] = False
            name = getattr(fn, "__name__", type(fn).__name__)  # a method, or an encoder module (PPO)
            try:
                return compiled(*args)
            except Exception as err:  # any compile failure: fall back to the same maths, eagerly
                reason = f"{type(err).__name__}: {(str(err).splitlines() or [''])[0][:200]}"
                log.warning("learner.compile=%s: compiling %s failed (%s); running it eagerly instead",
                            self.config.compile, name, reason)
                self.compile_failures.append(f"{name}: {reason}")
                state["fn"] = fn
                return fn(*args)

        return call

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.config.precision != "bf16":
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=torch.bfloat16)

    def encode(self, td: TensorDictBase, target: bool = False) -> torch.Tensor:
        """Features (float32) of the observations in ``td`` (on this agent's device)."""
        encoder = self._encode_target if target else self._encode_online
        with self._autocast():
            features = encoder(td.get("agents"), td.get("visible"), td.get("robot"))
        return features.float()

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray], deterministic: bool = False) -> np.ndarray:
        """Actions (B, 2) float32 for a batched observation dict (or (2,) for a single one)."""
        single = np.ndim(obs["robot"]) == 1
        if single:
            obs = {k: np.asarray(obs[k])[None] for k in OBS_KEYS}
        tensors = TensorDict(obs_to_tensors(obs), batch_size=[np.shape(obs["robot"])[0]]).to(self.device)
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            features = self.encode(tensors)
        finally:
            self.encoder.train(was_training)
        action = sample_action(self.actor, features, deterministic).cpu().numpy()
        return action[0] if single else action

    def policy_modules(self) -> dict[str, torch.nn.Module]:
        return encoder_actor_modules(self.encoder, self.actor)

    def _clip(self, params: list[torch.Tensor]) -> torch.Tensor:
        """Clip (if configured) and return the gradient norm, as a tensor (read back with the stats)."""
        if self.config.max_grad_norm > 0:
            return torch.nn.utils.clip_grad_norm_(params, self.config.max_grad_norm)
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return torch.zeros((), device=self.device)
        return torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))


class SacAgent(EncoderActorAgent):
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
        self.device = cfg.resolved_device()
        if self.device.type == "cuda" and cfg.precision != "fp32":
            torch.backends.cuda.matmul.allow_tf32 = True  # tf32 and bf16: fp32 matmuls outside autocast too
            torch.backends.cudnn.allow_tf32 = True
        v_pref = env_config.robot_v_pref
        self.encoder = build_encoder(self.encoder_config, env_config.history_length, env_config.num_humans + 1)
        self.encoder.to(self.device)
        self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False).eval()
        feature_dim = self.encoder.feature_dim
        self.actor = build_actor(feature_dim, cfg.actor_hidden, v_pref)
        self.loss = build_loss(self.actor, build_qvalue(feature_dim, cfg.critic_hidden), cfg, v_pref).to(self.device)
        # Acting and evaluation run the encoders eagerly (any batch size). The update runs as two graphs, the
        # critic's half and the actor's, which ``learner.compile`` compiles whole: encoder passes, heads and
        # TorchRL's losses with their backward, so the many small operators of a small model fuse.
        self._encode_online, self._encode_target = self.encoder, self.target_encoder
        self._critic_graph = self._maybe_compile(self._critic_pass)
        self._actor_graph = self._maybe_compile(self._actor_pass)
        # Registers with TorchRL that the target heads are updated (else every loss call warns); the update itself
        # is _update_targets, one lerp per flat group, the same arithmetic as SoftUpdate.step.
        SoftUpdate(self.loss, tau=cfg.tau)
        self.actor_params = list(self.loss.actor_network_params.values(True, True))
        q_keys = list(self.loss.qvalue_network_params.keys(True, True))
        q_params = [self.loss.qvalue_network_params.get(k) for k in q_keys]
        self.critic_params = [*q_params, *self.encoder.parameters()]
        # Each group of parameters lives in one flat tensor (learner.flat): the optimiser steps, the clip, the
        # zeroing and the Polyak update are one operator per group, not one per parameter tensor. The Q heads and
        # the encoder are separate groups because PEBBLE's critic reset restarts the heads' Adam state alone.
        self._flat_q = FlatParameters(q_params)
        self._flat_encoder = FlatParameters(list(self.encoder.parameters()))
        self._flat_actor = FlatParameters(self.actor_params)
        self._flat_target_q = FlatParameters(
            [self.loss.target_qvalue_network_params.get(k) for k in q_keys], requires_grad=False)
        self._flat_target_encoder = FlatParameters(list(self.target_encoder.parameters()), requires_grad=False)
        self._critic_flats = (self._flat_q, self._flat_encoder)
        # Fused Adam over the flat tensors: one kernel per group.
        self.actor_optim = torch.optim.Adam([self._flat_actor.data], lr=cfg.actor_lr, fused=True)
        self.critic_optim = torch.optim.Adam([f.data for f in self._critic_flats], lr=cfg.critic_lr, fused=True)
        self.alpha_optim = torch.optim.Adam([self.loss.log_alpha], lr=cfg.sac.alpha_lr, fused=True)
        self.reward_fn: RewardFunction = reward_fn or EnvironmentReward()
        self.num_updates = 0
        self.loaded_reward_version = 0  # of the checkpoint this agent resumed; kept in later checkpoints
        # Data-parallel replicas (learner.data_parallel): averages each gradient phase's gradients across the
        # replicas in place, between backward and the optimiser step; None for one learner.
        self.grad_reduce: Callable[[list[torch.Tensor]], None] | None = None
        # Data-parallel over the run's network (learner/replicas.py): after relabelling, keeps this learner's
        # share of the batch (and its reward) and hands the replicas theirs; None: the whole batch here.
        self.share_batch: Callable[[TensorDictBase, torch.Tensor], tuple[TensorDictBase, torch.Tensor]] | None = None
        self.critic_resets = 0  # reset_critic calls: data-parallel replicas must then be sent the new Q heads

    @torch.no_grad()
    def q_values(self, batch: TensorDictBase) -> torch.Tensor:
        """Q of every head for the batch's (obs, action): (num_qvalue_nets, B); eval mode, on the CPU."""
        batch = batch.to(self.device)
        was_training = self.encoder.training
        self.encoder.eval()
        try:
            features = self.encode(batch)
        finally:
            self.encoder.train(was_training)
        qnet = self.loss.qvalue_network
        out = []
        for i in range(self.config.sac.num_qvalue_nets):
            td = TensorDict({FEATURES: features, "action": batch.get("action")}, batch_size=batch.batch_size)
            with self.loss.qvalue_network_params[i].to_module(qnet):
                out.append(qnet(td).get("state_action_value").squeeze(-1))
        return torch.stack(out).cpu()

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
        self.critic_optim.state.pop(self._flat_q.data, None)  # fresh Adam moments for the heads; the encoder's stay
        self.critic_resets += 1

    # ------------------------------------------------------------------ update
    def _features(self, encoder: torch.nn.Module, agents: torch.Tensor, visible: torch.Tensor,
                  robot: torch.Tensor) -> torch.Tensor:
        with self._autocast():
            return encoder(agents, visible, robot).float()

    def _critic_pass(self, obs: tuple[torch.Tensor, ...], next_obs: tuple[torch.Tensor, ...], action: torch.Tensor,
                     reward: torch.Tensor, done: torch.Tensor, terminated: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The critic's loss (Q heads + encoder), its mean TD error and the detached features the actor reads.

        ``obs`` / ``next_obs``: (agents, visible, robot). One function so that ``learner.compile`` makes one graph
        of the three encoder passes, the heads and TorchRL's ``qvalue_v2_loss``.
        """
        features = self._features(self.encoder, *obs)
        with torch.no_grad():
            next_actor_features = self._features(self.encoder, *next_obs)
            next_features = self._features(self.target_encoder, *next_obs)
        td = TensorDict(
            {
                FEATURES: features,
                ACTOR_FEATURES: features.detach(),
                "action": action,
                "next": {
                    FEATURES: next_features,
                    ACTOR_FEATURES: next_actor_features,
                    "reward": reward,
                    "done": done,
                    "terminated": terminated,
                },
            },
            batch_size=action.shape[:1],
        )
        with self._autocast():
            loss_q, meta = self.loss.qvalue_v2_loss(td)
        return loss_q, meta["td_error"].detach().mean(), features.detach()

    def _actor_pass(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's loss on detached ``features`` (no gradient into the encoder) and the log-probabilities
        of its sampled actions (for the temperature)."""
        td = TensorDict({FEATURES: features, ACTOR_FEATURES: features}, batch_size=features.shape[:1])
        with self._autocast():
            loss_actor, meta = self.loss.actor_loss(td)
        return loss_actor, meta["log_prob"].float()

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One SAC gradient step on ``batch`` (transitions, see learner.batches); returns stats.

        The reward function reads the batch where it arrived (the reward model runs on the CPU); then the
        batch moves to the learner's device. All statistics are read back in one transfer at the end, so
        a GPU update synchronises once.
        """
        reward = relabel(self.reward_fn, batch, self.config.reward_scale)
        if self.share_batch is not None:  # data-parallel: the replicas get the other shares, relabelled here
            batch, reward = self.share_batch(batch, reward)
        return self.update_relabelled(batch, reward)

    def update_relabelled(self, batch: TensorDictBase, reward: torch.Tensor) -> dict[str, float]:
        """:meth:`update` on a batch whose reward is already relabelled and scaled (B, 1): a data-parallel
        replica's share (learner/replicas.py), relabelled by the learner with the reward of that update."""
        cfg = self.config
        reward = reward.to(self.device, non_blocking=True)
        batch = batch.to(self.device, non_blocking=True)
        self.encoder.train()
        nxt = batch.get("next")
        # Critic (Q heads + encoder).
        loss_q, td_error, features = self._critic_graph(
            tuple(batch.get(k) for k in OBS_KEYS), tuple(nxt.get(k) for k in OBS_KEYS), batch.get("action"),
            reward, nxt.get("done"), nxt.get("terminated"))
        for flat in self._critic_flats:
            flat.zero_grad()
        loss_q.backward()
        if self.grad_reduce is not None:
            self.grad_reduce([flat.data for flat in self._critic_flats])  # the flat gradients: one bucket
        stats = {"loss_qvalue": loss_q.detach(), "td_error": td_error}
        stats["grad_norm_critic"] = self._clip_flat(self._critic_flats)
        self.critic_optim.step()

        # Actor and temperature, on detached features (no gradient into the encoder). The temperature's gradient
        # reads only the actor's log-probabilities, so both are computed before either step (one all-reduce).
        if self.num_updates % cfg.sac.actor_update_interval == 0:
            loss_actor, log_prob = self._actor_graph(features)
            self._flat_actor.zero_grad()
            loss_actor.backward()
            loss_alpha = self.loss.alpha_loss(log_prob.detach()).mean()
            self.alpha_optim.zero_grad(set_to_none=True)
            loss_alpha.backward()
            if self.grad_reduce is not None:
                self.grad_reduce([self._flat_actor.data, self.loss.log_alpha])
            stats["grad_norm_actor"] = self._clip_flat((self._flat_actor,))
            self.actor_optim.step()
            self.alpha_optim.step()
            stats.update(loss_actor=loss_actor.detach(), loss_alpha=loss_alpha.detach(),
                         entropy=-log_prob.detach().mean())

        self.num_updates += 1
        if self.num_updates % cfg.target_update_interval == 0:
            self._update_targets()
        stats.update(alpha=self.loss.log_alpha.detach().exp(), reward_mean=reward.mean())
        values = torch.stack([v.float().reshape(()) for v in stats.values()]).tolist()  # one device sync
        return {**dict(zip(stats, values, strict=True)), "reward_version": float(self.reward_fn.version)}

    def _clip_flat(self, flats: tuple[FlatParameters, ...]) -> torch.Tensor:
        """Clip (if configured) and return the gradient norm of ``flats``, as a tensor (read with the stats)."""
        if self.config.max_grad_norm > 0:
            return clip_flat_grads(flats, self.config.max_grad_norm)
        return flat_grad_norm(flats)

    @torch.no_grad()
    def _update_targets(self) -> None:
        """Polyak: target <- target + tau (online - target), for the Q heads and the encoder (as TorchRL's
        SoftUpdate and a per-tensor lerp did, one operator per group)."""
        tau = self.config.tau
        self._flat_target_q.data.lerp_(self._flat_q.data, tau)
        self._flat_target_encoder.data.lerp_(self._flat_encoder.data, tau)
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
        for flat in (self._flat_q, self._flat_encoder, self._flat_actor, self._flat_target_q,
                     self._flat_target_encoder):
            flat.check()  # loading copied into the flat tensors (a replaced tensor would silently stop training)
        self.actor_optim.load_state_dict(flat_optimizer_state(state["actor_optim"], [self._flat_actor]))
        self.critic_optim.load_state_dict(flat_optimizer_state(state["critic_optim"], list(self._critic_flats)))
        self.alpha_optim.load_state_dict(state["alpha_optim"])
        self.num_updates = int(state["num_updates"])


def flat_optimizer_state(saved: dict[str, Any], flats: list[FlatParameters]) -> dict[str, Any]:
    """An Adam state dict in the flat layout (one entry per ``flats`` group): as saved if it is already, else
    converted from a checkpoint written with one entry per parameter tensor (before learner.flat): each group's
    moments are its parameters' concatenated, zeros where a parameter had none, and its step their largest."""
    groups = saved["param_groups"]
    if len(groups) != 1 or len(groups[0]["params"]) == len(flats):
        return saved
    expected = sum(len(f.params) for f in flats)
    indices = groups[0]["params"]
    if len(indices) != expected:
        raise CheckpointError(f"optimiser state: {len(indices)} parameters saved, this agent has {expected} "
                              f"(in {len(flats)} groups)")
    state: dict[int, dict[str, Any]] = {}
    start = 0
    for index, flat in enumerate(flats):
        members = [saved["state"].get(i) for i in indices[start:start + len(flat.params)]]
        start += len(flat.params)
        if not any(members):
            continue
        steps = [m["step"] for m in members if m]
        moments = {}
        for name in ("exp_avg", "exp_avg_sq"):
            moments[name] = torch.cat([(m[name] if m else torch.zeros_like(p)).reshape(-1).to(flat.data)
                                       for m, p in zip(members, flat.params, strict=True)])
        step = max(steps, key=float)
        state[index] = {"step": step.clone() if torch.is_tensor(step) else step, **moments}
    return {"state": state, "param_groups": [{**groups[0], "params": list(range(len(flats)))}]}

