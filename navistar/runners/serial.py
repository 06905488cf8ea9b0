"""The serial placement: every role of a run in this process, over the in-process transport.

``train(config, run_dir)`` builds what ``navistar train`` starts as processes (``cluster.num_actors``
actors, the replay store, the learner and, with ``reward.kind=learned``, the reward model with its
scripted teacher) and steps them in turn; the replay's samples-per-insert limit paces the actors
against the learner exactly as in a cluster. It writes into ``run_dir``::

    config.json            the run config
    checkpoints/last.pt    the learner's checkpoint (cluster.checkpoint_every_updates / _s, and at the end)
    checkpoints/best.pt    the best policy on validation so far (eval_interval)
    curve.csv              validation rows (navistar.runners.hooks.CURVE_COLUMNS)
    replay/                the replay store's memory-mapped transitions and state
    reward_model/          labels and published reward weights (reward.kind=learned)
    test.json              the final test on held-out cases
    cluster_curve.csv      the run's status every 10 s (the cluster's columns: deploy.monitor.RunMonitor)
    tb/                    TensorBoard event files (tb/cluster: the same columns)

``train(config, run_dir, resume=True)`` continues from ``last.pt`` and the stored replay, as a
resumed cluster does.

Ctrl-C or SIGTERM stops the run between two steps (never inside an update: a library's context manager can turn
an interrupt there into an unrelated error), writes the learner's checkpoint and raises ``KeyboardInterrupt``;
a second signal interrupts at once.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from actors.main import ActorLoop, actor_seed
from actors.worker import ActorWorker
from deploy.monitor import RunMonitor
from learner.main import GuardedWriter, LearnerLoop, tensorboard_writer
from navistar.builders import run_builder
from navistar.runners.hooks import Validation, check_run_dir, final_test_summary, run_summary
from navistar.runners.roles import actor_config, learner_loop_config, local_roles, replay_config, reward_plan
from navistar.training import TrainConfig
from protocol.messages import OUTCOME_CODES
from protocol.rejections import RejectionCounter
from protocol.schemas import transition_bytes
from replay.store import ReplayStore
from runtime.allocator import tune_allocator
from runtime.config import ConfigError
from runtime.interfaces import Saveable
from runtime.transport import InProcessHub

log = logging.getLogger("navistar.serial")


def _check_serial(config: TrainConfig) -> None:
    """What only a serial run refuses (the run folder's checks are both placements': hooks.check_run_dir)."""
    if config.cluster.num_actors < 1:
        raise ConfigError("cluster.num_actors: a serial run has no remote actors; it needs at least 1 (each steps "
                          "num_envs environments in this process)")
    if config.cluster.data_parallel:
        raise ConfigError("cluster.learner_replicas: data-parallel replicas are processes beside the learner (each "
                          "on its own cores); a serial run has one process: use the cluster (navistar train "
                          "without --serial), or set cluster.learner_replicas=0 and cluster.remote_replicas=0")
    if ("reward", "reward-0") in local_roles(config) and not config.reward.scripted_teacher:
        raise ConfigError("reward.scripted_teacher: a serial run has no other preference source (nobody could "
                          "label, and the learner would wait for its first reward forever); use the cluster "
                          "(navistar train) with `navistar label` attached, or keep the scripted teacher")


def train(config: TrainConfig, run_dir: str | Path | None = None, resume: bool = False, progress: bool = True,
          started: Callable[[], None] | None = None, run_id: str | None = None) -> dict[str, Any]:
    """Train in one process as ``config`` says, then test; returns the run's summary (navistar.runners.hooks.
    run_summary: the cluster placement's keys; files: see the module docstring).

    ``started`` is called once the run's config is written (an error before it leaves the folder untouched);
    ``run_id`` is the cluster's signature's (one process has no Zenoh id)."""
    from torch.utils.tensorboard import SummaryWriter

    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / time.strftime("serial-%Y%m%d-%H%M%S")
    _check_serial(config)
    check_run_dir(config, run_dir, resume)
    config.save(run_dir / "config.json")  # makes the folder (a WriteError names a full or read-only disk)
    if started is not None:
        started()
    if config.cluster.learner_torch_threads:
        torch.set_num_threads(config.cluster.learner_torch_threads)
    # As every cluster role's Node does: the learner's activations (MBs each, freed every update) stay mapped
    # instead of page-faulting in again (paper-cpu's update 1.16x faster, runtime/allocator.py).
    tune_allocator()
    T, A = config.env.history_length, config.env.num_humans + 1
    last = run_dir / "checkpoints" / "last.pt"
    rejections = RejectionCounter("serial")  # in one process a rejection is a bug: it is logged and counted
    # What the cluster's supervisor shows, fed from the roles' reports instead of status messages.
    monitor = RunMonitor(run_dir / "cluster_curve.csv", tb_dir=run_dir / "tb" / "cluster", progress=progress,
                         desc="train (serial)", name="serial", resumed=resume)

    def reporter(role: str, node_id: str):
        def report(state: str, stats: dict[str, float]) -> None:
            monitor.record_status(role, node_id, state, stats)
        return report

    store = ReplayStore(replay_config(config), run_dir / "replay", transition_bytes=transition_bytes(T, A))
    hub = InProcessHub(store)
    method, roles = run_builder(config), local_roles(config)
    agent = method.make_agent(config.env, config.encoder, config.learner, config.seed)
    # A failing TensorBoard write (disk full, read-only folder) warns and costs curve points, never the run.
    writer = GuardedWriter(SummaryWriter(str(run_dir / "tb")), reopen=lambda: tensorboard_writer(run_dir / "tb"))
    validation = Validation(config, run_dir, writer)
    learner = LearnerLoop(agent, method.make_worker(agent, hub, hub, config, in_process=True),
                          learner_loop_config(config), last, reporter("learner", "learner-0"), rejections.reject,
                          reward=reward_plan(config), reward_weights=hub.weights_source("reward"), writer=writer,
                          hooks=(validation,))
    preferences = (_preference_roles(config, run_dir, hub, reporter("reward", "reward-0"))
                   if ("reward", "reward-0") in roles else None)
    saveables: list[Saveable] = [learner, store] + ([preferences.model] if preferences is not None else [])
    if resume:  # the cluster's roles restore the same way when their processes start
        for part in saveables:
            part.restore()
    # cluster.num_actors actors, each with the seed its process would have; after a resume they play other
    # training cases than the first part did (as restarted actors do).
    actors = []
    for index, actor_id in enumerate(node_id for role, node_id in roles if role == "actor"):
        seed = actor_seed(config.seed, index, int(learner.resumed.get("env_steps", 0)))
        worker = ActorWorker(actor_id, config.env, actor_config(config),
                             method.make_policy(config.env, config.encoder, config.learner, seed=seed), hub,
                             hub.weights_source("policy"), seed=seed)
        actors.append(ActorLoop(worker, hub, reporter("actor", actor_id), rejections.reject))
        monitor.set_alive(f"actor/{actor_id}", True)

    recent: deque[float] = deque(maxlen=100)
    returns: deque[float] = deque(maxlen=100)
    episodes = 0
    next_tick = 0.0
    try:
        with _stop_between_steps() as stop:
            while not learner.done() and not stop.is_set():
                consumed = store.samples  # an on-policy learner's read consumes what it scans (ReplayStore.recent)
                acted = sum(actor.step() for actor in actors) > 0
                if preferences is not None:
                    preferences.step(store.inserts)
                learned = learner.step()
                for message in hub.drain_episodes():
                    episodes += len(message.arrays["outcome"])
                    monitor.record_outcomes(message.arrays["outcome"].tolist())
                    recent.extend((message.arrays["outcome"] == OUTCOME_CODES["success"]).astype(float))
                    returns.extend(message.arrays["episode_return"].astype(float))
                if not acted and not learned and learner.reward is None and store.samples == consumed:
                    raise RuntimeError("serial run stalled: the actor is throttled and the learner gets no batch "
                                       f"(replay {store.stats()})")
                if time.monotonic() >= next_tick:  # as often as the supervisor's loop
                    next_tick = time.monotonic() + 0.5
                    monitor.record_status("replay", "replay-0", "running", store.stats())
                    monitor.tick()
        learner.finish()  # a checkpoint, also when interrupted: the run resumes from here
        if stop.is_set():
            raise KeyboardInterrupt(f"stopped by {stop.signal_name}; the run resumes from {last}")
        for actor in actors:
            actor.close()
    finally:
        monitor.close()
        for part in saveables[1:]:  # the learner saved in finish() (not again after a failure: keep its last)
            part.save()
        if preferences is not None:
            preferences.close()
    if rejections.counts:
        log.warning("serial run: messages rejected in-process: %s", dict(rejections.counts))
    summary = run_summary(
        config, run_dir, monitor.summary(), env_steps=learner.worker.env_steps, updates=agent.num_updates,
        episodes=episodes, train_success_rate=float(np.mean(recent)) if recent else None,
        episode_return=float(np.mean(returns)) if returns else None, wall_time_s=learner.elapsed_s(),
        val=validation.last, best_val_success=validation.best,
        reward_model=(monitor.view.role_stats("reward") or [None])[0])
    summary.update(final_test_summary(config, run_dir, progress, writer=writer, env_steps=summary["env_steps"]))
    writer.close()
    return summary


class _StopRequest(threading.Event):
    signal_name = ""


@contextlib.contextmanager
def _stop_between_steps() -> Iterator[_StopRequest]:
    """The first SIGINT / SIGTERM sets the yielded event (the loop stops at its next check); a second one
    interrupts at once. Handlers are restored on the way out (only the main thread can hold them)."""
    stop = _StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def request(signum: int, frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt(f"stopped by a second {signal.Signals(signum).name}")
        stop.signal_name = signal.Signals(signum).name
        stop.set()

    previous = {sig: signal.signal(sig, request) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class _PreferenceRoles:
    """The reward model and its scripted teacher, stepped beside the learner."""

    def __init__(self, model, loop, teacher) -> None:
        self.model, self.loop, self.teacher = model, loop, teacher

    def step(self, run_steps: int) -> None:
        self.model.observe_run_steps(run_steps)  # the run's env steps: the replay's inserts, as in a cluster
        self.loop.step()
        while self.teacher.step():  # answer every ready query
            pass

    def close(self) -> None:
        self.model.store.close()


def _preference_roles(config: TrainConfig, run_dir: Path, hub: InProcessHub, report) -> _PreferenceRoles:
    from reward_model.server import RewardModelLoop
    from reward_model.service import RewardModel
    from reward_model.sources import InProcessPreferences, TeacherLoop
    from reward_model.store import LabelStore

    store = LabelStore(run_dir / "reward_model" / "labels.sqlite")
    model = RewardModel(config.reward, config.env.num_humans + 1, config.env.time_step, store)
    hub.on_transitions(lambda message: model.add_transitions(message.arrays, message.meta["actor_id"]))
    teacher = TeacherLoop(InProcessPreferences(model, "teacher-0"), config.reward.teacher)
    return _PreferenceRoles(model, RewardModelLoop(model, hub, report), teacher)
