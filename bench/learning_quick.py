"""Learning benchmark: the ``quick`` training preset for a wall-clock budget, against ORCA.

Usage: python bench/learning_quick.py [--minutes 30] [--run-dir DIR] [--seed 0] [--set key=value ...]

Trains ``TrainConfig.quick()`` (CrowdNav default scenario: 5 humans, circle
radius 4 m, FOV 360 deg) serially for ``--minutes`` of wall time, validating on
held-out "val" cases along the way, then evaluates the final policy on the
"test" cases and the ORCA robot on the same cases. Writes into the run folder:
``learning_curve.csv`` (time, env steps, updates, val success), ``learning_curve.png``
and ``learning_quick.json``, besides everything ``navistar.training.train`` writes.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without reinstalling

from crowd_env.orca_policy import OrcaPolicy
from navistar.evaluation import evaluate_policy
from navistar.training import TrainConfig, train

KEYS = ("success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_frequency", "social_score")


def read_curve(path: Path) -> list[dict[str, float]]:
    with open(path) as fh:
        return [{k: float(v) if v != "" else float("nan") for k, v in row.items()} for row in csv.DictReader(fh)]


def write_curve(
    rows: list[dict[str, float]], csv_path: Path, png_path: Path, title: str, orca_success: float | None = None
) -> None:
    with open(csv_path, "w") as fh:
        fh.write("time_s,env_steps,updates,val_success_rate\n")
        for r in rows:
            fh.write(f"{r['wall_time_s']:.1f},{int(r['env_steps'])},{int(r['updates'])},{r['val_success_rate']:.3f}\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["wall_time_s"] / 60 for r in rows], [r["val_success_rate"] for r in rows], marker="o", ms=3,
            label="SAC quick preset (val)")
    if orca_success is not None:
        ax.axhline(orca_success, color="gray", ls="--", lw=1, label="ORCA (test)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xlim(left=0)
    ax.set_xlabel("wall time (min)")
    ax.set_ylabel("validation success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    if rows:
        top = ax.secondary_xaxis("top", functions=(lambda m: m, lambda m: m))
        top.set_xticks([r["wall_time_s"] / 60 for r in rows[:: max(1, len(rows) // 5)]])
        top.set_xticklabels([f"{int(r['env_steps']) // 1000}k" for r in rows[:: max(1, len(rows) // 5)]],
                            fontsize=7)
        top.set_xlabel("env steps", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


def fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="training wall-clock budget (default 30)")
    parser.add_argument("--run-dir", help="run folder (default runs/learning_quick-<time>)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test-episodes", type=int, default=500, help="test cases for SAC and ORCA (default 500)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a TrainConfig field, e.g. --set learner.batch_size=128 (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")

    config = TrainConfig.quick(time_budget_s=args.minutes * 60, seed=args.seed, test_episodes=args.test_episodes,
                               total_env_steps=10_000_000).with_overrides(args.overrides)
    run_dir = Path(args.run_dir or f"runs/learning_quick-{time.strftime('%Y%m%d-%H%M%S')}")
    print(f"training the quick preset for {args.minutes:g} min into {run_dir}", flush=True)
    summary = train(config, run_dir, progress=not args.no_progress)
    orca = evaluate_policy(OrcaPolicy(config.env), config.env, episodes=args.test_episodes, stream="test",
                           num_envs=config.eval_num_envs, progress=not args.no_progress, name="ORCA")

    rows = read_curve(run_dir / "curve.csv")
    speed = summary["updates"] / max(summary["wall_time_s"], 1e-9)
    title = (f"quick preset: {summary['env_steps']:,} env steps, {summary['updates']:,} updates "
             f"in {summary['wall_time_s'] / 60:.1f} min ({speed:.0f} updates/s)")
    write_curve(rows, run_dir / "learning_curve.csv", run_dir / "learning_curve.png", title,
                orca_success=orca.metrics["success_rate"])

    print("\nlearning curve (validation, 100 val cases unless configured otherwise):")
    print(f"  {'min':>6} {'env steps':>10} {'updates':>9} {'val success':>11}")
    for r in rows:
        print(f"  {r['wall_time_s'] / 60:>6.1f} {int(r['env_steps']):>10,} {int(r['updates']):>9,} "
              f"{r['val_success_rate']:>11.3f}")
    print(f"\n{title}\n")
    print(summary["test_table"])
    print()
    print(orca.table())
    sac = summary["test"]
    print(f"\n  {'metric':<22} {'SAC (quick)':>12} {'ORCA':>8}")
    for key in KEYS:
        print(f"  {key:<22} {fmt(sac[key]):>12} {fmt(orca.metrics[key]):>8}")
    result = {"config": config.to_dict(), "summary": {k: v for k, v in summary.items() if k != "test_table"},
              "orca": orca.metrics, "curve": rows}
    (run_dir / "learning_quick.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {run_dir / 'learning_curve.png'}, {run_dir / 'learning_curve.csv'}, "
          f"{run_dir / 'learning_quick.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
