"""Hyper-parameters of the learner: what SAC and PPO share, and each one's own section (``sac``, ``ppo``)."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import field
from typing import TYPE_CHECKING, ClassVar, Literal

from runtime.config import Config, ConfigError, doc

if TYPE_CHECKING:
    import torch


@dataclasses.dataclass(frozen=True)
class SacConfig(Config):
    """What only SAC has: the twin Q heads, the actor's schedule, the entropy temperature."""

    num_qvalue_nets: int = field(default=2, metadata=doc("number of Q heads (clipped double-Q: 2)"))
    actor_update_interval: int = field(
        default=1, metadata=doc("update the actor and temperature every this many gradient updates")
    )
    alpha_lr: float = field(default=3e-4, metadata=doc("Adam learning rate of log(temperature)"))
    alpha_init: float = field(default=0.1, metadata=doc("initial entropy temperature"))
    target_entropy: float | None = field(
        default=None, metadata=doc("entropy target of the temperature; null = -action_dim (-2)")
    )
    loss_function: Literal["l2", "smooth_l1", "l1"] = field(
        default="l2", metadata=doc("TD-error loss of the Q heads: l2, smooth_l1 or l1")
    )

    def validate(self) -> None:
        self._require(self.num_qvalue_nets >= 1, "num_qvalue_nets", "must be >= 1")
        self._require(self.actor_update_interval >= 1, "actor_update_interval", "must be >= 1")
        self._require(math.isfinite(self.alpha_lr) and self.alpha_lr > 0, "alpha_lr", "must be > 0")
        self._require(math.isfinite(self.alpha_init) and self.alpha_init > 0, "alpha_init", "must be > 0")
        self._require(
            self.target_entropy is None or math.isfinite(self.target_entropy),
            "target_entropy", "must be finite or null",
        )


@dataclasses.dataclass(frozen=True)
class PpoConfig(Config):
    """What only PPO has (Table I's STAR+PPO and SRNN baselines): rollouts, epochs, the clip, the advantage."""

    rollout: int = field(
        default=2048, metadata=doc("transitions of the current policy per iteration (then they are dropped)")
    )
    epochs: int = field(default=4, metadata=doc("passes over each rollout, in minibatches of learner.batch_size"))
    clip: float = field(default=0.2, metadata=doc("clip range of the probability ratio"))
    gae_lambda: float = field(default=0.95, metadata=doc("lambda of the generalised advantage estimate"))
    entropy_coeff: float = field(default=0.0, metadata=doc("weight of the entropy bonus"))
    critic_coeff: float = field(default=0.5, metadata=doc("weight of the value loss"))

    def validate(self) -> None:
        self._require(self.epochs >= 1, "epochs", "must be >= 1")
        self._require(0.0 < self.clip < 1.0, "clip", "must be in (0, 1)")
        self._require(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", "must be in [0, 1]")
        for name in ("entropy_coeff", "critic_coeff"):
            value = getattr(self, name)
            self._require(math.isfinite(value) and value >= 0, name, "must be >= 0")


@dataclasses.dataclass(frozen=True)
class LearnerConfig(Config):
    """The learner's method (see docs/learner.md): SAC on top of a shared observation encoder, or
    ``algorithm=ppo``. The fields here are both methods'; ``sac`` and ``ppo`` hold each one's own."""

    algorithm: Literal["sac", "ppo"] = field(
        default="sac",
        metadata=doc("sac (NaviSTAR's learner) or ppo (Table I's STAR+PPO baseline: TorchRL's ClipPPOLoss on "
                     "on-policy rollouts; docs/baselines.md)"),
    )
    actor_hidden: tuple[int, ...] = field(
        default=(256, 256), metadata=doc("hidden widths of the actor head (features -> tanh-normal)")
    )
    critic_hidden: tuple[int, ...] = field(
        default=(256, 256), metadata=doc("hidden widths of each Q head ([features, action] -> Q); ppo: the value head")
    )
    gamma: float = field(default=0.99, metadata=doc("discount factor per environment step"))
    tau: float = field(
        default=0.005, metadata=doc("Polyak rate of the targets (SAC: Q heads and encoder; cadrl/sarl: the value "
                                    "network)")
    )
    target_update_interval: int = field(
        default=1, metadata=doc("update the targets every this many gradient updates")
    )
    batch_size: int = field(default=256, metadata=doc("transitions per gradient update (ppo: per minibatch)"))
    actor_lr: float = field(default=3e-4, metadata=doc("Adam learning rate of the actor head"))
    critic_lr: float = field(
        default=3e-4, metadata=doc("Adam learning rate of the Q heads (ppo: the value head) and the shared encoder")
    )
    max_grad_norm: float = field(
        default=10.0, metadata=doc("clip each optimiser's gradient norm to this; 0 = no clipping")
    )
    reward_scale: float = field(
        default=1.0, metadata=doc("multiplies the reward function's output in the TD target")
    )
    replay_capacity: int = field(default=200_000, metadata=doc("replay buffer size (transitions)"))
    sac: SacConfig = field(default_factory=SacConfig, metadata=doc("SAC's own settings"))
    ppo: PpoConfig = field(default_factory=PpoConfig, metadata=doc("PPO's own settings"))
    device: str = field(
        default="auto",
        metadata=doc("where the learner's networks and batches live: auto (cuda if present, else cpu), cpu, "
                     "cuda or cuda:N; actors always act on the CPU"),
    )
    precision: Literal["fp32", "tf32", "bf16"] = field(
        default="tf32",
        metadata=doc("update arithmetic: fp32; tf32 (TF32 matmuls on CUDA, fp32 on a CPU); bf16 (autocast of "
                     "the forward passes; on this CPU measured 4x slower than fp32)"),
    )
    compile: Literal["off", "default", "reduce-overhead"] = field(
        default="off",
        metadata=doc("torch.compile each half of the SAC update whole (critic: encoder passes, Q heads, loss and "
                     "backward; actor: head and loss), PPO's encoder passes: off; default (a C++ wrapper on a CPU); "
                     "reduce-overhead (CUDA graphs). STAR quick, 1 CPU thread: 1.48x the updates/s after a "
                     "50-230 s compile (bench/learner_speed.py; bench/gpu_learner.py on a GPU)"),
    )

    # Fields that say where and how the same maths runs: a checkpoint resumes under other values.
    PLACEMENT_FIELDS: ClassVar[tuple[str, ...]] = ("device", "precision", "compile")
    # Each method's own fields were flat here before the sac / ppo sections: older configs and overrides still load.
    MOVED_FIELDS: ClassVar[dict[str, str]] = {
        **{name: f"sac.{name}" for name in ("num_qvalue_nets", "actor_update_interval", "alpha_lr", "alpha_init",
                                            "target_entropy", "loss_function")},
        **{f"ppo_{name}": f"ppo.{name}" for name in ("rollout", "epochs", "clip", "entropy_coeff", "critic_coeff")},
        "gae_lambda": "ppo.gae_lambda",
    }

    def validate(self) -> None:
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            self._require(len(widths) >= 1, name, "needs at least one hidden layer")
            self._require(all(w > 0 for w in widths), name, "widths must be > 0")
        self._require(0.0 <= self.gamma < 1.0, "gamma", "must be in [0, 1)")
        self._require(0.0 < self.tau <= 1.0, "tau", "must be in (0, 1]")
        self._require(self.target_update_interval >= 1, "target_update_interval", "must be >= 1")
        self._require(self.batch_size >= 1, "batch_size", "must be >= 1")
        for name in ("actor_lr", "critic_lr"):
            value = getattr(self, name)
            self._require(math.isfinite(value) and value > 0, name, "must be > 0")
        self._require(self.max_grad_norm >= 0, "max_grad_norm", "must be >= 0 (0 = off)")
        self._require(
            math.isfinite(self.reward_scale) and self.reward_scale > 0, "reward_scale", "must be > 0"
        )
        self._require(
            self.replay_capacity >= self.batch_size, "replay_capacity", "must be >= batch_size"
        )
        if self.algorithm == "ppo":
            if self.ppo.rollout < self.batch_size:
                raise ConfigError(f"ppo.rollout: must be >= batch_size {self.batch_size} (a minibatch), "
                                  f"got {self.ppo.rollout}")
            if self.replay_capacity < self.ppo.rollout:
                raise ConfigError(f"replay_capacity: must be >= ppo.rollout {self.ppo.rollout}, "
                                  f"got {self.replay_capacity}")
        self._require(
            self.device in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:\d+", self.device) is not None,
            "device", "must be auto, cpu, cuda or cuda:N",
        )

    def resolved_device(self) -> torch.device:
        """The torch device ``device`` names; ConfigError if it names a GPU this machine does not have."""
        import torch

        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        device = torch.device(self.device)
        if device.type == "cuda":
            if not torch.cuda.is_available():
                raise ConfigError(f"device: {self.device!r} requested but torch sees no CUDA device "
                                  "(CPU-only torch build or no GPU); use device=cpu or auto")
            if device.index is not None and device.index >= torch.cuda.device_count():
                raise ConfigError(f"device: {self.device!r} requested but only {torch.cuda.device_count()} "
                                  "CUDA device(s) are visible")
        return device


@dataclasses.dataclass(frozen=True)
class LearnerLoopConfig(Config):
    """The learner role around its SAC updates: budget, publishing, checkpoints (the run config's slice)."""

    seed: int = field(default=0, metadata=doc("network init and sampling seed"))
    total_env_steps: int = field(default=1_000_000, metadata=doc("stop once the replay has received this many"))
    total_episodes: int | None = field(
        default=None, metadata=doc("also stop once the replay has received this many whole episodes; null = none")
    )
    time_budget_s: float | None = field(
        default=None, metadata=doc("also stop after this much wall time (s, summed over resumes); null = none")
    )
    publish_every: int = field(default=50, metadata=doc("updates between policy weight publications"))
    checkpoint_every_updates: int = field(default=5_000, metadata=doc("write checkpoints/last.pt this often"))
    checkpoint_every_s: float = field(default=60.0, metadata=doc("... and at least this often (s)"))
    log_every_updates: int = field(default=100, metadata=doc("write learner scalars to TensorBoard this often"))

    def validate(self) -> None:
        self._require(self.total_env_steps > 0, "total_env_steps", "must be > 0")
        self._require(self.total_episodes is None or self.total_episodes > 0, "total_episodes", "must be > 0 or null")
        self._require(self.time_budget_s is None or self.time_budget_s > 0, "time_budget_s", "must be > 0 or null")
        for name in ("publish_every", "checkpoint_every_updates", "log_every_updates"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(self.checkpoint_every_s > 0, "checkpoint_every_s", "must be > 0")
