"""runtime/allocator.py: with glibc's thresholds set, large message buffers stop page-faulting in each time."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from runtime.allocator import tune_allocator

# Two real Zenoh sessions on loopback in one process: 300 kB frames, a fresh copy per message as an encoder hands
# them to Zenoh, copied out again on the receiving side as the roles do (payload.to_bytes()).
PROBE = textwrap.dedent("""
    import resource, socket, sys, time
    import zenoh
    from runtime.allocator import tune_allocator
    from runtime.session import ZenohConfig, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    if sys.argv[1] == "tuned":
        assert tune_allocator()
    if sys.argv[1] == "node":  # what every role process does
        from protocol import Keys
        from runtime.node import Node

        sender = Node("actor", "a0", Keys("probe"), ZenohConfig(listen=(endpoint,))).session
    else:
        sender = open_session(ZenohConfig(listen=(endpoint,)))
    receiver = open_session(ZenohConfig(mode="peer", connect=(endpoint,)))
    got = []
    receiver.declare_subscriber("probe/frames", lambda sample: got.append(len(sample.payload.to_bytes())))
    pub = sender.declare_publisher("probe/frames", congestion_control=zenoh.CongestionControl.BLOCK)
    payload = bytes(300_000)

    def send(n):
        start = len(got)
        for _ in range(n):
            pub.put(b"".join((payload, b"")))
        deadline = time.monotonic() + 60
        while len(got) < start + n and time.monotonic() < deadline:
            time.sleep(0.001)
        assert len(got) == start + n, "frames lost"

    time.sleep(0.5)
    send(50)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    send(300)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 300)
    sender.close()
    receiver.close()
""")


def _faults_per_message(setting: str) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE, setting], capture_output=True, text=True, check=True,
                         timeout=120)
    return float(out.stdout)


@pytest.mark.cluster
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_tuned_allocator_stops_page_faults_of_fresh_frames():
    if not tune_allocator():
        pytest.skip("not glibc: mallopt is missing or refused the thresholds")
    default, tuned, node = (_faults_per_message(setting) for setting in ("glibc", "tuned", "node"))
    # Seen here: about 114 minor faults per frame with glibc's defaults, 0.1-1.2 tuned.
    assert default > 20 and tuned * 10 < default and node * 10 < default, (default, tuned, node)


# A STAR learner's update at the paper scenario's size (10 humans, T=4, batch 128): its activations and
# gradients are fresh MB-sized tensors every update (the serial runner and every Node tune the allocator).
UPDATE_PROBE = textwrap.dedent("""
    import resource, sys
    import torch
    from tensordict import TensorDict
    from crowd_env.config import EnvConfig
    from learner import LearnerConfig, SacAgent
    from runtime.allocator import tune_allocator

    torch.set_num_threads(1)
    if sys.argv[1] == "tuned":
        assert tune_allocator()
    B, T, A = 128, 4, 11
    def obs():
        return {"agents": torch.randn(B, T, A, 5), "visible": torch.ones(B, T, A, dtype=torch.bool),
                "robot": torch.randn(B, 8)}
    batch = TensorDict({**obs(), "action": torch.rand(B, 2) - 0.5,
                        "next": {**obs(), "reward": torch.randn(B, 1), "done": torch.zeros(B, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(B, 1, dtype=torch.bool)}}, batch_size=[B])
    agent = SacAgent(EnvConfig(num_humans=A - 1, history_length=T), learner_config=LearnerConfig(batch_size=B))
    for _ in range(10):  # the heap grows over the first few updates
        agent.update(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        agent.update(batch)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_tuned_allocator_stops_page_faults_of_the_learner_update():
    if not tune_allocator():
        pytest.skip("not glibc: mallopt is missing or refused the thresholds")
    faults = {}
    for setting in ("glibc", "tuned"):
        out = subprocess.run([sys.executable, "-c", UPDATE_PROBE, setting], capture_output=True, text=True,
                             check=True, timeout=300)
        faults[setting] = float(out.stdout.splitlines()[-1])
    # Seen here after 10 updates: 23,000-31,000 minor faults per update with glibc's defaults (~125 MB faulted
    # in), 0.6-282 tuned (with a 128 MB trim threshold, 8,000-15,000 in some runs: runtime/allocator.py).
    assert faults["glibc"] > 5000 and faults["tuned"] * 10 < faults["glibc"], faults
