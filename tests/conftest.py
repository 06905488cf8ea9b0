"""Shared fixtures: loopback Zenoh endpoints on free ports (scouting is always off)."""

from __future__ import annotations

import os
import signal
import socket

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
