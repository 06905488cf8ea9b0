"""A Node takes SIGINT / SIGTERM to mean "stop" while it lives, and gives them back when it closes."""

from __future__ import annotations

import signal

import pytest

from protocol import Keys
from runtime.node import Node
from runtime.session import ZenohConfig
from tests.conftest import free_port


@pytest.mark.cluster
def test_a_closed_node_gives_the_signals_back():
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = Node("reward", "reward-0", Keys("signals"), ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    try:
        assert signal.getsignal(signal.SIGINT) != before[signal.SIGINT]
        signal.raise_signal(signal.SIGINT)  # while it lives: a stop request, not a KeyboardInterrupt
        assert node.stop.is_set()
    finally:
        node.close()
    assert {sig: signal.getsignal(sig) for sig in before} == before
