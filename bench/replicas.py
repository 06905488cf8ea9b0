"""Data-parallel SAC replicas (learner/replicas.py): one learner's updates/s beside the same learner sharing every
update with k replica processes over Zenoh on this machine, in turns.

Usage: python bench/replicas.py [--preset quick] [--replicas 0 1 2] [--rounds 2] [--seconds 20] [--no-append]

The learner updates on batches sampled once from a replay filled by random actions (the same batches for every
variant); each replica is its own process (``navistar.runners``' replica main, a Zenoh peer of the learner on
loopback, security off: a benchmark on one machine). Per variant: updates/s over ``--seconds`` once every replica
holds the learner's state, the learner's wait for the replicas' gradients per update, shares missed. The
variants take turns ``--rounds`` times and each reports its best round (the host is shared). On a machine with
a core per process the ratio is what replicas buy; on this 2-core host they only share the learner's cores,
which the figures show as well. Rows go to docs/results/replicas.csv with the machine's reference figure.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from results import append_row, commit, reference_gflops  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "replicas.csv"
COLUMNS = ("date", "commit", "preset", "batch_size", "replicas", "round", "updates", "seconds", "updates_per_s",
           "ratio_vs_alone", "wait_ms_per_update", "shares_missed", "states_sent", "cpu_count", "load1",
           "reference_gflops")


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _agent(preset: str, seed: int):
    from navistar.builders import make_agent
    from navistar.training import TrainConfig

    cfg = TrainConfig.preset(preset)
    return cfg, make_agent(cfg.env, cfg.encoder, cfg.learner, seed)


def replica_main(args: argparse.Namespace) -> int:
    """One replica process: follow the learner at ``--endpoint`` until stopped."""
    import torch

    from learner.replicas import ReplicaFollower
    from protocol import Keys
    from runtime.node import Node
    from runtime.session import ZenohConfig

    torch.set_num_threads(1)
    _, agent = _agent(args.preset, seed=1)
    node = Node("replica", args.replica, Keys(args.run), ZenohConfig(connect=(args.endpoint,)))
    follower = ReplicaFollower(node, agent, timeout_s=30.0)
    follower.report(force=True)
    try:
        while not node.stop.is_set():
            follower.step(wait_s=0.2)
            follower.report()
    finally:
        node.close()
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--preset", default="quick", help="training preset whose agent is timed (default quick)")
    parser.add_argument("--replicas", type=int, nargs="+", default=[0, 1, 2], help="replica counts to compare")
    parser.add_argument("--rounds", type=int, default=2, help="turns each variant takes (best one reported)")
    parser.add_argument("--seconds", type=float, default=20.0, help="timing window per turn")
    parser.add_argument("--no-append", action="store_true", help="do not append to docs/results/replicas.csv")
    parser.add_argument("--replica", help=argparse.SUPPRESS)  # internal: run as one replica process
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--run", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.replica:
        return replica_main(args)
    if min(args.replicas) < 0 or args.rounds < 1 or args.seconds <= 0:
        parser.error("--replicas must be >= 0, --rounds >= 1, --seconds > 0")

    import datetime

    import torch
    from learner_speed import fill_buffer

    from learner.replicas import ReplicaLeader
    from protocol import Keys
    from runtime.node import Node
    from runtime.session import ZenohConfig

    torch.set_num_threads(1)
    reference = reference_gflops()
    cfg, agent = _agent(args.preset, seed=0)
    buffer = fill_buffer(cfg.env, 4096, cfg.learner.batch_size)
    batches = [buffer.sample() for _ in range(64)]
    endpoint, run = _free_endpoint(), f"bench-replicas-{os.getpid()}"
    node = Node("learner", "learner-0", Keys(run), ZenohConfig(listen=(endpoint,)))
    leader = ReplicaLeader(node, agent, timeout_s=30.0)
    print(f"machine reference: {reference:.1f} GFLOP/s; {args.preset}: batch {cfg.learner.batch_size}, "
          f"{os.cpu_count()} CPUs", flush=True)
    best: dict[int, dict] = {}
    rows = []
    try:
        for round_ in range(args.rounds):
            for k in args.replicas:
                procs = [subprocess.Popen([sys.executable, __file__, "--replica", f"replica-{i + 1}", "--endpoint",
                                           endpoint, "--run", run, "--preset", args.preset], cwd=ROOT,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for i in range(k)]
                try:
                    started = time.monotonic()
                    while len(leader.members) < k:  # until every replica holds the state and takes shares
                        agent.update(batches[agent.num_updates % len(batches)].clone())
                        if time.monotonic() - started > 180:
                            raise SystemExit(f"{k} replicas did not join within 180 s")
                    stats_before, updates_before = dict(leader.stats), agent.num_updates
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < args.seconds:
                        agent.update(batches[agent.num_updates % len(batches)].clone())
                    elapsed = time.monotonic() - t0
                finally:
                    for p in procs:
                        p.terminate()
                    for p in procs:
                        p.wait(timeout=30)
                    while leader.live:  # their tokens gone: the next variant starts without them
                        time.sleep(0.1)
                updates = agent.num_updates - updates_before
                row = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit(),
                       "preset": args.preset, "batch_size": cfg.learner.batch_size, "replicas": k, "round": round_,
                       "updates": updates, "seconds": round(elapsed, 2), "updates_per_s": updates / elapsed,
                       "wait_ms_per_update": 1000 * (leader.stats["replica_wait_s"] - stats_before["replica_wait_s"])
                       / max(updates, 1),
                       "shares_missed": leader.stats["replica_shares_missed"] - stats_before["replica_shares_missed"],
                       "states_sent": leader.stats["replica_states_sent"] - stats_before["replica_states_sent"],
                       "cpu_count": os.cpu_count(), "load1": round(os.getloadavg()[0], 2)}
                rows.append(row)
                print(f"  round {round_}, {k} replica(s): {row['updates_per_s']:.1f} updates/s, learner waits "
                      f"{row['wait_ms_per_update']:.1f} ms/update for gradients", flush=True)
                if k not in best or row["updates_per_s"] > best[k]["updates_per_s"]:
                    best[k] = row
    finally:
        leader.close()
        node.close()
    reference_after = reference_gflops()
    alone = best.get(0, {}).get("updates_per_s")
    print(f"\nreference {reference:.1f} GFLOP/s before, {reference_after:.1f} after")
    print(f"{'replicas':>8} {'updates/s':>10} {'vs alone':>9} {'wait ms/upd':>12} {'missed':>7}")
    for row in rows:
        row["ratio_vs_alone"] = round(row["updates_per_s"] / alone, 3) if alone else ""
    for k in args.replicas:
        row = best[k]
        ratio = f"{row['ratio_vs_alone']:.2f}" if alone else "-"
        print(f"{k:>8} {row['updates_per_s']:>10.1f} {ratio:>9} {row['wait_ms_per_update']:>12.1f} "
              f"{int(row['shares_missed']):>7}")
    if not args.no_append:
        for row in rows:
            row["reference_gflops"] = round(reference, 1)
            append_row(RESULTS, COLUMNS, row)
        print(f"appended {len(rows)} rows to {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
