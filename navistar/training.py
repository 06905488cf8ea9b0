"""The run config (:class:`TrainConfig`) and its presets: every role's settings, for either placement.

A run is trained by :func:`navistar.runners.serial.train` (one process, ``navistar train --serial``)
or :func:`navistar.runners.cluster.train` (one process per role, ``navistar train``); each role gets its
slice of this config (``navistar.runners.roles.actor_config`` ...), so a field means the same in both.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import field
from typing import Any, Literal

from crowd_env.config import PRESETS as ENV_PRESETS
from crowd_env.config import SPARSE_REWARD, EnvConfig
from learner.config import LearnerConfig
from navistar.runners.cluster_config import ClusterConfig
from networks.config import EncoderConfig, MlpConfig
from reward_model.config import NO_OUTCOME_PRIOR, RewardModelConfig
from runtime.config import Config, ConfigError, describe, doc

__all__ = ["TRAIN_PRESETS", "TrainConfig", "config_listing"]


log = logging.getLogger("navistar.training")


@dataclasses.dataclass(frozen=True)
class TrainConfig(Config):
    """A training run: environment, STAR/MLP encoder, SAC learner, reward, budget and placement settings."""

    env: EnvConfig = field(default_factory=EnvConfig, metadata=doc("training environment"))
    encoder: EncoderConfig = field(default_factory=EncoderConfig, metadata=doc("observation encoder"))
    learner: LearnerConfig = field(default_factory=LearnerConfig, metadata=doc("SAC learner"))
    total_env_steps: int = field(default=1_000_000, metadata=doc("stop after this many env transitions"))
    total_episodes: int | None = field(
        default=None, metadata=doc("also stop after this many whole episodes (the paper: 10^4); null = no limit")
    )
    time_budget_s: float | None = field(
        default=None, metadata=doc("also stop after this much wall time (s, summed over resumes); null = none")
    )
    num_envs: int = field(default=8, metadata=doc("environments stepped together by the collector"))
    warmup_steps: int = field(
        default=2000, metadata=doc("first env steps use the warm-up policy; updates start after them")
    )
    warmup_policy: Literal["orca", "random"] = field(
        default="orca", metadata=doc("warm-up actions: 'orca' (ORCA robot) or 'random' (uniform)")
    )
    updates_per_step: float = field(
        default=1.0, metadata=doc("gradient updates per env transition (replay ratio); may be fractional")
    )
    eval_interval: int = field(
        default=10_000, metadata=doc("validate every this many env steps (on 'val' cases); 0 = never")
    )
    eval_episodes: int = field(default=100, metadata=doc("validation episodes per evaluation"))
    test_episodes: int = field(default=500, metadata=doc("final evaluation episodes on 'test' cases; 0 = skip"))
    test_checkpoint: Literal["last", "best"] = field(
        default="last", metadata=doc("policy of the final test: the last one or the best on validation")
    )
    eval_num_envs: int = field(default=16, metadata=doc("environments stepped together when evaluating"))
    seed: int = field(default=0, metadata=doc("run seed: training cases, network init, sampling"))
    cluster: ClusterConfig = field(
        default_factory=ClusterConfig,
        metadata=doc("how the roles run: actor processes, router and security (cluster only); learner threads, "
                     "publishing, checkpoints and the replay's slack (both placements)"),
    )
    reward: RewardModelConfig = field(
        default_factory=RewardModelConfig,
        metadata=doc("SAC's reward: kind=handcrafted (environment) or kind=learned (preference reward model "
                     "trained on scripted-teacher labels; docs/reward_model.md)"),
    )

    @property
    def discounted_horizon(self) -> float:
        """Sum of gamma^t over the steps of a whole episode (time limit / time step): the most that a
        continuation can add up to, per unit of step reward."""
        steps = round(self.env.time_limit / self.env.time_step)
        gamma = self.learner.gamma
        return (1.0 - gamma**steps) / (1.0 - gamma)

    def validate(self) -> None:
        self._require(self.total_env_steps > 0, "total_env_steps", "must be > 0")
        self._require(self.total_episodes is None or self.total_episodes > 0, "total_episodes", "must be > 0 or null")
        self._require(
            self.time_budget_s is None or self.time_budget_s > 0, "time_budget_s", "must be > 0 or null"
        )
        self._require(self.num_envs >= 1, "num_envs", "must be >= 1")
        self._require(self.warmup_steps >= 0, "warmup_steps", "must be >= 0")
        self._require(
            math.isfinite(self.updates_per_step) and self.updates_per_step > 0, "updates_per_step", "must be > 0"
        )
        for name in ("eval_interval", "test_episodes"):
            self._require(getattr(self, name) >= 0, name, "must be >= 0")
        for name in ("eval_episodes", "eval_num_envs"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(self.seed >= 0, "seed", "must be >= 0")
        # The value-network baselines choose actions by the environment's reward of a foreseen step; a learned
        # r̂ in their TD targets would value states by another reward than the one they act on.
        if self.encoder.is_value_network and self.reward.kind != "handcrafted":
            raise ConfigError(f"reward.kind: encoder.kind={self.encoder.kind} (a value-network baseline) trains "
                              f"on the handcrafted reward only, got {self.reward.kind!r}; add "
                              "--set reward.kind=handcrafted")
        if self.learner.algorithm == "ppo":
            if self.encoder.is_value_network:
                raise ConfigError(f"learner.algorithm: ppo trains a policy over an encoder (star, srnn, mlp); "
                                  f"encoder.kind={self.encoder.kind} is a value-network baseline with its own "
                                  "learner")
            # Table I's STAR+PPO is the handcrafted-reward baseline; the learned reward's PEBBLE schedule (state-
            # entropy exploration, critic reset) is SAC's.
            if self.reward.kind != "handcrafted":
                raise ConfigError(f"reward.kind: learner.algorithm=ppo (the STAR+PPO baseline) trains on the "
                                  f"handcrafted reward only, got {self.reward.kind!r}; add "
                                  "--set reward.kind=handcrafted")
        if self.cluster.data_parallel:
            if self.learner.algorithm != "sac" or self.encoder.is_value_network:
                trains = self.encoder.kind if self.encoder.is_value_network else self.learner.algorithm
                raise ConfigError(f"cluster.learner_replicas: data-parallel replicas split SAC's updates; this run "
                                  f"trains {trains} (set cluster.learner_replicas=0 and cluster.remote_replicas=0)")
            replicas = self.cluster.learner_replicas + self.cluster.remote_replicas
            self._require(self.learner.batch_size > replicas, "learner.batch_size",
                          f"must exceed the {replicas} replicas (cluster.learner_replicas + remote_replicas), so "
                          "that each gets a share")
        self._check_protocol_limits()

    def _check_protocol_limits(self) -> None:
        """Message sizes this run needs must fit the wire format (else a role would fail mid-run)."""
        from actors.worker import MAX_NUM_ENVS
        from protocol.schemas import max_transitions

        T, A = self.env.history_length, self.env.num_humans + 1
        self._require(1 <= self.num_envs <= MAX_NUM_ENVS, "num_envs", f"must be in [1, {MAX_NUM_ENVS}]")
        per_sample = max_transitions("sample", T, A)
        if self.learner.batch_size > per_sample:
            raise ConfigError(f"learner.batch_size: must be <= {per_sample:,} (the most transitions one sample "
                              f"message carries with T={T} and {A} agents; protocol/README.md), "
                              f"got {self.learner.batch_size:,}")
        per_message = max_transitions("transitions", T, A)
        sent = self.num_envs * self.cluster.send_every
        if sent > per_message:
            raise ConfigError(f"num_envs: num_envs x cluster.send_every = {sent:,} transitions per message exceeds "
                              f"the protocol's {per_message:,} with T={T} and {A} agents; lower either")

    @classmethod
    def from_dict(cls, data: dict[str, Any], _path: str = "") -> TrainConfig:
        """As :meth:`Config.from_dict`; a config saved by an older navistar loads without the fields since
        retired (:data:`RETIRED_FIELDS`), each dropped with a warning that says what replaced it."""
        if not _path and isinstance(data, dict) and RETIRED_FIELDS.keys() & data.keys():
            data = dict(data)
            for name in sorted(RETIRED_FIELDS.keys() & data.keys()):
                log.warning("config: %s (= %r) is no longer a field and is ignored: %s", name, data.pop(name),
                            RETIRED_FIELDS[name])
        return super().from_dict(data, _path)

    @classmethod
    def preset(cls, name: str, **changes: Any) -> TrainConfig:
        """A named preset (see :data:`TRAIN_PRESETS`) with top-level field changes."""
        if name not in TRAIN_PRESETS:
            raise ConfigError(f"preset: unknown training preset {name!r} (known: {', '.join(TRAIN_PRESETS)})")
        return cls.from_dict(_merge(cls().to_dict(), _preset_dict(name))).replace(**changes)

    @classmethod
    def quick(cls, **changes: Any) -> TrainConfig:
        """The ``quick`` preset: SAC + STAR learns the CrowdNav default scenario on a 2-core CPU in ~30 min."""
        return cls.preset("quick", **changes)


# Fields older run configs may hold, and what took their place (one runner for both placements, issue 11).
RETIRED_FIELDS = {
    "checkpoint_interval": "checkpoints follow cluster.checkpoint_every_updates and cluster.checkpoint_every_s",
    "log_interval": "both placements log the learner's TensorBoard scalars and the run's status curve",
    "torch_threads": "the learner's threads are cluster.learner_torch_threads, the actors' "
                     "cluster.actor_torch_threads",
    "log_dir": "TensorBoard files go to the run folder's tb/",
}

# Presets are partial dicts merged over the defaults (nested sections merge field by field).
TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # NaviSTAR's encoder on a 2-core CPU: the CrowdNav default scenario (5 humans, circle radius 4, FOV 360)
    # with the STAR encoder (the paper's architecture: spatial MHA + Chebyshev GCN + gate, temporal,
    # cross-modal and self-attention stages, one layer each) at sizes that learn in 30 min. Measured side by
    # side (bench/learner_speed.py, 1 thread): d_model 32 with 2 heads and batch 128 runs 19 updates/s where
    # 4 heads / batch 256 run 11 and T = 2 runs 13 (the MLP ablation: 40). Through the cluster in 30 min:
    # 0.984 / 0.990 / 0.998 / 0.974 test success on seeds 0-3 (docs/results/learning_quick.csv).
    # history_length 1: the observation still holds every agent's velocity; a 4-step window would
    # quadruple the encoder's work for little gain with ORCA humans.
    "quick": {
        "env": {"history_length": 1},
        "encoder": {"kind": "star", "star": {"d_model": 32, "num_heads": 2, "ff_dim": 64}},
        "learner": {"actor_hidden": [256, 256], "critic_hidden": [256, 256], "batch_size": 128,
                    "replay_capacity": 300_000},
        "num_envs": 8,
        "warmup_steps": 2000,
        "warmup_policy": "orca",
        "updates_per_step": 0.5,
        "eval_interval": 10_000,
        "eval_episodes": 100,
        "test_episodes": 500,
        "time_budget_s": 1800.0,
        # With reward.kind=learned: the 3x128 reward model, 20 epochs per round, trains in a quarter of
        # the 3x256 model's time for 1.7 points less held-out agreement (89.2 vs 90.9 %,
        # bench/reward_learning.py), and keeps the reward-model process from starving the learner.
        # PEBBLE pre-training until 4k env steps (the 2k ORCA warm-up, then 2k of state-entropy exploration):
        # queries drawn from ORCA warm-up segments alone taught r̂ that moving at all is bad (before the
        # outcome prior), so the first round waits for explored segments. It was 10k: on a 2-core machine at
        # ~9 updates/s, a third of a 30-min run, and the exploring policy collided ever more (training success
        # 0.42 -> 0.14). Seed 3 side by side (bench/reward_e2e.py, docs/results/reward_e2e.csv), validation
        # success at 10k / 20k / 30k env steps: 0.19 / 0.61 / 0.57 with 10k, 0.53 / 0.67 / 0.90 with 4k
        # (handcrafted 0.85 / 1.00 / 0.94); test 0.866 vs 0.956. Not robust across seeds: seeds 0 and 2 with
        # 4k tested 0.676 and 0.810 (handcrafted 0.984, 0.998), docs/reward_model.md.
        # 60 queries every 2,500 steps spend the 1,400 labels by ~68k steps (18 of 30 min in a run): early
        # labels shape the first r̂, late ones label what the policy does by then, which is where it
        # exploits r̂ (docs/reward_model.md, "Measured"; measured with the MLP encoder, quick-mlp).
        # A new r̂ after every round (train_every_labels = queries_per_round): with the default 100, a wrong
        # first r̂ (v1 paid colliding +0.6 std, seed 0) stayed for two rounds while training collisions
        # rose to 0.95.
        # NaviSTAR by default: the learned reward with the scripted teacher (reward.kind=handcrafted is the
        # paper's handcrafted-reward ablation); docs/reward_model.md, "Measured", for the seeds behind it.
        "reward": {"kind": "learned", "hidden": [128, 128, 128], "train_epochs": 20, "unsupervised_steps": 4_000,
                   "round_every_steps": 2500, "queries_per_round": 60, "train_every_labels": 60},
    },
    # The paper's MLP-encoder ablation of quick (what quick was before STAR learned on a CPU): MLP width 64,
    # batch 256; every other setting as in quick.
    "quick-mlp": {
        "encoder": EncoderConfig(kind="mlp", mlp=MlpConfig(width=64)).to_dict(),
        "learner": {"batch_size": 256},
    },
    # The value-network baselines of Table I on quick's scenario and budget, trained CrowdNav's way where it
    # fits the runner (docs/baselines.md): V(s) by TD(0), SGD lr 1e-3 (momentum 0.9), batch 100, gamma 0.9 per
    # second of v_pref-speed travel (crowd_nav/configs: gamma 0.9 ** (dt * v_pref) per step), epsilon-greedy
    # lookahead 0.5 -> 0.1; the ORCA warm-up stands in for CrowdNav's imitation stage. Handcrafted reward.
    "quick-sarl": {
        "encoder": {"kind": "sarl"},
        "reward": {"kind": "handcrafted"},
        "learner": {"batch_size": 100, "critic_lr": 1e-3, "gamma": 0.9 ** 0.25},
        "updates_per_step": 1.0,
    },
    "quick-cadrl": {
        "encoder": {"kind": "cadrl"},
        "reward": {"kind": "handcrafted"},
        "learner": {"batch_size": 100, "critic_lr": 1e-3, "gamma": 0.9 ** 0.25},
        "updates_per_step": 1.0,
    },
    # Table I's STAR+PPO (and, with --set encoder.kind=srnn, DSRNN's SRNN+PPO) on quick's scenario, encoder and
    # budget: TorchRL's ClipPPOLoss on rollouts of 2,048 transitions of the current policy, 4 epochs of
    # minibatches of 256, handcrafted reward. From DSRNN's crowd_nav/configs/config.py: clip 0.2, GAE lambda
    # 0.95, gamma 0.99, value loss 0.5, no entropy bonus, gradient norm 0.5. Not from it: its rollouts are
    # 12 processes x 30 steps in 2 minibatches, 5 epochs, RMSprop at 4e-5 for 10^7 env steps; here Adam at 1e-4
    # and longer rollouts (fewer, larger updates per second on a 2-core CPU; docs/baselines.md). The ORCA
    # warm-up has no place in it: PPO learns from its own policy's transitions only.
    # At 3e-4 (seed 0, 2026-12-21) the updates moved the policy too far (approximate KL up to 0.16, often over a
    # quarter of the ratios clipped): validation success peaked at 0.93 after 360k env steps and fell to
    # 0.24-0.68 after 480k; hence 1e-4. PPO collects ~900 env steps/s here: the 10^7-step
    # budget keeps the wall clock (time_budget_s) the binding one.
    "quick-ppo": {
        "learner": {"algorithm": "ppo", "batch_size": 256, "ppo": {"rollout": 2048, "epochs": 4},
                    "actor_lr": 1e-4, "critic_lr": 1e-4, "max_grad_norm": 0.5},
        "reward": {"kind": "handcrafted"},
        "warmup_steps": 0,
        "total_env_steps": 10_000_000,
    },
    # The paper's open space on a 2-core CPU (the paper's claims tested at a CPU budget): NaviSTAR (STAR, SAC,
    # the learned reward) at quick's encoder sizes and schedule, on the paper's scenario (10 humans, 8 m circle,
    # 18 m goal, FOV 360; change env.num_humans / env.fov_deg for the other settings) with a 4-step history, so
    # the temporal stage weighs four keys (at history_length 1 it has one key: its softmax is 1 and the stage
    # reduces to a value projection), taught by the human-like teacher (B-Pref's five departures from the
    # oracle at once, reward_model/config.py). The budget is in env steps, so a result does not depend on the
    # machine's speed. Sized from one measurement (2026-12-22, 1 thread, eager update): the 4-step window costs
    # 5.6x the 1-step one per update (0.84 vs 4.67 updates/s on a host loaded to a 14.6-18.6 GFLOP/s
    # reference; ~3 updates/s expected at its usual 50), so 40k env steps at 0.25 updates per step, 10k
    # updates, are about an hour. Whether NaviSTAR learns the open space in 10k updates is not yet measured.
    # The T = 1 ablation at equal updates: --set env.history_length=1.
    "paper-cpu": {
        "env": {**ENV_PRESETS["paper"], "history_length": 4},
        "reward": {"teacher": {"beta": 1.0, "eps_mistake": 0.1, "skip_threshold": 0.1, "equal_threshold": 0.1,
                               "gamma": 0.9}},
        "updates_per_step": 0.25,
        "total_env_steps": 40_000,
        "time_budget_s": None,
        "eval_interval": 10_000,
    },
    # paper-cpu's three controls (what preferences add), each at paper-cpu's scenario, encoder and budget:
    # STAR + SAC on the sparse outcome-only reward (arrival +1, collision -0.25, timeout 0, nothing between);
    "paper-cpu-sparse": {"env": {"reward": SPARSE_REWARD}, "reward": {"kind": "handcrafted"}},
    # the learned reward with neither the outcome prior nor outcome dominance (the paper's plain eq. 19, r̂ as is);
    "paper-cpu-no-prior": {"reward": NO_OUTCOME_PRIOR},
    # STAR + SAC on the handcrafted (DSRNN-style shaped) reward: the paper's reason to learn one from preferences.
    "paper-cpu-handcrafted": {"reward": {"kind": "handcrafted"}},
    # NaviSTAR as the paper trains it: STAR encoder at the official sizes, SAC on the learned
    # (preference) reward with the scripted teacher, the paper's open space (10 humans, 8 m circle,
    # 18 m goal, 4-step history). Sized for many cores: STAR-paper runs ~0.1 updates/s on one CPU core
    # (bench/learner_speed.py), so on a laptop use `quick` (or this with --set encoder.star.d_model=64 ...).
    # Where each setting comes from (shared/REFERENCE.md):
    # - learning rate 4e-5 (actor and critic) and a budget of 10^4 episodes: the paper, §IV ("using a
    #   learning rate of 4e-5 and training for 1e4 episodes"); the temperature's rate stays 3e-4
    #   (the paper names one rate, for the networks);
    # - PEBBLE pre-training, 4,000 steps of state-entropy exploration after the 10,000-step ORCA
    #   warm-up: the official 2023 release's 4,000 unsupervised steps. Without it the first feedback
    #   round fell inside the ORCA warm-up, the setting docs/reward_model.md reports collapsing;
    # - batch 256, heads 256 x 256, gamma 0.99, tau 0.005: where the paper is silent, our SAC defaults
    #   (the official 2024 release uses batch 1024, 4 x 1024 heads, lr 1e-4: a GPU setting; try
    #   --set learner.batch_size=1024 there).
    "navistar": {
        "env": {**ENV_PRESETS["paper"], "history_length": 4},
        "encoder": EncoderConfig.paper().to_dict(),
        "learner": {"actor_lr": 4e-5, "critic_lr": 4e-5},
        "reward": {"kind": "learned", "unsupervised_steps": 14_000},
        "total_episodes": 10_000,
        "total_env_steps": 10_000_000,  # the episode budget binds first (10^4 episodes of <= 200 steps)
        "num_envs": 16,
        "warmup_steps": 10_000,
        "warmup_policy": "orca",
        "eval_interval": 50_000,
        "test_episodes": 500,
    },
}


# Presets that refine another one (applied over it).
PRESET_BASES: dict[str, str] = {"quick-mlp": "quick", "quick-sarl": "quick", "quick-cadrl": "quick",
                                "quick-ppo": "quick", "paper-cpu": "quick", "paper-cpu-sparse": "paper-cpu",
                                "paper-cpu-no-prior": "paper-cpu", "paper-cpu-handcrafted": "paper-cpu"}


def _preset_dict(name: str) -> dict[str, Any]:
    base = PRESET_BASES.get(name)
    return _merge(_preset_dict(base), TRAIN_PRESETS[name]) if base else TRAIN_PRESETS[name]


def _merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def config_listing(section: str = "train", preset_name: str | None = None, as_json: bool = False) -> str:
    """``navistar config``: every field of the run config (``section`` "train") or of its environment ("env"), with
    its default (with ``preset_name``: that preset's value) and meaning; ``as_json``: the values as JSON."""
    train = TrainConfig.preset(preset_name) if preset_name else TrainConfig()
    config = train if section == "train" else train.env
    if as_json:
        return config.to_json()
    if section == "train":
        head = "# training run (TrainConfig); override with navistar train --set KEY=VALUE or --config FILE"
    else:
        head = "# environment (EnvConfig); override with --set KEY=VALUE or --env-config FILE"
    origin = (f"# the {preset_name} preset's values" if preset_name else
              "# every field's default (navistar train starts from the quick preset: navistar config --preset quick)")
    return "\n".join([head, origin, "\n".join(describe(config))])
