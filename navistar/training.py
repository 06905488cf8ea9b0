"""Serial training: collection (CrowdSimBatch) -> replay -> SAC updates, in one process.

``train(config, run_dir)`` writes into ``run_dir``::

    config.json            the TrainConfig of the run
    checkpoints/last.pt    latest checkpoint (every checkpoint_interval env steps and at the end)
    checkpoints/best.pt    checkpoint with the best validation success rate so far
    curve.csv              wall time, env steps, updates, validation rates per evaluation
    test.json              final evaluation on the held-out test cases
    tb/                    TensorBoard event files

``train(config, run_dir, resume=True)`` continues the run from ``last.pt``:
weights, optimisers, temperature, counters, the training-case counter and the
RNG states are restored. The replay buffer is not checkpointed (it would be
hundreds of MB); after a resume, updates pause until it again holds
``warmup_steps`` transitions collected by the current policy.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections import deque
from dataclasses import field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from crowd_env.cases import CaseCounter
from crowd_env.config import PRESETS as ENV_PRESETS
from crowd_env.config import EnvConfig
from crowd_env.sim import CrowdSimBatch
from learner.agent import Policy, SacAgent, load_policy
from learner.buffer import make_replay_buffer, make_transitions
from learner.config import LearnerConfig
from navistar.cluster import ClusterConfig
from networks.config import EncoderConfig
from reward_model.config import RewardModelConfig
from runtime.config import Config, ConfigError, doc

__all__ = ["TRAIN_PRESETS", "TrainConfig", "load_policy", "train"]


log = logging.getLogger("navistar.training")


@dataclasses.dataclass(frozen=True)
class TrainConfig(Config):
    """Serial SAC training run (collection, replay and updates in one process)."""

    env: EnvConfig = field(default_factory=EnvConfig, metadata=doc("training environment"))
    encoder: EncoderConfig = field(default_factory=EncoderConfig, metadata=doc("observation encoder"))
    learner: LearnerConfig = field(default_factory=LearnerConfig, metadata=doc("SAC learner"))
    total_env_steps: int = field(default=1_000_000, metadata=doc("stop after this many env transitions"))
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
    checkpoint_interval: int = field(
        default=50_000, metadata=doc("write checkpoints/last.pt every this many env steps")
    )
    log_interval: int = field(default=2000, metadata=doc("write training scalars every this many env steps"))
    log_dir: str = field(default="runs", metadata=doc("parent folder of run folders when no run_dir is given"))
    torch_threads: int = field(default=0, metadata=doc("torch CPU threads; 0 = torch's default"))
    seed: int = field(default=0, metadata=doc("run seed: training cases, network init, sampling"))
    cluster: ClusterConfig = field(
        default_factory=ClusterConfig, metadata=doc("distributed mode: actor processes, replay, learner, router")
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
        for name in ("eval_episodes", "eval_num_envs", "checkpoint_interval", "log_interval"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(self.torch_threads >= 0, "torch_threads", "must be >= 0")
        self._require(self.seed >= 0, "seed", "must be >= 0")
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
    def preset(cls, name: str, **changes: Any) -> TrainConfig:
        """A named preset (see :data:`TRAIN_PRESETS`) with top-level field changes."""
        if name not in TRAIN_PRESETS:
            raise ConfigError(f"preset: unknown training preset {name!r} (known: {', '.join(TRAIN_PRESETS)})")
        return cls.from_dict(_merge(cls().to_dict(), _preset_dict(name))).replace(**changes)

    @classmethod
    def quick(cls, **changes: Any) -> TrainConfig:
        """The ``quick`` preset: SAC + STAR learns the CrowdNav default scenario on a 2-core CPU in ~30 min."""
        return cls.preset("quick", **changes)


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
        "encoder": {"kind": "star", "d_model": 32, "num_heads": 2, "ff_dim": 64},
        "learner": {"actor_hidden": [256, 256], "critic_hidden": [256, 256], "batch_size": 128,
                    "replay_capacity": 300_000},
        "num_envs": 8,
        "warmup_steps": 2000,
        "warmup_policy": "orca",
        "updates_per_step": 0.5,
        "eval_interval": 10_000,
        "eval_episodes": 100,
        "test_episodes": 500,
        "checkpoint_interval": 25_000,
        "time_budget_s": 1800.0,
        # With reward.kind=learned: the 3x128 reward model, 20 epochs per round, trains in a quarter of
        # the 3x256 model's time for 1.7 points less held-out agreement (89.2 vs 90.9 %,
        # bench/reward_learning.py), and keeps the reward-model process from starving the learner.
        # PEBBLE pre-training for the first 10k steps: queries drawn from ORCA warm-up segments alone
        # taught r̂ that moving at all is bad (it scored standing still above driving to the goal).
        # 60 queries every 2,500 steps spend the 1,400 labels by ~68k steps (18 of 30 min in a run): early
        # labels shape the first r̂, late ones label what the policy does by then, which is where it
        # exploits r̂ (docs/reward_model.md, "Measured"; measured with the MLP encoder, quick-mlp).
        # A new r̂ after every round (train_every_labels = queries_per_round): with the default 100, a wrong
        # first r̂ (v1 paid colliding +0.6 std, seed 0) stayed for two rounds while training collisions
        # rose to 0.95.
        "reward": {"hidden": [128, 128, 128], "train_epochs": 20, "unsupervised_steps": 10_000,
                   "round_every_steps": 2500, "queries_per_round": 60, "train_every_labels": 60},
        # One intra-op thread: on a shared 2-core machine two threads stall whenever another
        # process holds a core (measured: 0.9 vs 48 updates/s while a neighbour ran).
        "torch_threads": 1,
    },
    # The paper's MLP-encoder ablation of quick (what quick was before STAR learned on a CPU): MLP width 64,
    # batch 256; every other setting as in quick.
    "quick-mlp": {
        "encoder": EncoderConfig(kind="mlp", mlp_width=64).to_dict(),
        "learner": {"batch_size": 256},
    },
    # NaviSTAR as the paper trains it: STAR encoder at the official sizes, SAC on the learned
    # (preference) reward with the scripted teacher, the paper's open space (10 humans, 8 m circle,
    # 18 m goal, 4-step history). Sized for many cores: STAR-paper runs ~0.1 updates/s on one CPU core
    # (bench/learner_speed.py), so on a laptop use `quick` (or this with --set encoder.d_model=64 ...).
    "navistar": {
        "env": {**ENV_PRESETS["paper"], "history_length": 4},
        "encoder": EncoderConfig.paper().to_dict(),
        "reward": {"kind": "learned"},
        "num_envs": 16,
        "warmup_steps": 10_000,
        "warmup_policy": "orca",
        "eval_interval": 50_000,
        "test_episodes": 500,
    },
}


# Presets that refine another one (applied over it).
PRESET_BASES: dict[str, str] = {"quick-mlp": "quick"}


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


@dataclasses.dataclass
class _LoopState:
    """Counters of the training loop (checkpointed under ``extra``)."""

    env_steps: int = 0
    episodes: int = 0
    next_case: int = 0
    update_debt: float = 0.0
    wall_time_s: float = 0.0
    best_val_success: float = -1.0
    last_eval_step: int = 0
    last_checkpoint_step: int = 0
    last_log_step: int = 0
    recent_success: list[float] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> _LoopState:
        return cls(**data)


CURVE_COLUMNS = (
    "wall_time_s", "env_steps", "updates", "val_success_rate", "val_collision_rate", "val_timeout_rate",
    "val_nav_time", "train_success_rate",
)


def train(
    config: TrainConfig, run_dir: str | Path | None = None, resume: bool = False, progress: bool = True
) -> dict[str, Any]:
    """Train SAC serially as ``config`` says; returns a summary (see module docstring for files)."""
    from torch.utils.tensorboard import SummaryWriter

    from crowd_env.orca_policy import OrcaPolicy
    from navistar.evaluation import evaluate_policy

    run_dir = Path(run_dir) if run_dir is not None else Path(config.log_dir) / time.strftime("sac-%Y%m%d-%H%M%S")
    ckpt_dir = run_dir / "checkpoints"
    last_path, best_path = ckpt_dir / "last.pt", ckpt_dir / "best.pt"
    if resume:
        if not last_path.is_file():
            raise FileNotFoundError(f"resume: no checkpoint at {str(last_path)!r}")
        saved = TrainConfig.load(run_dir / "config.json")
        for section in ("env", "encoder", "learner"):
            if getattr(saved, section) != getattr(config, section):
                raise ConfigError(f"{section}: differs from the run being resumed ({run_dir / 'config.json'})")
    elif last_path.exists():
        raise FileExistsError(f"{str(run_dir)!r} already holds a run; pass resume=True or use a new run_dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    config.save(run_dir / "config.json")

    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    agent = SacAgent(config.env, config.encoder, config.learner)
    prefs = None
    if config.reward.kind == "learned":  # reward model + scripted teacher in this process
        from reward_model.serial import SerialPreferences

        prefs = SerialPreferences(config.reward, config.env.num_humans + 1, config.env.time_step, config.num_envs,
                                  run_dir / "reward_model", discounted_horizon=config.discounted_horizon)
        agent.set_reward_function(prefs.reward_fn)
    state = _LoopState()
    if resume:
        extra = agent.load_checkpoint(last_path)
        if prefs is not None and extra["reward_version"] > 0:  # trained on r̂ already: no exploration, no reset
            prefs.reward_fn.exploration = None
            prefs.resumed_version = extra["reward_version"]
        state = _LoopState.from_dict(extra["loop"])
        torch.set_rng_state(extra["torch_rng"])
        rng.bit_generator.state = extra["numpy_rng"]

    cfg_l = config.learner
    buffer = make_replay_buffer(cfg_l.replay_capacity, cfg_l.batch_size)
    learning_starts = min(max(cfg_l.batch_size, config.warmup_steps), cfg_l.replay_capacity)
    cases = CaseCounter("train", state.next_case, config.seed)
    env = CrowdSimBatch(config.env, config.num_envs, cases=cases)
    obs = env.reset()
    warmup: Policy = OrcaPolicy(config.env) if config.warmup_policy == "orca" else (
        lambda o: rng.uniform(-config.env.robot_v_pref, config.env.robot_v_pref, (len(o["robot"]), 2))
    )
    writer = SummaryWriter(str(run_dir / "tb"), purge_step=state.env_steps if resume else None)
    curve_path = run_dir / "curve.csv"
    if not curve_path.exists():
        curve_path.write_text(",".join(CURVE_COLUMNS) + "\n")
    recent = deque(state.recent_success, maxlen=100)
    returns: deque[float] = deque(maxlen=100)
    stat_sums: dict[str, float] = {}
    stat_count = 0
    last_val: dict[str, Any] | None = None

    def checkpoint(path: Path) -> None:
        state.next_case = cases.next_index
        state.recent_success = list(recent)
        extra = {"loop": state.to_dict(), "torch_rng": torch.get_rng_state(),
                 "numpy_rng": rng.bit_generator.state}
        agent.save_checkpoint(path, extra=extra)

    def validate() -> dict[str, Any]:
        result = evaluate_policy(agent.policy(deterministic=True), config.env, episodes=config.eval_episodes,
                                 stream="val", num_envs=config.eval_num_envs, progress=False, name="SAC")
        m = result.metrics
        for key in ("success_rate", "collision_rate", "timeout_rate", "nav_time", "social_score", "return"):
            if m.get(key) is not None:
                writer.add_scalar(f"val/{key}", m[key], state.env_steps)
        row = [state.wall_time_s, state.env_steps, agent.num_updates, m["success_rate"], m["collision_rate"],
               m["timeout_rate"], m["nav_time"] if m["nav_time"] is not None else "",
               float(np.mean(recent)) if recent else ""]
        with open(curve_path, "a") as fh:
            fh.write(",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n")
        return m

    def out_of_time() -> bool:
        return config.time_budget_s is not None and state.wall_time_s >= config.time_budget_s

    bar = tqdm(total=config.total_env_steps, initial=min(state.env_steps, config.total_env_steps),
               unit="step", disable=not progress, dynamic_ncols=True, desc="train")
    t_prev = time.perf_counter()
    rate_t, rate_updates, rate_steps = t_prev, agent.num_updates, state.env_steps
    postfix: dict[str, str] = {}
    try:
        while state.env_steps < config.total_env_steps and not out_of_time():
            use_warmup = state.env_steps < config.warmup_steps and not resume
            actions = warmup(obs) if use_warmup else agent.act(obs, deterministic=False)
            step = env.step(actions)
            buffer.extend(make_transitions(obs, actions, step.obs, step.reward, step.terminated, step.truncated))
            if prefs is not None:
                prefs.observe(obs, actions, step)
                previous = prefs.reward_fn.version or prefs.resumed_version
                if prefs.tick() and config.reward.resets_critic_on(previous, prefs.reward_fn.version):
                    agent.reset_critic()  # PEBBLE: the exploration phase's Q values are for another reward
                    log.info("first learned reward (v%d) replaces the exploration reward: Q heads re-initialised",
                             prefs.reward_fn.version)
            obs = env.obs
            state.env_steps += config.num_envs
            for _, summary in step.episodes:
                state.episodes += 1
                recent.append(float(summary.outcome == "success"))
                returns.append(summary.episode_return)
            bar.update(config.num_envs)

            if len(buffer) >= learning_starts:
                state.update_debt += config.num_envs * config.updates_per_step
                while state.update_debt >= 1.0:
                    state.update_debt -= 1.0
                    stats = agent.update(buffer.sample())
                    for key, value in stats.items():
                        stat_sums[key] = stat_sums.get(key, 0.0) + value
                    stat_count += 1

            now = time.perf_counter()
            state.wall_time_s += now - t_prev
            t_prev = now

            if state.env_steps - state.last_log_step >= config.log_interval:
                state.last_log_step = state.env_steps
                dt = max(now - rate_t, 1e-9)
                ups, sps = (agent.num_updates - rate_updates) / dt, (state.env_steps - rate_steps) / dt
                rate_t, rate_updates, rate_steps = now, agent.num_updates, state.env_steps
                for key, total in stat_sums.items():
                    writer.add_scalar(f"learner/{key}", total / max(stat_count, 1), state.env_steps)
                stat_sums, stat_count = {}, 0
                writer.add_scalar("speed/updates_per_s", ups, state.env_steps)
                writer.add_scalar("speed/env_steps_per_s", sps, state.env_steps)
                writer.add_scalar("train/updates", agent.num_updates, state.env_steps)
                writer.add_scalar("train/episodes", state.episodes, state.env_steps)
                if prefs is not None:
                    for key, value in prefs.stats().items():
                        writer.add_scalar(f"reward_model/{key}", value, state.env_steps)
                if recent:
                    writer.add_scalar("train/success_rate", float(np.mean(recent)), state.env_steps)
                if returns:
                    writer.add_scalar("train/episode_return", float(np.mean(returns)), state.env_steps)
                postfix.update(upd_s=f"{ups:.0f}", succ=f"{np.mean(recent):.2f}" if recent else "-")
                bar.set_postfix(postfix, refresh=False)

            if config.eval_interval and state.env_steps - state.last_eval_step >= config.eval_interval:
                state.last_eval_step = state.env_steps
                last_val = validate()
                postfix["val"] = f"{last_val['success_rate']:.2f}"
                bar.set_postfix(postfix, refresh=False)
                if last_val["success_rate"] > state.best_val_success:
                    state.best_val_success = last_val["success_rate"]
                    checkpoint(best_path)
                t_prev = time.perf_counter()
                state.wall_time_s += t_prev - now

            if state.env_steps - state.last_checkpoint_step >= config.checkpoint_interval:
                state.last_checkpoint_step = state.env_steps
                checkpoint(last_path)
    finally:
        bar.close()

    checkpoint(last_path)
    if not best_path.exists():
        checkpoint(best_path)
    summary: dict[str, Any] = {
        "run_dir": str(run_dir), "checkpoint": str(last_path), "best_checkpoint": str(best_path),
        "env_steps": state.env_steps, "updates": agent.num_updates, "episodes": state.episodes,
        "wall_time_s": state.wall_time_s, "val": last_val, "best_val_success": state.best_val_success,
        "test": None, "test_table": None,
        "reward_model": prefs.stats() if prefs is not None else None,
    }
    if config.test_episodes:
        if config.test_checkpoint == "best":
            policy, _ = load_policy(best_path)
        else:
            policy = agent.policy(deterministic=True)
        result = evaluate_policy(policy, config.env, episodes=config.test_episodes, stream="test",
                                 num_envs=config.eval_num_envs, progress=progress, name="SAC")
        result.save_json(run_dir / "test.json")
        for key, value in result.metrics.items():
            if isinstance(value, (int, float)):
                writer.add_scalar(f"test/{key}", value, state.env_steps)
        summary["test"] = result.metrics
        summary["test_table"] = result.table()
        if progress:
            print(result.table())
    writer.close()
    return summary
