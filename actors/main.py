"""The actor role: steps its environments while the replay keeps up; its process main.

:class:`ActorLoop` is placement-free (the serial runner steps it beside the learner over the
in-process transport); :func:`run_actor` runs it as ``navistar actor`` in a cluster, over Zenoh.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from actors.worker import ActorConfig, ActorPolicy, ActorWorker
from crowd_env.config import EnvConfig
from protocol import Keys
from runtime.config import ConfigError
from runtime.interfaces import ReplayPace
from runtime.session import ZenohConfig

Report = Callable[[str, dict[str, float]], None]


class ActorLoop:
    """Step :class:`ActorWorker` unless the replay says the learner is behind (then hold what it has)."""

    def __init__(self, worker: ActorWorker, pace: ReplayPace, report: Report,
                 reject: Callable[[str, str], None]) -> None:
        self.worker, self.pace, self.report, self.reject = worker, pace, report, reject

    def step(self) -> bool:
        """One batched env step; False when throttled (the learner is behind: keep the replay ratio)."""
        if self.pace.ahead() > 0:
            if self.pace.receiving():  # held back by the learner: send what is pending; by a silent replay: hold it
                self.worker.flush()
            self.report("throttled", self.stats())
            return False
        try:
            self.worker.step()
        except ValueError as err:  # weights for another architecture: keep acting with what we have
            self.reject("schema", str(err))
        self.report("running", self.stats())
        return True

    def stats(self) -> dict[str, float]:
        pace_stats = getattr(self.pace, "stats", None)
        return {**self.worker.stats(), **(pace_stats() if pace_stats is not None else {})}

    def close(self) -> None:
        self.worker.flush()


def actor_seed(run_seed: int, index: int, restarts: int) -> int:
    """Distinct training-case streams per actor and per restart of it."""
    return run_seed * 1_000_003 + index * 7919 + restarts


def run_actor(env: EnvConfig, policy: ActorPolicy, cfg: ActorConfig, keys: Keys, zenoh_cfg: ZenohConfig, actor_id: str,
              seed: int, wait_for: tuple[str, ...] = ()) -> int:
    """``navistar actor``: until the supervisor's stop. ``policy``: the actor's copy of the run's policy (its
    method builder makes it, navistar.builders); ``wait_for``: roles that must be up before streaming (the reward
    model of a learned-reward run cuts its segments from the same stream)."""
    from runtime.node import Node
    from runtime.transport import ZenohExperienceSink, ZenohReplayPace, ZenohWeightsSource

    torch.set_num_threads(cfg.torch_threads)
    node = Node("actor", actor_id, keys, zenoh_cfg)
    sink = ZenohExperienceSink(node, actor_id)
    worker = ActorWorker(actor_id, env, cfg, policy, sink, ZenohWeightsSource(node), seed=seed)
    pace = ZenohReplayPace(node, consumers=wait_for, sent=sink.sent)
    loop = ActorLoop(worker, pace, node.report, node.rejections.reject)
    try:
        while not node.stop.is_set():
            if not loop.step():
                node.stop.wait(0.02)
            if (denied := pace.denied()) is not None:  # sending on for ever into a router that drops it all
                raise ConfigError(f"actor {actor_id}: {denied}")
        loop.close()
    finally:
        node.report("stopped", worker.stats(), force=True)
        node.close()
    return 0
