"""Process entry points of the distributed roles (``navistar replay|learner|actor``).

Each reads the run config from ``RUN_DIR/config.json``, joins the Zenoh
network at ``--connect`` and runs until the supervisor's stop message (or its
own end condition), then cleans up: the learner writes its final checkpoint,
the replay service its state, the actor flushes what it holds.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from pathlib import Path

import torch

from navistar.cluster import actor_config, replay_config
from navistar.files import WriteError
from navistar.training import TrainConfig
from protocol import Keys, ZenohConfig

log = logging.getLogger("navistar.roles")


def zenoh_client(connect: list[str]) -> ZenohConfig:
    return ZenohConfig(mode="client", connect=tuple(connect)) if connect else ZenohConfig()


def run_replay(cfg: TrainConfig, run_dir: Path, keys: Keys, zenoh_cfg: ZenohConfig, node_id: str = "replay-0") -> int:
    from replay.server import ReplayServer

    # Indexed writes/gathers are tiny; with several OpenMP threads on a busy machine they cost ~1000x more.
    torch.set_num_threads(1)
    server = ReplayServer(replay_config(cfg), keys, zenoh_cfg, run_dir / "replay",
                          expected_dims=(cfg.env.history_length, cfg.env.num_humans + 1), node_id=node_id)
    log.info("replay serving with %d stored transitions", len(server.store.buffer))
    server.serve()
    return 0


def run_actor(cfg: TrainConfig, keys: Keys, zenoh_cfg: ZenohConfig, actor_id: str, index: int = 0) -> int:
    from actors.policy import NetworkPolicy
    from actors.worker import ActorWorker
    from navistar.node import Node
    from navistar.transport import ZenohExperienceSink, ZenohReplayPace, ZenohWeightsSource

    torch.set_num_threads(cfg.cluster.actor_torch_threads)
    restarts = int(os.environ.get("NAVISTAR_RESTARTS", "0"))
    seed = cfg.seed * 1_000_003 + index * 7919 + restarts  # distinct case streams per actor and restart
    node = Node("actor", actor_id, keys, zenoh_cfg)
    policy = NetworkPolicy(cfg.env, cfg.encoder, cfg.learner.actor_hidden)
    worker = ActorWorker(actor_id, cfg.env, actor_config(cfg), policy, ZenohExperienceSink(node, actor_id),
                         ZenohWeightsSource(node), seed=seed)
    # In a learned-reward run the reward model cuts its segments from the same stream: wait for it too.
    pace = ZenohReplayPace(node, consumers=("reward",) if cfg.reward.kind == "learned" else ())
    try:
        while not node.stop.is_set():
            if pace.ahead() > 0:  # the learner is behind: keep the replay ratio, don't flood the buffer
                worker.flush()
                node.report("throttled", worker.stats())
                node.stop.wait(0.02)
                continue
            try:
                worker.step()
            except ValueError as err:  # weights for another architecture: keep acting with what we have
                node.rejections.reject("schema", str(err))
            node.report("running", worker.stats())
        worker.flush()
    finally:
        node.report("stopped", worker.stats(), force=True)
        node.close()
    return 0


def run_learner(cfg: TrainConfig, run_dir: Path, keys: Keys, zenoh_cfg: ZenohConfig, resume: bool = False,
                node_id: str = "learner-0") -> int:
    from torch.utils.tensorboard import SummaryWriter

    from learner.agent import SacAgent
    from learner.service import LearnerWorker
    from navistar.node import Node
    from navistar.transport import ZenohBatchSource, ZenohWeightsSink

    if cfg.cluster.learner_torch_threads:
        torch.set_num_threads(cfg.cluster.learner_torch_threads)
    torch.manual_seed(cfg.seed)
    agent = SacAgent(cfg.env, cfg.encoder, cfg.learner)
    last = run_dir / "checkpoints" / "last.pt"
    elapsed_before, resumed_reward = 0.0, 0
    if resume and last.exists():
        extra = agent.load_checkpoint(last)
        elapsed_before, resumed_reward = float(extra.get("wall_time_s", 0.0)), extra["reward_version"]
        log.info("learner resumed from %s at %d updates", last, agent.num_updates)
    node = Node("learner", node_id, keys, zenoh_cfg)
    refresh_reward = None
    if cfg.reward.kind == "learned":  # relabel every batch with the newest reward-model weights
        from reward_model.roles import learner_reward_hook

        refresh_reward = learner_reward_hook(cfg, agent, node, resumed_reward)
    source = ZenohBatchSource(node, node_id, cfg.learner.batch_size, prefetch=cfg.cluster.prefetch)
    worker = LearnerWorker(agent, source, ZenohWeightsSink(node), publish_every=cfg.cluster.publish_every)
    writer = SummaryWriter(str(run_dir / "tb"))
    started = time.monotonic()

    last_checkpoint = [time.monotonic()]

    def checkpoint() -> None:
        agent.save_checkpoint(last, extra={"wall_time_s": elapsed_before + time.monotonic() - started,
                                           "env_steps": worker.env_steps, "policy_version": worker.policy_version})
        last_checkpoint[0] = time.monotonic()

    failed: WriteError | None = None

    def finished() -> bool:
        over_time = cfg.time_budget_s is not None and elapsed_before + time.monotonic() - started >= cfg.time_budget_s
        return worker.env_steps >= cfg.total_env_steps or over_time

    first_reward_due, waiting_logged = cfg.reward.first_round_due, False
    try:
        while not node.stop.is_set() and not finished():
            if refresh_reward is not None:
                refresh_reward()
                if agent.reward_fn.version == 0 and (resumed_reward or worker.env_steps >= first_reward_due):
                    # A resumed learner waits for the (restarting) reward model rather than learn a zero reward;
                    # a fresh one explores (PEBBLE) only until the first feedback round, then waits for r̂, which
                    # also pauses the actors (the replay's ratio): a slow teacher must not stretch the
                    # exploration phase or let the run end before the method's reward was ever used.
                    if not waiting_logged:
                        log.info("learner waits for the first learned reward (%d env steps; the first feedback "
                                 "round is due at %d)", worker.env_steps, first_reward_due)
                        waiting_logged = True
                    node.report("waiting for reward", worker.stats())
                    node.stop.wait(0.05)
                    continue
            if worker.step():
                updates = agent.num_updates
                if updates % 100 == 0:
                    for key, value in worker.stats().items():
                        writer.add_scalar(f"learner/{key}", value, updates)
                if (updates % cfg.cluster.checkpoint_every_updates == 0
                        or time.monotonic() - last_checkpoint[0] >= cfg.cluster.checkpoint_every_s):
                    checkpoint()
            node.report("running", worker.stats())
        worker.publish()
        checkpoint()
        log.info("learner done: %d updates, %d env steps", agent.num_updates, worker.env_steps)
    except WriteError as err:  # disk full / read-only: the previous checkpoint is intact; stop cleanly, say why
        failed = err
        log.error("learner stopped: %s (the previous checkpoint, if any, is intact)", err)
    finally:
        source.close()
        with contextlib.suppress(Exception):
            writer.close()
        node.report("stopped", worker.stats(), force=True)
        node.close()
    return 1 if failed else 0
