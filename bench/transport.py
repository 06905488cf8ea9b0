"""Transport: transitions/s from an actor process to a replay process, codec vs raw Zenoh, in one run.

A receiver subprocess subscribes on loopback; a sender process sends the same transition
batches (B transitions of the given scenario per message) six ways:

  raw zenoh      pre-built payloads of the same bytes, received and counted without decoding
  raw, copies    the same, but a fresh copy of the payload per message (what any encoder hands Zenoh)
  codec only     encode + decode with full validation in the sender, no Zenoh (the codec's own ceiling)
  codec, Python  the same on the codec's pure-Python path (no protocol/_fastcodec: what a machine without a
                 C compiler at install time runs)
  codec+zenoh    encoded per message, sent, received, decoded and fully validated (protocol.decode)
  codec+replay   as codec+zenoh, then inserted into a ReplayStore (the real replay path)

for each B of --batch, under each --allocator setting of both processes: ``tuned`` (what every role
sets, runtime/allocator.py) and ``glibc`` (glibc's defaults). Each (round, allocator) is a fresh
sender + receiver pair, rounds interleaved (the machine's speed drifts: compare figures of one run
only). It prints the best msgs/s, transitions/s and MB/s of each mode over the rounds, its ratio to
raw zenoh's best under the same allocator, and the median of the ratios within a round.

    python bench/transport.py [--batch 32,256] [--transitions 512000] [--rounds 3] [--humans 5]
                              [--allocator tuned,glibc]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh
from results import append_row, reference_gflops

from protocol import Message, codec, decode, encode
from protocol.messages import transitions_message
from runtime.allocator import tune_allocator
from runtime.session import ZenohConfig, open_session

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "transport.csv"
COLUMNS = ("date", "commit", "reference_gflops", "compiled_codec", "allocator", "batch", "mode", "msgs_per_s",
           "transitions_per_s", "vs_raw", "median_vs_raw", "rounds", "codec_us", "python_codec_us")
MODES = ("raw zenoh", "raw, copies", "codec only", "codec, Python", "codec+zenoh", "codec+replay")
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


def set_allocator(name: str) -> None:
    if name == "tuned" and not tune_allocator():
        raise SystemExit("--allocator tuned: mallopt refused, missing (not glibc) or NAVISTAR_MALLOC_DEFAULTS=1 is set")


def receiver(endpoint: str, allocator: str) -> None:
    """Count messages per key ``bench/<topic>/<tag>/<count>``; report ``<key>`` on bench/done after <count>."""
    import torch

    set_allocator(allocator)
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
    parser.add_argument("--transitions", type=int, default=512_000,
                        help="transitions per mode and round (default 512000; codec+replay sends a quarter)")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all modes (default 3)")
    parser.add_argument("--humans", type=int, default=5, help="humans in the scenario (default 5)")
    parser.add_argument("--history", type=int, default=4, help="observation history T (default 4)")
    parser.add_argument("--allocator", default="tuned,glibc",
                        help="malloc settings of both processes, comma-separated: tuned (runtime/allocator.py, what "
                             "the roles set), glibc (its defaults); default tuned,glibc")
    parser.add_argument("--no-results", action="store_true",
                        help="do not append the figures to docs/results/transport.csv")
    parser.add_argument("--one-round", help=argparse.SUPPRESS)  # a sender for one (round, allocator): JSON out
    parser.add_argument("--receiver", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.receiver:
        receiver(args.receiver, args.allocator)
        return
    if args.one_round is not None:
        print(json.dumps(one_round(args, int(args.one_round))))
        return
    batches = [int(b) for b in args.batch.split(",")]
    allocators = args.allocator.split(",")
    if not set(allocators) <= {"tuned", "glibc"}:
        parser.error(f"--allocator: {args.allocator!r}: each must be tuned or glibc")
    gflops = reference_gflops()  # the machine's speed, before the run loads it
    print(f"compiled codec: {'yes' if codec.compiled_path() else 'no (pure Python)'}; allocators: {allocators}; "
          f"machine reference {gflops:.1f} GFLOP/s")
    results: dict[str, list[dict]] = {name: [] for name in allocators}
    for round_ in range(args.rounds):
        for name in allocators:
            command = [sys.executable, __file__, "--one-round", str(round_), "--allocator", name, "--batch", args.batch,
                       "--transitions", str(args.transitions), "--humans", str(args.humans),
                       "--history", str(args.history)]
            done = subprocess.run(command, capture_output=True, text=True, check=False)
            if done.returncode:
                raise SystemExit(f"round {round_}, allocator {name} failed:\n{done.stderr[-3000:]}")
            results[name].append(json.loads(done.stdout.strip().splitlines()[-1]))
            print(f"round {round_ + 1}/{args.rounds}, allocator {name}: done", flush=True)
    rows = []
    for batch in batches:
        rows += report(batch, {name: [r[str(batch)] for r in rounds] for name, rounds in results.items()})
    if not args.no_results:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True, check=False).stdout.strip()
        for row in rows:
            append_row(RESULTS, COLUMNS, {"date": time.strftime("%Y-%m-%d %H:%M"), "commit": commit,
                                          "reference_gflops": round(gflops, 1), "compiled_codec": codec.compiled_path(),
                                          "rounds": args.rounds, **row})
        print(f"appended {len(rows)} rows to {RESULTS.relative_to(ROOT)}")


def report(batch: int, runs: dict[str, list[dict]]) -> list[dict]:
    """Tables of one B: per allocator, each mode's best over the rounds and its ratios to raw zenoh (the rows)."""
    rows = []
    first = next(iter(runs.values()))[0]
    every = [r for rounds in runs.values() for r in rounds]
    print(f"\nB={batch}: {first['bytes'] / 1024:.1f} KiB per message; encode + decode + validate "
          f"{min(r['codec_us'] for r in every):.1f} us compiled, {min(r['python_us'] for r in every):.1f} us "
          f"pure Python (the sender, best of 200-message loops)")
    for name, rounds in runs.items():
        rates = {mode: [r["rates"][mode] for r in rounds] for mode in MODES}
        raw = max(rates["raw zenoh"])
        print(f"allocator {name}:")
        print(f"  {'mode':<14} {'msgs/s':>9} {'transitions/s':>14} {'MB/s':>8} {'vs raw':>7} {'median of rounds':>17}")
        for mode, per_round in rates.items():
            best = max(per_round)
            median = statistics.median(r / q for r, q in zip(per_round, rates["raw zenoh"], strict=True))
            print(f"  {mode:<14} {best:>9.0f} {best * batch:>14.0f} {best * first['bytes'] / 1e6:>8.1f} "
                  f"{best / raw:>7.2f} {median:>17.2f}")
            rows.append({"allocator": name, "batch": batch, "mode": mode, "msgs_per_s": round(best),
                         "transitions_per_s": round(best * batch), "vs_raw": best / raw, "median_vs_raw": median,
                         "codec_us": min(r["codec_us"] for r in rounds),
                         "python_codec_us": min(r["python_us"] for r in rounds)})
    if {"tuned", "glibc"} <= runs.keys():
        def best(name: str, mode: str) -> float:
            return max(r["rates"][mode] for r in runs[name])

        line = ", ".join(f"{mode} {best('tuned', mode) / best('glibc', mode):.2f}x"
                         for mode in ("raw, copies", "codec+zenoh", "codec+replay"))
        print(f"tuned / glibc allocator (best msgs/s): {line}")
    return rows


def one_round(args: argparse.Namespace, round_: int) -> dict:
    """One round of every mode and batch size, this process and its receiver under ``args.allocator``."""
    set_allocator(args.allocator)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = open_session(ZenohConfig(listen=(endpoint,)))
    finished: dict[str, float] = {}
    ready: list[bool] = []
    session.declare_subscriber("bench/done", lambda s: finished.__setitem__(s.payload.to_bytes().decode(),
                                                                            time.perf_counter()))
    session.declare_subscriber("bench/ready", lambda s: ready.append(True))
    child = subprocess.Popen([sys.executable, __file__, "--receiver", endpoint, "--allocator", args.allocator],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not ready and time.monotonic() < deadline:
            time.sleep(0.05)
        if not ready:
            raise SystemExit("receiver did not come up")
        return {str(batch): run_batch(session, finished, batch, round_, args)
                for batch in (int(b) for b in args.batch.split(","))}
    finally:
        session.put("bench/stop", b"1")
        child.wait(timeout=10)
        session.close()


def _per_message(fn, count: int = 200) -> float:
    start = time.perf_counter()
    for _ in range(count):
        fn()
    return (time.perf_counter() - start) / count


def run_batch(session: zenoh.Session, finished: dict[str, float], batch: int, round_: int,
              args: argparse.Namespace) -> dict:
    """msgs/s of each mode for messages of ``batch`` transitions, and the codec's cost per message."""
    message = make_batch(batch, args.humans, args.history)
    payload = encode(message)
    compiled = codec.compiled_path()
    costs = {}
    for path in (True, False):
        if path and not compiled:
            continue
        codec.use_compiled_path(path)
        decode(encode(message), "transitions")
        costs[path] = _per_message(lambda: decode(encode(message), "transitions"))
    codec.use_compiled_path(compiled)
    rates: dict[str, float] = {}
    for mode in ("warm-up", *MODES):  # warm-up: raw zenoh, not counted (a fresh link's first messages are slow)
        count = max(50, args.transitions // batch // (4 if mode == "codec+replay" else 1))
        if mode in ("codec only", "codec, Python"):
            codec.use_compiled_path(compiled and mode == "codec only")
            start = time.perf_counter()
            for _ in range(count):
                decode(encode(message), "transitions")
            rates[mode] = count / (time.perf_counter() - start)
            codec.use_compiled_path(compiled)
            continue
        key = f"bench/{TOPICS.get(mode, 'raw')}/b{batch}r{round_}m{(*MODES, mode).index(mode)}/{count}"
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.2)
        start = time.perf_counter()
        for _ in range(count):
            # Encode every message in the codec modes: the sender's cost is part of the transport.
            if mode in ("raw zenoh", "warm-up"):
                pub.put(payload)
            elif mode == "raw, copies":
                pub.put(b"".join((payload, b"")))  # a new bytes object of the same content
            else:
                pub.put(encode(message))
        while key not in finished:
            if time.perf_counter() - start > 300:
                raise SystemExit(f"{mode}: receiver did not get all messages")
            time.sleep(0.0005)
        if mode != "warm-up":
            rates[mode] = count / (finished[key] - start)
        pub.undeclare()
    return {"bytes": len(payload), "rates": rates, "codec_us": costs.get(True, float("nan")) * 1e6,
            "python_us": costs[False] * 1e6}


if __name__ == "__main__":
    main()
