"""Shared fixtures (loopback Zenoh endpoints on free ports, scouting always off) and the helpers several test
modules use (tiny runs, messages, rollouts, run folders)."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import pytest

from runtime.session import ZenohConfig


def pytest_configure(config):
    """On a pytest-xdist worker, torch computes on one thread: two workers with torch's default (a thread per
    core) oversubscribe the cores, and its spinning threads made an in-process test 6-40x slower (2.7 s alone,
    17-109 s on a worker). A serial run ends up there too: the first serial training in the process sets it."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(autouse=True)
def _signal_handlers_restored():
    """Every test starts with the handlers the last one found: a Node opened in the main thread takes SIGINT and
    SIGTERM for good (a role's process is the node's), which left pytest deaf to Ctrl-C and failed a later test
    that checks what train() restores (which test ran before it decides that, more so on xdist workers)."""
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    yield
    for sig, handler in before.items():
        signal.signal(sig, handler)


@pytest.fixture
def zenoh_pair():
    """(listener config, connector config) for two peers on a fresh loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return ZenohConfig(listen=(endpoint,)), ZenohConfig(connect=(endpoint,))


def random_experience(env, transitions: int, seed: int = 0, num_envs: int = 8):
    """An in-process hub whose replay store holds ``transitions`` that a real actor collected with uniform
    random actions: the learner's batches in the protocol's layout (``hub.sample(n)``)."""
    from actors.policy import NetworkPolicy
    from actors.worker import ActorConfig, ActorWorker
    from networks.config import EncoderConfig, MlpConfig
    from replay.store import ReplayConfig, ReplayStore
    from runtime.transport import InProcessHub

    store = ReplayStore(ReplayConfig(capacity=transitions, min_size_to_sample=1, samples_per_insert=0,
                                     memory_mapped=False), seed=seed)
    hub = InProcessHub(store)
    actor = ActorWorker("a0", env, ActorConfig(num_envs=num_envs, send_every=1, warmup_policy="random"),
                        NetworkPolicy(env, EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)), (8,)), hub,
                        hub.weights_source(), seed=seed)
    while store.inserts < transitions:
        actor.step()
    return hub


# ------------------------------------------------------------------ helpers several test modules share
# Overrides of the quick preset that make a cluster or serial run seconds long (tiny() applies them).
TINY = [
    "env.num_humans=3", "encoder.kind=mlp", "encoder.mlp.width=32", "learner.actor_hidden=[32,32]",
    "learner.critic_hidden=[32,32]", "learner.batch_size=32", "warmup_steps=200", "num_envs=4",
    "test_episodes=0", "eval_interval=0", "cluster.publish_every=10", "cluster.restart_delay_s=0.5",
    "cluster.warm_spares=0",  # a spare's imports would cost each short test run seconds of CPU (test_cluster)
    "reward.kind=handcrafted",  # the quick preset's learned reward adds two roles; tests that want it say so
]


def tiny(**changes):
    """The quick preset with :data:`TINY` and no time budget (``changes``: top-level TrainConfig fields)."""
    from navistar.training import TrainConfig

    return TrainConfig.quick().with_overrides(TINY).replace(**{"time_budget_s": None, **changes})


def sigkill_role(run_dir, run_id: str, command: str) -> list[int]:
    """SIGKILL the processes of run ``run_id`` (in ``run_dir``) whose command line runs ``command`` (e.g.
    ``"learner --connect"``); returns their pids."""
    victims = [p for p in processes_mentioning(f"{run_dir} --run-id {run_id}") if p in processes_mentioning(command)]
    for pid in victims:
        os.kill(pid, signal.SIGKILL)
    return victims


def processes_mentioning(text: str) -> list[int]:
    """Pids of the other processes whose command line holds ``text`` (what a test left behind)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if text in cmdline:
                pids.append(int(entry.name))
    return pids


def transitions(b=4, t=3, a=6, seed=0):
    """A valid ``transitions`` message of ``b`` random transitions (T = ``t``, ``a`` agents)."""
    import numpy as np

    from protocol import Message

    rng = np.random.default_rng(seed)

    def f32(*shape):
        return rng.normal(size=shape).astype(np.float32)

    obs = {"agents": f32(b, t, a, 5), "visible": rng.integers(0, 2, (b, t, a)).astype(np.uint8), "robot": f32(b, 8)}
    arrays = {
        **obs, **{f"next_{k}": v.copy() for k, v in obs.items()},
        "action": f32(b, 2), "reward": f32(b), "reward_components": f32(b, 5),
        "terminated": rng.integers(0, 2, b).astype(np.uint8), "truncated": np.zeros(b, np.uint8),
        "episode_id": np.arange(b, dtype=np.int64), "step": np.arange(b, dtype=np.int32),
        "policy_version": np.full(b, 3, dtype=np.int64),
    }
    return Message("transitions", {"actor_id": "actor-0", "seq": 7, "sent_at": 1.5}, arrays)


def rollout(steps: int, num_envs: int = 4, seed: int = 0, random_share: float = 0.5, env=None):
    """``steps`` steps of ``num_envs`` environments (default: 3 humans, T = 1) under ORCA with a ``random_share``
    of uniformly random actions, as the actors' per-step arrays (what the reward model's segments are cut from)."""
    import numpy as np

    from actors.episodes import EpisodeTracker
    from crowd_env.cases import CaseCounter
    from crowd_env.config import EnvConfig
    from crowd_env.orca_policy import OrcaPolicy
    from crowd_env.sim import CrowdSimBatch

    env = env or EnvConfig(num_humans=3, history_length=1)
    rng = np.random.default_rng(seed)
    sim = CrowdSimBatch(env, num_envs, cases=CaseCounter("train", 0, seed))
    obs = sim.reset()
    orca = OrcaPolicy(env)
    tracker = EpisodeTracker(num_envs)
    out = []
    for _ in range(steps):
        a = orca(obs)
        rand = rng.random(num_envs) < random_share
        a[rand] = rng.uniform(-1, 1, (int(rand.sum()), 2))
        result = sim.step(a)
        out.append(tracker.arrays(obs, a, result))
        obs = sim.obs
    return out


def trained_run(run_dir, env, encoder=None, reward="handcrafted") -> None:
    """A run folder as navistar train leaves it (config.json, checkpoints/last.pt), untrained weights; ``encoder``
    default: an MLP of width 16."""
    from learner.config import LearnerConfig
    from navistar.builders import agent_class
    from navistar.training import TrainConfig
    from networks.config import EncoderConfig, MlpConfig

    encoder = encoder or EncoderConfig(kind="mlp", mlp=MlpConfig(width=16))
    cfg = TrainConfig().replace(env=env, encoder=encoder,
                                learner=LearnerConfig(actor_hidden=(16,), critic_hidden=(16,)))
    cfg = cfg.with_overrides([f"reward.kind={reward}"])
    run_dir.mkdir(parents=True)
    cfg.save(run_dir / "config.json")
    agent_class(cfg.encoder)(cfg.env, cfg.encoder, cfg.learner).save_checkpoint(run_dir / "checkpoints" / "last.pt")
