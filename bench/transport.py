"""Transport: transitions/s from an actor process to a replay process, codec vs raw Zenoh, in one run.

A receiver subprocess subscribes on loopback; this process publishes the same
transition batches (B transitions of the given scenario per message) three ways:

  raw zenoh      the encoded bytes, received and counted without decoding
  codec          received bytes decoded and fully validated (protocol.decode)
  codec+replay   decoded, validated and inserted into a ReplayStore (the real replay path)

and prints transitions/s and MB/s for each, with the ratio to raw.

    python bench/transport.py [--batch 32] [--messages 2000] [--humans 5]
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import time

import numpy as np
import zenoh

from protocol import Message, ZenohConfig, decode, encode, open_session
from protocol.messages import transitions_message

MODES = ("raw zenoh", "codec", "codec+replay")


def make_batch(batch: int, humans: int, history: int) -> Message:
    rng = np.random.default_rng(0)
    a = humans + 1

    def f32(*shape):
        return rng.normal(size=shape).astype(np.float32)

    arrays = {
        "agents": f32(batch, history, a, 5), "visible": np.ones((batch, history, a)), "robot": f32(batch, 8),
        "action": f32(batch, 2), "reward": f32(batch), "reward_components": f32(batch, 5),
        "next_agents": f32(batch, history, a, 5), "next_visible": np.ones((batch, history, a)),
        "next_robot": f32(batch, 8), "terminated": np.zeros(batch), "truncated": np.zeros(batch),
        "episode_id": np.arange(batch), "step": np.arange(batch), "policy_version": np.ones(batch),
    }
    return transitions_message("bench", 0, arrays)


def receiver(endpoint: str, expected: int) -> None:
    import torch

    from replay.store import ReplayConfig, ReplayStore

    torch.set_num_threads(1)  # as the replay service does
    session = open_session(ZenohConfig(mode="peer", connect=(endpoint,)))
    store = ReplayStore(ReplayConfig(capacity=200_000, min_size_to_sample=1))
    counts = dict.fromkeys(MODES, 0)
    done = session.declare_publisher("bench/done", congestion_control=zenoh.CongestionControl.BLOCK)

    def handler(mode: str):
        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if mode != "raw zenoh":
                message = decode(payload, "transitions")
                if mode == "codec+replay":
                    store.insert(message)
            counts[mode] += 1
            if counts[mode] == expected:
                done.put(mode.encode())
        return on_sample

    subs = [session.declare_subscriber(f"bench/{i}", handler(mode)) for i, mode in enumerate(MODES)]
    ready = session.declare_publisher("bench/ready")
    stop = session.declare_subscriber("bench/stop", lambda s: counts.__setitem__("stop", 1))
    while "stop" not in counts:
        ready.put(b"1")
        time.sleep(0.1)
    del subs, stop
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32, help="transitions per message (default 32)")
    parser.add_argument("--messages", type=int, default=2000, help="messages per mode (default 2000)")
    parser.add_argument("--humans", type=int, default=5, help="humans in the scenario (default 5)")
    parser.add_argument("--history", type=int, default=4, help="observation history T (default 4)")
    parser.add_argument("--receiver", help=argparse.SUPPRESS)
    parser.add_argument("--expected", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.receiver:
        receiver(args.receiver, args.expected)
        return

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = open_session(ZenohConfig(listen=(endpoint,)))
    finished: list[tuple[str, float]] = []
    ready: list[bool] = []
    session.declare_subscriber("bench/done", lambda s: finished.append((s.payload.to_bytes().decode(),
                                                                       time.perf_counter())))
    session.declare_subscriber("bench/ready", lambda s: ready.append(True))
    child = subprocess.Popen([sys.executable, __file__, "--receiver", endpoint, "--expected", str(args.messages)])
    try:
        deadline = time.monotonic() + 60
        while not ready and time.monotonic() < deadline:
            time.sleep(0.05)
        if not ready:
            raise SystemExit("receiver did not come up")
        message = make_batch(args.batch, args.humans, args.history)
        t0 = time.perf_counter()
        for _ in range(200):
            payload = encode(message)
        encode_s = (time.perf_counter() - t0) / 200
        t0 = time.perf_counter()
        for _ in range(200):
            decode(payload)
        decode_s = (time.perf_counter() - t0) / 200
        print(f"message: {args.batch} transitions, {len(payload) / 1024:.1f} KiB; "
              f"encode {encode_s * 1e6:.0f} us, decode+validate {decode_s * 1e6:.0f} us (this process)")
        results = {}
        for i, mode in enumerate(MODES):
            pub = session.declare_publisher(f"bench/{i}", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.3)
            start = time.perf_counter()
            for _ in range(args.messages):
                # Encode every message in every mode: the sender's cost is part of the transport.
                pub.put(encode(message) if mode != "raw zenoh" else payload)
            while not any(m == mode for m, _ in finished):
                if time.perf_counter() - start > 300:
                    raise SystemExit(f"{mode}: receiver did not get all messages")
                time.sleep(0.001)
            end = next(t for m, t in finished if m == mode)
            results[mode] = args.messages / (end - start)
        print(f"{'mode':<14} {'msgs/s':>9} {'transitions/s':>14} {'MB/s':>8} {'vs raw':>7}")
        for mode, rate in results.items():
            print(f"{mode:<14} {rate:>9.0f} {rate * args.batch:>14.0f} {rate * len(payload) / 1e6:>8.1f} "
                  f"{rate / results['raw zenoh']:>7.2f}")
    finally:
        session.put("bench/stop", b"1")
        child.wait(timeout=10)
        session.close()


if __name__ == "__main__":
    main()
