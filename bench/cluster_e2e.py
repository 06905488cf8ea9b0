"""End to end: what distribution costs, and how busy the learner is, measured side by side in one run.

1. Collection only (no learner), for k = 1 and 2 actor processes:
     no transport   k processes, each an ActorWorker whose experience goes nowhere
     into replay    k ``navistar actor`` processes streaming to a ``navistar replay`` process
                    through the supervisor's Zenoh router (inserts counted by the replay service)
   Both use the same environments and the same (warm-up ORCA) policy.
2. Full cluster (replay + learner + k actors, the chosen training preset) for a fixed time:
   learner updates/s, the fraction of learner wall time spent waiting for a batch,
   env steps/s, policy lag, and the cores each role uses in steady state (its status reports).

    python bench/cluster_e2e.py [--seconds 30] [--preset quick] [--set reward.kind=handcrafted] [--skip-collection]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from navistar.training import TrainConfig


class _NullSink:
    def add(self, message) -> None:
        pass


class _NoWeights:
    def latest(self):
        return None


def null_actor(config_path: str, seconds: float, index: int) -> None:
    import torch

    from actors.policy import NetworkPolicy
    from actors.worker import ActorWorker
    from navistar.cluster import actor_config

    torch.set_num_threads(1)
    cfg = TrainConfig.load(config_path)
    worker = ActorWorker(f"null-{index}", cfg.env, actor_config(cfg),
                         NetworkPolicy(cfg.env, cfg.encoder, cfg.learner.actor_hidden), _NullSink(), _NoWeights(),
                         seed=index)
    for _ in range(20):
        worker.step()  # warm up
    start, steps = time.perf_counter(), worker.env_steps
    while time.perf_counter() - start < seconds:
        worker.step()
    print(f"{(worker.env_steps - steps) / (time.perf_counter() - start):.1f}", flush=True)


def collection_without_transport(cfg_path: Path, k: int, seconds: float) -> float:
    procs = [subprocess.Popen([sys.executable, __file__, "--null-actor", str(cfg_path), str(seconds), str(i)],
                              stdout=subprocess.PIPE, text=True) for i in range(k)]
    return sum(float(p.communicate()[0].strip().splitlines()[-1]) for p in procs)


def collection_into_replay(cfg: TrainConfig, run_dir: Path, k: int, seconds: float) -> float:
    from deploy.supervisor import RoleProcess, Supervisor, role_argv
    from navistar.cluster import resolve_listen
    from protocol import Keys

    run_dir.mkdir(parents=True, exist_ok=True)
    cfg.save(run_dir / "config.json")
    endpoint = resolve_listen("tcp/127.0.0.1:0")
    common = ["--connect", endpoint, "--run-dir", str(run_dir), "--run-id", "bench"]
    procs = [RoleProcess("replay", "replay-0", role_argv("replay", *common), False, run_dir / "replay.log")]
    procs += [RoleProcess("actor", f"actor-{i}", role_argv("actor", *common, "--id", f"actor-{i}"), False,
                          run_dir / f"actor-{i}.log") for i in range(k)]
    sup = Supervisor(Keys("bench"), endpoint, procs, progress=False)
    measured: list[float] = []

    def measure() -> None:
        def inserts() -> float:
            return next((s.get("inserts", 0.0) for name, s in sup._all_status() if name.startswith("replay/")), 0.0)

        while inserts() < 500 and not sup.stop_requested.is_set():  # everyone up and streaming
            time.sleep(0.2)
        first, t0 = inserts(), time.perf_counter()
        time.sleep(seconds)
        measured.append((inserts() - first) / (time.perf_counter() - t0))
        sup.stop_requested.set()

    threading.Thread(target=measure, daemon=True).start()
    sup.run(done_role="none")
    return measured[0] if measured else float("nan")


CPU_COLUMNS = ("learner_cpu", "replay_cpu", "actors_cpu", "reward_model_cpu", "sources_cpu")


def full_cluster(cfg: TrainConfig, run_dir: Path, k: int, seconds: float) -> dict[str, float]:
    """The supervisor's last summary, with each role's cores averaged over the second half of the run."""
    import csv

    from navistar.cluster import launch

    cfg = cfg.replace(time_budget_s=seconds, test_episodes=0).with_overrides([f"cluster.num_actors={k}"])
    _, summary = launch(cfg, run_dir, run_id=f"e2e{k}", progress=False)
    with open(run_dir / "cluster_curve.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if float(r["wall_time_s"]) >= seconds / 2]  # steady state
    for column in CPU_COLUMNS:
        values = [float(r[column]) for r in rows if r.get(column) not in (None, "", "nan")]
        summary[column] = sum(values) / len(values) if values else float("nan")
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0, help="measurement window per case (default 30)")
    parser.add_argument("--preset", default="quick", help="training preset (default quick)")
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2], help="actor counts (default 1 2)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. --set reward.kind=handcrafted (repeatable)")
    parser.add_argument("--skip-collection", action="store_true", help="only the full-cluster table")
    parser.add_argument("--null-actor", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.null_actor:
        null_actor(args.null_actor[0], float(args.null_actor[1]), int(args.null_actor[2]))
        return

    base = TrainConfig.preset(args.preset).with_overrides(args.overrides)
    # Collection only: no learner, so lift the replay's insert pacing.
    collect_cfg = base.with_overrides(["cluster.error_buffer_batches=1e12"])
    root = Path(tempfile.mkdtemp(prefix="navistar-e2e-"))
    collect_cfg.save(root / "collect.json")
    print(f"preset {args.preset}: {base.num_envs} envs per actor, {base.env.num_humans} humans; "
          f"{args.seconds:.0f} s windows; folders under {root}")
    print(f"{'actors':>6} {'no transport':>14} {'into replay':>12} {'ratio':>6}   (env steps/s)")
    for k in [] if args.skip_collection else args.actors:
        plain = collection_without_transport(root / "collect.json", k, args.seconds)
        streamed = collection_into_replay(collect_cfg, root / f"collect{k}", k, args.seconds)
        print(f"{k:>6} {plain:>14.0f} {streamed:>12.0f} {streamed / plain:>6.2f}", flush=True)
    print(f"\nfull cluster, reward {base.reward.kind}; cores per role (mean over the second half of the window)")
    print(f"{'actors':>6} {'updates/s':>10} {'learner wait':>13} {'env steps/s':>12} {'policy lag':>11}  "
          + " ".join(f"{c.removesuffix('_cpu'):>12}" for c in CPU_COLUMNS))
    for k in args.actors:
        s = full_cluster(base, root / f"full{k}", k, args.seconds)
        print(f"{k:>6} {s['updates_per_s']:>10.1f} {s['learner_wait']:>12.1%} {s['env_steps_per_s']:>12.0f} "
              f"{s['policy_lag']:>11.1f}  " + " ".join(f"{s[c]:>12.2f}" for c in CPU_COLUMNS), flush=True)


if __name__ == "__main__":
    main()
