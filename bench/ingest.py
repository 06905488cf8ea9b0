"""Ingest at scale: N publishers of transitions into one replay service, until it saturates.

    python bench/ingest.py [--publishers 1,2,4,8,16] [--seconds 15] [--batch 32] [--humans 5]

A real replay service (``navistar replay``, its own process: Zenoh subscriber, codec with full
validation, memory-mapped store) on a loopback router in this process; for each N, N publisher
processes put the same pre-encoded ``transitions`` message (``--batch`` transitions of the quick
scenario) as fast as Zenoh lets them (CongestionControl.BLOCK, as actors do) for ``--seconds``, each
on its own ``transitions/<id>`` key, unpaced (real actors also follow the replay's pace signal).
Per N it prints transitions/s sent and stored, refused (the replay's rejection count), lost (sent -
stored - refused after a drain), the replay's CPU share and its RSS (peak), and the knee: the N beyond
which stored/s grows less than 10 %. Rows go to docs/results/ingest.csv with the machine's
reference figure and whether the codec ran compiled (NAVISTAR_PURE_PYTHON_CODEC=1: its pure-Python
path, in every process). On a 2-core machine the publishers take cores from the replay: the knee there is
the machine's, not the replay's alone. "Sent" counts the puts Zenoh accepted: a put with no route
(a publisher whose link to the router dropped) returns at once and counts as sent and lost.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from results import append_row, reference_gflops

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "ingest.csv"
COLUMNS = ("date", "commit", "reference_gflops", "compiled_codec", "publishers", "batch", "seconds", "sent_per_s",
           "stored_per_s", "refused", "lost", "replay_cpu", "replay_rss_mb")

PUBLISHER = """
import sys, time, zenoh
sys.path.insert(0, {bench!r})
from transport import make_batch
from protocol import Keys, encode
from protocol.messages import transitions_message
from runtime.session import ZenohConfig, open_session
endpoint, run, actor, batch, humans, seconds = sys.argv[1:7]
base = make_batch(int(batch), int(humans), 1)
payload = encode(transitions_message(actor, 0, base.arrays))
session = open_session(ZenohConfig(mode="client", connect=(endpoint,)))
pub = session.declare_publisher(Keys(run).transitions(actor), congestion_control=zenoh.CongestionControl.BLOCK)
time.sleep(1.0)  # the route to the replay is declared
sent, end = 0, time.monotonic() + float(seconds)
while time.monotonic() < end:
    pub.put(payload)
    sent += 1
print(sent, flush=True)
time.sleep(2.0)  # puts still in the send queue leave before the session closes (close would drop them)
session.close()
"""


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def main(argv: list[str] | None = None) -> int:
    import zenoh

    from navistar.training import TrainConfig
    from protocol import Keys, decode
    from runtime.session import ZenohConfig, open_session

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--publishers", default="1,2,4,8,16", help="comma-separated publisher counts")
    p.add_argument("--seconds", type=float, default=15.0, help="publishing time per count")
    p.add_argument("--batch", type=int, default=32, help="transitions per message (the quick preset sends 32)")
    p.add_argument("--humans", type=int, default=5)
    p.add_argument("--no-results", action="store_true", help=f"do not append to {RESULTS.relative_to(ROOT)}")
    args = p.parse_args(argv)
    counts = [int(n) for n in args.publishers.split(",")]
    from protocol import codec

    compiled = codec.compiled_path()  # the replay process inherits the setting (NAVISTAR_PURE_PYTHON_CODEC)
    gflops = reference_gflops()
    print(f"machine reference: {gflops:.1f} GFLOP/s (1 thread, 256x256 matmuls)", flush=True)

    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    router = open_session(ZenohConfig(mode="router", listen=(endpoint,)))
    status: dict[str, float] = {}
    lock = threading.Lock()

    def on_status(sample: zenoh.Sample) -> None:
        message = decode(sample.payload.to_bytes(), "status")
        with lock:
            status.update(message.meta["stats"])
            status["_at"] = time.monotonic()

    run = "ingest"
    sub = router.declare_subscriber(Keys(run).status("replay", "*"), on_status)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / run
        cfg = TrainConfig.quick().with_overrides([f"env.num_humans={args.humans}", "cluster.security=off"])
        cfg.save(run_dir / "config.json")
        replay = subprocess.Popen([sys.executable, "-m", "navistar.cli", "replay", "--connect", endpoint,
                                   "--run-dir", str(run_dir), "--run-id", run], cwd=ROOT,
                                  stdout=open(run_dir / "replay.log", "w"), stderr=subprocess.STDOUT)  # noqa: SIM115
        try:
            deadline = time.monotonic() + 120
            while "inserts" not in status and time.monotonic() < deadline:
                time.sleep(0.2)
            if "inserts" not in status:
                raise SystemExit(f"the replay did not report; see {run_dir / 'replay.log'}")
            for n in counts:
                with lock:
                    before = status.get("inserts", 0.0), status.get("rejected", 0.0)
                procs = [subprocess.Popen([sys.executable, "-c", PUBLISHER.format(bench=str(ROOT / "bench")),
                                           endpoint, run, f"pub-{n}-{i}", str(args.batch), str(args.humans),
                                           str(args.seconds)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
                         for i in range(n)]
                peak, cpu = 0.0, []
                while any(pr.poll() is None for pr in procs):
                    peak = max(peak, rss_mb(replay.pid))
                    with lock:
                        if "cpu_share" in status:
                            cpu.append(status["cpu_share"])
                    time.sleep(0.5)
                sent = sum(int(pr.stdout.read().strip() or 0) for pr in procs) * args.batch
                # Drain: what is still queued arrives; done when the replay's count has not moved for 3 s.
                last, still_since, give_up = -1.0, time.monotonic(), time.monotonic() + 60
                while time.monotonic() < give_up:
                    with lock:
                        now_inserts = status.get("inserts", 0.0)
                    if now_inserts != last:
                        last, still_since = now_inserts, time.monotonic()
                    elif time.monotonic() - still_since >= 3.0:
                        break
                    time.sleep(0.25)
                with lock:
                    stored = status.get("inserts", 0.0) - before[0]
                    refused = status.get("rejected", 0.0) - before[1]
                row = {"publishers": n, "batch": args.batch, "seconds": args.seconds,
                       "sent_per_s": sent / args.seconds, "stored_per_s": stored / args.seconds,
                       "refused": refused, "lost": max(sent - stored - refused * args.batch, 0.0),
                       "replay_cpu": sum(cpu) / len(cpu) if cpu else 0.0, "replay_rss_mb": peak}
                rows.append(row)
                print(f"{n:3d} publishers: sent {row['sent_per_s']:>9,.0f}/s, stored {row['stored_per_s']:>9,.0f}/s, "
                      f"refused {refused:.0f}, lost {row['lost']:.0f}, replay cpu {row['replay_cpu']:.2f}, "
                      f"rss {peak:.0f} MB", flush=True)
        finally:
            replay.terminate()
            replay.wait(timeout=30)
            sub.undeclare()
            router.close()
    knee = next((rows[i]["publishers"] for i in range(len(rows) - 1)
                 if rows[i + 1]["stored_per_s"] < 1.1 * rows[i]["stored_per_s"]), rows[-1]["publishers"])
    best = max(rows, key=lambda r: r["stored_per_s"])
    print(f"\nknee: beyond {knee} publishers stored/s grows < 10 %; best {best['stored_per_s']:,.0f} transitions/s "
          f"with {best['publishers']} (reference {gflops:.1f} GFLOP/s)")
    if not args.no_results:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
        for row in rows:
            append_row(RESULTS, COLUMNS, {"date": time.strftime("%Y-%m-%d %H:%M"), "commit": commit,
                                          "reference_gflops": round(gflops, 1), "compiled_codec": compiled, **row})
        print(f"appended {len(rows)} rows to {RESULTS.relative_to(ROOT)}")
    print(json.dumps({"knee_publishers": knee, "best_stored_per_s": best["stored_per_s"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
