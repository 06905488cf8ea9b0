"""The learner role: SAC (or PPO) updates on replay batches, policy weights out, checkpoints.

:class:`LearnerLoop` is the role itself, placement-free: the serial runner steps it in one process
beside the other roles (in-process transport), :func:`run_learner` is its process main in a
cluster (``navistar learner``, Zenoh transport). It stops at the run's env-step or time budget and
always leaves ``checkpoints/last.pt``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from learner.agent import AgentBase
from learner.config import LearnerLoopConfig
from learner.service import LearnerWorker, OnPolicyWorker
from networks.exploration import critic_reset_due, learner_waits_for_reward
from protocol import Keys
from runtime.files import WriteError, atomic_write_text, check_writable
from runtime.interfaces import WeightsSource
from runtime.session import ZenohConfig

log = logging.getLogger("navistar.learner")

Report = Callable[[str, dict[str, float]], None]
# (agent, node) -> (the learner's worker, the source it reads from): the run's method builder makes it.
MakeWorker = Callable[[AgentBase, Any], tuple[LearnerWorker | OnPolicyWorker, Any]]


@dataclasses.dataclass(frozen=True)
class RewardPlan:
    """A learned reward for the learner to relabel its batches with (the run config decides it).

    ``make(resumed_version)`` builds the reward function (a :class:`networks.reward.LearnedReward`);
    a fresh learner explores (PEBBLE, :mod:`networks.exploration`) until ``first_round_due`` env steps, then
    waits for the first weights; ``reset_critic``: re-initialise the Q heads when the first learned reward arrives.
    """

    make: Callable[[int], Any]
    first_round_due: int
    reset_critic: bool


def tensorboard_writer(folder: Path):
    """A TensorBoard SummaryWriter on ``folder``; :class:`WriteError` first if nothing can be written there (a
    writer made there anyway fails later, in its own thread)."""
    from torch.utils.tensorboard import SummaryWriter

    check_writable(folder / "events.out.tfevents.probe")
    return SummaryWriter(str(folder))


def _quiet_tensorboard_threads(args: threading.ExceptHookArgs) -> None:
    # TensorBoard's writer thread dies on an I/O error with a traceback, then hands the same error to the next
    # write, where GuardedWriter warns once: the traceback only buries that warning.
    if type(args.thread).__name__ == "_AsyncWriterThread" and issubclass(args.exc_type, OSError):
        return
    _previous_excepthook(args)


_previous_excepthook = threading.excepthook


class GuardedWriter:
    """A TensorBoard writer whose failures (disk full, read-only run folder) cost curve points, never the learner.

    The first failure is warned about once and the broken writer dropped (TensorBoard's writer thread stays dead
    after an I/O error); every ``retry_s`` a new one is made with ``reopen`` (None: no more TensorBoard writes).
    """

    def __init__(self, writer: Any, reopen: Callable[[], Any] | None = None, retry_s: float = 60.0) -> None:
        self.writer, self.reopen, self.retry_s = writer, reopen, retry_s
        threading.excepthook = _quiet_tensorboard_threads
        self.failed_at: float | None = None
        self.failures = 0  # calls that failed or were skipped while the writer was down

    def add_scalar(self, tag: str, value: float, step: int) -> None:
        self._call("add_scalar", tag, value, step)

    def flush(self) -> None:
        self._call("flush")

    def close(self) -> None:
        if self.writer is not None:
            with contextlib.suppress(Exception):  # a clean stop must not turn into a crash on a broken disk
                self.writer.close()

    def _call(self, name: str, *args: Any) -> None:
        if self.writer is None and not self._reopened():
            self.failures += 1
            return
        try:
            getattr(self.writer, name)(*args)
        except (OSError, RuntimeError) as err:  # RuntimeError: a writer closed by its own failed thread
            self.failures += 1
            if self.failed_at is None:
                log.warning("learner: TensorBoard write failed (%s); training continues without TensorBoard curves"
                            "%s", err, f", retrying every {self.retry_s:.0f} s" if self.reopen else "")
            self.failed_at = time.monotonic()
            self.close()
            self.writer = None

    def _reopened(self) -> bool:
        if self.reopen is None or self.failed_at is None or time.monotonic() - self.failed_at < self.retry_s:
            return False
        try:
            self.writer = self.reopen()
        except (OSError, RuntimeError):
            self.failed_at = time.monotonic()
            return False
        log.info("learner: TensorBoard writes work again (%d were lost)", self.failures)
        self.failed_at = None
        return True


class LearnerLoop:
    """One learner, stepped by its placement until :meth:`done`; :meth:`finish` publishes and checkpoints.

    A :class:`runtime.interfaces.Saveable`: :meth:`save` writes ``checkpoint_path``, :meth:`restore` (before
    the first step) resumes the agent, the run's clock and the reward version from it.
    """

    def __init__(self, agent: AgentBase, worker: LearnerWorker | OnPolicyWorker, cfg: LearnerLoopConfig,
                 checkpoint_path: Path, report: Report, reject: Callable[[str, str], None],
                 reward: RewardPlan | None = None, reward_weights: WeightsSource | None = None, writer=None,
                 hooks: tuple[Callable[[LearnerLoop], None], ...] = ()) -> None:
        self.agent, self.worker, self.cfg = agent, worker, cfg
        self.checkpoint_path, self.report, self.reject = checkpoint_path, report, reject
        self.writer = writer if writer is None or isinstance(writer, GuardedWriter) else GuardedWriter(writer)
        # The highest policy version published so far, written before its weights go out: a learner restarted
        # from an older checkpoint continues above it (checkpoints/published.json).
        self.published_path = checkpoint_path.with_name("published.json")
        self._published_failing = False
        worker.before_publish = self._record_published
        self.hooks = hooks  # called after every update (e.g. the run's validation; they check their own period)
        self.hook_stats: dict[str, float] = {}  # what hooks add to the learner's status (e.g. val_success_rate)
        self.resumed: dict[str, Any] = {}  # the restored checkpoint's extras (wall_time_s, env_steps, ...)
        self.elapsed_before = 0.0
        self.resumed_reward = 0
        self.plan, self.reward_weights, self.reward = reward, reward_weights, None
        self._use_reward(0)
        self.started = time.monotonic()
        self.last_checkpoint = time.monotonic()
        self.waiting_logged = False

    def _use_reward(self, resumed_version: int) -> None:
        if self.plan is not None:
            self.reward = self.plan.make(resumed_version)
            self.agent.set_reward_function(self.reward)

    def _record_published(self, version: int) -> None:
        try:
            atomic_write_text(self.published_path, json.dumps({"policy_version": version}) + "\n")
            self._published_failing = False
        except WriteError as err:  # the weights still go out; only a restart before the disk is back may go back
            if not self._published_failing:
                log.warning("learner: %s; policy versions go out unrecorded (a learner restarted now could "
                            "publish versions its actors already passed)", err)
            self._published_failing = True

    def published_before(self) -> int:
        """The highest policy version a previous learner of this run published (0: none, or no record)."""
        try:
            version = json.loads(self.published_path.read_text())["policy_version"]
        except FileNotFoundError:
            return 0
        except (OSError, ValueError, KeyError, TypeError) as err:
            log.warning("learner: ignoring %s (%s)", self.published_path, err)
            return 0
        return version if isinstance(version, int) and version >= 0 else 0

    def restore(self) -> bool:
        """Resume from ``checkpoint_path`` (False if there is none): the agent's weights, optimisers and update
        count, the run's wall time, and the learned reward's version (a learner trained on r̂ neither explores
        nor resets its critic again). Policy versions continue above every one published before, so the actors,
        which ignore a version they have passed, take the restarted learner's weights at once."""
        if self.agent.num_updates:
            return False
        published = self.published_before()
        if not self.checkpoint_path.is_file():
            self.worker.continue_versions_after(published)
            return False
        self.resumed = self.agent.load_checkpoint(self.checkpoint_path)
        self.worker.continue_versions_after(max(published, int(self.resumed.get("policy_version", 0))),
                                            int(self.resumed.get("version_offset", 0)))
        self.elapsed_before = float(self.resumed.get("wall_time_s", 0.0))
        self.resumed_reward = int(self.resumed.get("reward_version", 0))
        self._use_reward(self.resumed_reward)
        self.started = time.monotonic()
        self.worker.count_rate_from_now()
        log.info("learner resumed from %s at %d updates; policy versions continue above v%d", self.checkpoint_path,
                 self.agent.num_updates, self.worker.policy_version)
        return True

    def save(self) -> None:
        """Write ``checkpoints/last.pt`` (atomically; the previous one stays until the new one is complete)."""
        self.checkpoint()

    def elapsed_s(self) -> float:
        return self.elapsed_before + time.monotonic() - self.started

    def done(self) -> bool:
        over_time = self.cfg.time_budget_s is not None and self.elapsed_s() >= self.cfg.time_budget_s
        episodes = self.cfg.total_episodes is not None and self.worker.episodes >= self.cfg.total_episodes
        return self.worker.env_steps >= self.cfg.total_env_steps or episodes or over_time

    def step(self) -> bool:
        """One update if a batch is there (False: nothing to do now, e.g. waiting for the first reward)."""
        if self.reward is not None:
            self._refresh_reward()
            if self._waits_for_reward():
                self.report("waiting for reward", self.stats())
                return False
        updated = self.worker.step()
        if updated:
            updates = self.agent.num_updates
            if self.writer is not None and updates % self.cfg.log_every_updates == 0:
                for key, value in self.worker.stats().items():
                    self.writer.add_scalar(f"learner/{key}", value, updates)
            if (updates % self.cfg.checkpoint_every_updates == 0
                    or time.monotonic() - self.last_checkpoint >= self.cfg.checkpoint_every_s):
                self.checkpoint()
            for hook in self.hooks:
                hook(self)
        self.report("running", self.stats())
        return updated

    def stats(self) -> dict[str, float]:
        """The learner's status: the worker's counters and what the hooks measured."""
        return {**self.worker.stats(), **self.hook_stats}

    def _waits_for_reward(self) -> bool:
        # PEBBLE's phase ends at the first feedback round (networks.exploration, which says why it waits).
        assert self.plan is not None
        if not learner_waits_for_reward(self.reward.version, self.resumed_reward, self.worker.env_steps,
                                        self.plan.first_round_due):
            return False
        if not self.waiting_logged:
            log.info("learner waits for the first learned reward (%d env steps; the first feedback round is due "
                     "at %d)", self.worker.env_steps, self.plan.first_round_due)
            self.waiting_logged = True
        return True

    def _refresh_reward(self) -> bool:
        message = self.reward_weights.latest() if self.reward_weights is not None else None
        if message is None:
            return False
        previous = self.reward.version or self.resumed_reward
        try:
            loaded = self.reward.load(message)
        except ValueError as err:  # another architecture: keep the current reward
            self.reject("schema", str(err))
            return False
        if loaded and critic_reset_due(self.plan.reset_critic, previous, self.reward.version):
            self.agent.reset_critic()  # PEBBLE: the exploration phase's Q values are for another reward
            log.info("first learned reward (v%d) replaces the exploration reward: Q heads re-initialised",
                     self.reward.version)
        return loaded

    def checkpoint(self, path: Path | None = None) -> None:
        """Write ``checkpoints/last.pt`` (or ``path``, e.g. the best policy so far)."""
        self.agent.save_checkpoint(path or self.checkpoint_path, extra={
            "wall_time_s": self.elapsed_s(), "env_steps": self.worker.env_steps,
            "policy_version": self.worker.policy_version, "version_offset": self.worker.version_offset})
        if path is None:
            self.last_checkpoint = time.monotonic()

    def finish(self) -> None:
        self.worker.publish()
        self.checkpoint()
        log.info("learner done: %d updates, %d env steps", self.agent.num_updates, self.worker.env_steps)


def run_learner(agent: AgentBase, make_worker: MakeWorker, cfg: LearnerLoopConfig, run_dir: Path, keys: Keys,
                zenoh_cfg: ZenohConfig, resume: bool = False, reward: RewardPlan | None = None,
                torch_threads: int = 1, hooks: tuple[Callable[[LearnerLoop], None], ...] = (),
                node_id: str = "learner-0", replica_timeout_s: float | None = None) -> int:
    """``navistar learner``: the learner of a cluster, until the budget or the supervisor's stop.

    ``agent`` and ``make_worker`` come from the run's method builder (navistar.builders): ``make_worker(agent,
    node)`` returns the worker and the Zenoh source it reads from (closed at the end). ``replica_timeout_s``:
    share the updates with data-parallel replicas (learner/replicas.py), waiting this long for each at most;
    None: the learner alone."""
    from torch.utils.tensorboard import SummaryWriter

    from runtime.node import Node
    from runtime.transport import ZenohWeightsSource

    if torch_threads:
        torch.set_num_threads(torch_threads)
    last = run_dir / "checkpoints" / "last.pt"
    node = Node("learner", node_id, keys, zenoh_cfg)
    worker, source = make_worker(agent, node)
    leader = None
    if replica_timeout_s is not None:
        from learner.replicas import ReplicaLeader

        leader = ReplicaLeader(node, agent, timeout_s=replica_timeout_s)
        hooks = (*hooks, lambda loop: loop.hook_stats.update(leader.stats))  # replicas, missed shares, states
    writer = GuardedWriter(SummaryWriter(str(run_dir / "tb")), reopen=lambda: tensorboard_writer(run_dir / "tb"))
    loop = LearnerLoop(agent, worker, cfg, last, node.report, node.rejections.reject, reward=reward,
                       reward_weights=ZenohWeightsSource(node, "reward") if reward is not None else None,
                       writer=writer, hooks=hooks)
    if resume:
        loop.restore()
    failed: WriteError | None = None
    try:
        while not node.stop.is_set() and not loop.done():
            if not loop.step() and loop.reward is not None and loop.reward.version == 0:
                node.stop.wait(0.05)  # waiting for the first reward (a missing batch already waited)
        loop.finish()
    except WriteError as err:  # disk full / read-only: the previous checkpoint is intact; stop cleanly, say why
        failed = err
        log.error("learner stopped: %s (the previous checkpoint, if any, is intact)", err)
    finally:
        if leader is not None:
            from learner.replicas import state_digest

            log.info("learner at update %d: state digest %s (replicas that stayed in step hold the same)",
                     agent.num_updates, state_digest(agent))
            leader.close()
        source.close()
        writer.close()
        node.report("stopped", loop.stats(), force=True)
        node.close()
    return 1 if failed else 0
