"""Transport: transitions/s from an actor process to a replay process, codec vs raw Zenoh, in one run.

A receiver subprocess subscribes on loopback; this process sends the same transition
batches (B transitions of the given scenario per message) four ways:

  raw zenoh      pre-built payloads of the same bytes, received and counted without decoding
  raw, copies    the same, but a fresh copy of the payload per message (what any encoder hands Zenoh)
  codec only     encode + decode with full validation in this process, no Zenoh (the codec's own ceiling)
  codec+zenoh    encoded per message, sent, received, decoded and fully validated (protocol.decode)
  codec+replay   as codec+zenoh, then inserted into a ReplayStore (the real replay path)

for each B of --batch, in --rounds interleaved rounds (the machine's speed drifts: compare
figures of one run only). It prints the best transitions/s and MB/s of each mode over the
rounds, with its ratio to raw zenoh's best, and the median of the ratios within a round.

    python bench/transport.py [--batch 32,256] [--transitions 128000] [--rounds 3] [--humans 5]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import time

import numpy as np
import zenoh

from protocol import Message, decode, encode
from protocol.messages import transitions_message
from runtime.session import ZenohConfig, open_session

MODES = ("raw zenoh", "raw, copies", "codec only", "codec+zenoh", "codec+replay")
# modes that go through Zenoh: the receiver's work per topic
TOPICS = {"raw zenoh": "raw", "raw, copies": "raw", "codec+zenoh": "codec", "codec+replay": "replay"}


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


def receiver(endpoint: str) -> None:
    """Count messages per key ``bench/<topic>/<tag>/<count>``; report ``<key>`` on bench/done after <count>."""
    import torch

    from replay.store import ReplayConfig, ReplayStore

    torch.set_num_threads(1)  # as the replay service does
    session = open_session(ZenohConfig(mode="peer", connect=(endpoint,)))
    store = ReplayStore(ReplayConfig(capacity=200_000, min_size_to_sample=1))
    counts: dict[str, int] = {}
    done = session.declare_publisher("bench/done", congestion_control=zenoh.CongestionControl.BLOCK)

    def handler(topic: str):
        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if topic != "raw":
                message = decode(payload, "transitions")
                if topic == "replay":
                    store.insert(message)
            key = str(sample.key_expr)
            counts[key] = counts.get(key, 0) + 1
            if counts[key] == int(key.rsplit("/", 1)[1]):
                done.put(key.encode())
        return on_sample

    subs = [session.declare_subscriber(f"bench/{topic}/**", handler(topic)) for topic in TOPICS.values()]
    ready = session.declare_publisher("bench/ready")
    stop = session.declare_subscriber("bench/stop", lambda s: counts.__setitem__("stop", 1))
    while "stop" not in counts:
        ready.put(b"1")
        time.sleep(0.1)
    del subs, stop
    session.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", default="32,256", help="transitions per message, comma-separated (32,256)")
    parser.add_argument("--transitions", type=int, default=128_000,
                        help="transitions per mode and round (default 128000; codec+replay sends a quarter)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all modes (default 3)")
    parser.add_argument("--humans", type=int, default=5, help="humans in the scenario (default 5)")
    parser.add_argument("--history", type=int, default=4, help="observation history T (default 4)")
    parser.add_argument("--receiver", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.receiver:
        receiver(args.receiver)
        return

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = open_session(ZenohConfig(listen=(endpoint,)))
    finished: dict[str, float] = {}
    ready: list[bool] = []
    session.declare_subscriber("bench/done", lambda s: finished.__setitem__(s.payload.to_bytes().decode(),
                                                                            time.perf_counter()))
    session.declare_subscriber("bench/ready", lambda s: ready.append(True))
    child = subprocess.Popen([sys.executable, __file__, "--receiver", endpoint])
    try:
        deadline = time.monotonic() + 60
        while not ready and time.monotonic() < deadline:
            time.sleep(0.05)
        if not ready:
            raise SystemExit("receiver did not come up")
        for batch in (int(b) for b in args.batch.split(",")):
            run_batch(session, finished, batch, args)
    finally:
        session.put("bench/stop", b"1")
        child.wait(timeout=10)
        session.close()


def run_batch(session: zenoh.Session, finished: dict[str, float], batch: int, args: argparse.Namespace) -> None:
    message = make_batch(batch, args.humans, args.history)
    payload = encode(message)
    decode(payload, "transitions")
    timings = {}
    for name, fn in (("encode", lambda: encode(message)), ("decode+validate", lambda: decode(payload))):
        t0 = time.perf_counter()
        for _ in range(200):
            fn()
        timings[name] = (time.perf_counter() - t0) / 200
    print(f"\nB={batch}: {len(payload) / 1024:.1f} KiB per message; encode {timings['encode'] * 1e6:.0f} us, "
          f"decode+validate {timings['decode+validate'] * 1e6:.0f} us (this process, 200 each)")
    rates: dict[str, list[float]] = {mode: [] for mode in MODES}  # messages/s per round
    for round_ in range(args.rounds):
        for mode in MODES:
            count = max(50, args.transitions // batch // (4 if mode == "codec+replay" else 1))
            if mode == "codec only":
                start = time.perf_counter()
                for _ in range(count):
                    decode(encode(message), "transitions")
                rates[mode].append(count / (time.perf_counter() - start))
                continue
            key = f"bench/{TOPICS[mode]}/b{batch}r{round_}m{MODES.index(mode)}/{count}"
            pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.2)
            start = time.perf_counter()
            for _ in range(count):
                # Encode every message in the codec modes: the sender's cost is part of the transport.
                if mode == "raw zenoh":
                    pub.put(payload)
                elif mode == "raw, copies":
                    pub.put(b"".join((payload, b"")))  # a new bytes object of the same content
                else:
                    pub.put(encode(message))
            while key not in finished:
                if time.perf_counter() - start > 300:
                    raise SystemExit(f"{mode}: receiver did not get all messages")
                time.sleep(0.0005)
            rates[mode].append(count / (finished[key] - start))
            pub.undeclare()
    raw = max(rates["raw zenoh"])
    print(f"{'mode':<13} {'msgs/s':>9} {'transitions/s':>14} {'MB/s':>8} {'vs raw':>7} {'median of rounds':>17}")
    for mode, per_round in rates.items():
        best = max(per_round)
        median = statistics.median(r / q for r, q in zip(per_round, rates["raw zenoh"], strict=True))
        print(f"{mode:<13} {best:>9.0f} {best * batch:>14.0f} {best * len(payload) / 1e6:>8.1f} {best / raw:>7.2f} "
              f"{median:>17.2f}")


if __name__ == "__main__":
    main()
