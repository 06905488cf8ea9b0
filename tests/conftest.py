"""Shared fixtures: loopback Zenoh endpoints on free ports (scouting is always off)."""

from __future__ import annotations

import socket

import pytest

from runtime.session import ZenohConfig


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zenoh_pair():
    """(listener config, connector config) for two peers on a fresh loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return ZenohConfig(listen=(endpoint,)), ZenohConfig(connect=(endpoint,))
