"""Benchmark cells on a local pool: 4 trained cells on 2 workers beside the same 4 one after another.

Usage: python bench/sweep_speed.py [--out /tmp/sweep_speed] [--env-steps 4000] [--episodes 20]
                                   [--order 2,1] [--serial] [--no-append]

Each cell is ``navistar benchmark``'s: MLP+SAC (handcrafted reward; the ``mlp-handcrafted`` method on the
quick preset) trained through the local cluster (``--serial``: in one process, as the Table I study trains its
cells) in the paper's fov90 setting, seeds 0-3, then evaluated on
``--episodes`` test cases; every sweep also holds its ORCA cell (a few seconds). The cells' work is fixed
(``total_env_steps``; the 10-minute budget is only a cap), so the wall time of the sweep is what changes with
the workers, and each run's updates/s (its own cluster_curve.csv: updates over its wall time) says what the
sharing costs each run. The sweeps run in ``--order``; the 1-minute load average before and after each is
recorded with it, since the host is shared.

Rows go to docs/results/sweep_speed.csv (one per cell and sweep) with the commit, the placement and the machine's
reference figure (measured once, before the sweeps).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from results import append_row, reference_gflops  # noqa: E402
from results import commit as checkout_commit  # noqa: E402

RESULTS = REPO / "docs" / "results" / "sweep_speed.csv"
COLUMNS = ("commit", "workers", "sweep_wall_s", "load1_before", "load1_after", "cell", "updates", "env_steps",
           "train_s", "updates_per_s", "placement", "reference_gflops")


def sweep(out: Path, workers: int, env_steps: int, episodes: int, serial: bool) -> tuple[float, float, float]:
    if out.exists():
        shutil.rmtree(out)
    argv = [sys.executable, "-m", "navistar.cli", "benchmark", "--out", str(out), "--settings", "fov90",
            "--train", "mlp-handcrafted", "--seeds", "0", "1", "2", "3", "--minutes", "10",
            "--set", f"total_env_steps={env_steps}", "--episodes", str(episodes), "--workers", str(workers),
            "--no-progress", *(["--serial"] if serial else [])]
    load_before = os.getloadavg()[0]
    started = time.monotonic()
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - started
    if done.returncode != 0:
        sys.exit(f"sweep with {workers} workers failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return wall, load_before, os.getloadavg()[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="/tmp/sweep_speed", help="folder for the two sweeps")
    parser.add_argument("--env-steps", type=int, default=4000, help="env steps per trained cell")
    parser.add_argument("--episodes", type=int, default=20, help="test cases per cell")
    parser.add_argument("--order", default="2,1", help="workers of each sweep, in the order run")
    parser.add_argument("--serial", action="store_true",
                        help="train each cell in one process (navistar train --serial) instead of a local cluster")
    parser.add_argument("--no-append", action="store_true", help="do not append to docs/results/sweep_speed.csv")
    args = parser.parse_args()
    commit = checkout_commit()
    placement = "serial" if args.serial else "local cluster"
    reference = round(reference_gflops(), 1)
    print(f"machine reference: {reference} GFLOP/s; cells: {placement}", flush=True)
    rows, walls = [], {}
    for workers in (int(w) for w in args.order.split(",")):
        out = Path(args.out) / f"workers{workers}"
        wall, before, after = sweep(out, workers, args.env_steps, args.episodes, args.serial)
        walls[workers] = wall
        print(f"{workers} worker(s): {wall:.0f} s (load {before:.1f} -> {after:.1f})", flush=True)
        with open(out / "table1_runs.csv", newline="") as fh:
            for cell in csv.DictReader(fh):
                if cell["seed"] == "":
                    continue  # the ORCA cell trains nothing
                rows.append({"commit": commit, "workers": workers, "sweep_wall_s": round(wall, 1),
                             "load1_before": round(before, 2), "load1_after": round(after, 2), "cell": cell["cell"],
                             **{k: cell[k] for k in ("updates", "env_steps", "train_s", "updates_per_s")},
                             "placement": placement, "reference_gflops": reference})
                print(f"  {cell['cell']}: {cell['updates']} updates in {cell['train_s']} s, "
                      f"{cell['updates_per_s']} updates/s", flush=True)
    if 1 in walls and 2 in walls:
        print(f"wall time, 2 workers / 1: {walls[2] / walls[1]:.2f}")
    if not args.no_append:
        for row in rows:
            append_row(RESULTS, COLUMNS, row)


if __name__ == "__main__":
    main()
