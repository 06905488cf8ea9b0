"""PPO fed by 1, 2, 4 local actors: env steps/s, the learner's and the actors' CPU, and validation success.

Usage: python bench/ppo_actors.py [--actors 1 2 4] [--minutes 3] [--out /tmp/ppo_actors] [--no-append]

Each count trains the ``quick-ppo`` preset (STAR+PPO, handcrafted reward, CrowdNav scenario) through the local
cluster for ``--minutes`` with that many actor processes, one after another. From the run's own curves:
env steps/s over the run (final env steps / wall time of cluster_curve.csv's last row) and over its second
half (where start-up is over), the learner's and the actors' share of a core (means over the curve's rows),
PPO updates, and the first validation at or above 0.9 success (curve.csv; blank when the budget ends first).
The 1-minute load average before and after each run is recorded beside it: the host is shared.

Rows go to docs/results/ppo_actors.csv with the commit; ``docs/figures/ppo_actors.png`` plots env steps/s
against actors (the measured points of every row in the file for this budget, and 1 actor's rate times n).
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from results import append_row  # noqa: E402
from results import commit as checkout_commit  # noqa: E402

RESULTS = REPO / "docs" / "results" / "ppo_actors.csv"
FIGURE = REPO / "docs" / "figures" / "ppo_actors.png"
COLUMNS = ("commit", "actors", "minutes", "load1_before", "load1_after", "env_steps", "wall_s", "env_steps_per_s",
           "env_steps_per_s_second_half", "updates", "learner_cpu", "actors_cpu", "val_success_max",
           "env_steps_to_0.9", "wall_s_to_0.9")


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def measure(out: Path, actors: int, minutes: float) -> dict[str, object]:
    run_dir = out / f"actors-{actors}"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    argv = [sys.executable, "-m", "navistar.cli", "train", "--preset", "quick-ppo", "--actors", str(actors),
            "--minutes", str(minutes), "--run-dir", str(run_dir), "--no-progress", "--set", "test_episodes=0",
            "--set", "eval_interval=20000", "--set", "eval_episodes=50"]
    before = os.getloadavg()[0]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True)
    after = os.getloadavg()[0]
    if done.returncode != 0:
        sys.exit(f"{actors} actors: the run failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    curve = [r for r in _rows(run_dir / "cluster_curve.csv") if float(r["wall_time_s"]) > 0]
    last = curve[-1]
    wall, steps = float(last["wall_time_s"]), float(last["env_steps"])
    half = [r for r in curve if float(r["wall_time_s"]) >= wall / 2]
    first = half[0]
    rate_half = (steps - float(first["env_steps"])) / max(wall - float(first["wall_time_s"]), 1e-9)
    validation = [r for r in _rows(run_dir / "curve.csv") if r["val_success_rate"] != ""]
    reached = next((r for r in validation if float(r["val_success_rate"]) >= 0.9), None)

    def mean(column: str) -> float:
        values = [float(r[column]) for r in curve if r.get(column, "") not in ("", "nan")]
        return round(sum(values) / len(values), 3) if values else float("nan")

    return {"actors": actors, "minutes": minutes, "load1_before": round(before, 2), "load1_after": round(after, 2),
            "env_steps": int(steps), "wall_s": round(wall, 1), "env_steps_per_s": round(steps / wall, 1),
            "env_steps_per_s_second_half": round(rate_half, 1), "updates": int(float(last["updates"])),
            "learner_cpu": mean("learner_cpu"), "actors_cpu": mean("actors_cpu"),
            "val_success_max": max((float(r["val_success_rate"]) for r in validation), default=""),
            "env_steps_to_0.9": reached["env_steps"] if reached else "",
            "wall_s_to_0.9": reached["wall_time_s"] if reached else ""}


def plot(rows: list[dict[str, str]], minutes: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = [r for r in rows if float(r["minutes"]) == minutes]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    xs = [int(r["actors"]) for r in mine]
    ax.scatter(xs, [float(r["env_steps_per_s"]) for r in mine], label="env steps/s over the run")
    ax.scatter(xs, [float(r["env_steps_per_s_second_half"]) for r in mine], marker="x",
               label="env steps/s, second half")
    ones = [float(r["env_steps_per_s"]) for r in mine if r["actors"] == "1"]
    if ones:
        top = max(xs)
        ax.plot([1, top], [ones[-1], ones[-1] * top], "k--", lw=1, label="1 actor's rate x n")
    ax.set(xlabel="actor processes", ylabel="env steps/s", xticks=sorted(set(xs)),
           title=f"STAR+PPO (quick-ppo), {minutes:g}-min runs, 2-core shared host")
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(FIGURE, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4], help="actor counts, run in this order")
    parser.add_argument("--minutes", type=float, default=3.0, help="training budget of each run")
    parser.add_argument("--out", default="/tmp/ppo_actors", help="folder for the runs")
    parser.add_argument("--no-append", action="store_true", help="do not append to docs/results/ppo_actors.csv")
    args = parser.parse_args()
    commit = checkout_commit()
    measured = []
    for actors in args.actors:
        row = {"commit": commit, **measure(Path(args.out), actors, args.minutes)}
        measured.append(row)
        print(", ".join(f"{k} {v}" for k, v in row.items()), flush=True)
    if args.no_append:
        return
    for row in measured:
        append_row(RESULTS, COLUMNS, row)
    plot(_rows(RESULTS), args.minutes)


if __name__ == "__main__":
    main()
