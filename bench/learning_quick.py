"""Learning benchmark: a quick training preset for a wall-clock budget, against ORCA on the same test cases.

Usage: python bench/learning_quick.py [--encoder mlp|star|sarl|cadrl|star-ppo] [--minutes 30] [--seed 0 ...] [--serial]
                                      [--out DIR] [--set key=value ...]

``--encoder star`` trains the ``quick`` preset (the STAR encoder at CPU sizes), ``--encoder mlp``
the ``quick-mlp`` preset (MLP encoder, the ablation), ``--encoder sarl`` / ``cadrl`` the value-network
baselines (``quick-sarl`` / ``quick-cadrl``, docs/baselines.md), ``--encoder star-ppo`` the STAR+PPO baseline
(``quick-ppo``; with ``--set encoder.kind=srnn``, DSRNN's SRNN+PPO); all on the CrowdNav default scenario (5 humans,
circle radius 4 m, FOV 360 deg). By default each run goes through the local cluster (``navistar
train``: replay, learner and 2 actor processes over Zenoh), which ends with the 500-case test
evaluation; ``--serial`` trains in one process instead (``navistar.training.train``). The ORCA
robot is evaluated on the same test cases.

Before training, the bench times a fixed one-thread workload (``reference_gflops``: a 256x256 matmul
chain) so that runs on a faster or busier machine can be compared. Every run appends one row to
``docs/results/learning_quick.csv`` (seed, encoder, placement, budget, updates, env steps, test
success / collision / timeout, social score, ORCA's) so seeds accumulate across sessions; the run
folder receives ``learning_curve.png`` (training success of the newest episodes vs time, and the
test results) and ``learning_quick.json``. Training uses the handcrafted reward (the encoder's
bench; ``bench/reward_e2e.py`` compares the learned one).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
import warnings
from pathlib import Path

from results import append_row, reference_gflops

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without reinstalling

KEYS = ("success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_frequency", "social_score")
PRESET_OF = {"mlp": "quick-mlp", "star": "quick", "sarl": "quick-sarl", "cadrl": "quick-cadrl",
             "star-ppo": "quick-ppo"}
RESULTS = ROOT / "docs" / "results" / "learning_quick.csv"
RESULT_COLUMNS = ("date", "encoder", "preset", "placement", "seed", "minutes", "overrides", "reference_gflops",
                  "updates", "env_steps", "updates_per_s", "success_rate", "collision_rate", "timeout_rate",
                  "nav_time", "social_score", "orca_success_rate", "orca_social_score")


def read_csv(path: Path) -> list[dict[str, float]]:
    with open(path) as fh:
        return [{k: float(v) if v not in ("", "nan") else float("nan") for k, v in row.items()}
                for row in csv.DictReader(fh)]


def train_cluster(preset: str, args: argparse.Namespace, seed: int, run_dir: Path) -> dict:
    """``navistar train`` through the local cluster; its curve and test.json."""
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--preset", preset, "--minutes", str(args.minutes),
           "--run-dir", str(run_dir), "--no-progress", "--set", f"seed={seed}",
           "--set", f"test_episodes={args.test_episodes}"]
    for override in args.overrides:
        cmd += ["--set", override]
    print(f"[{time.strftime('%H:%M:%S')}] {' '.join(cmd[2:])}", flush=True)
    code = subprocess.call(cmd, cwd=ROOT)
    if code != 0:
        raise SystemExit(f"learning_quick: navistar train exited with code {code}; see {run_dir / 'logs'}")
    test = json.loads((run_dir / "test.json").read_text())
    curve = [r for r in read_csv(run_dir / "cluster_curve.csv") if r["env_steps"] > 0]
    last = curve[-1] if curve else {}
    return {"test": {k: test[k] for k in KEYS}, "updates": last.get("updates", 0.0),
            "env_steps": last.get("env_steps", 0.0), "wall_s": last.get("wall_time_s", 0.0),
            "curve": [{"minutes": r["wall_time_s"] / 60, "success": r["success_rate"], "env_steps": r["env_steps"],
                       "updates": r["updates"]} for r in curve], "curve_kind": "training episodes (newest 200)"}


def train_serial(preset: str, args: argparse.Namespace, seed: int, run_dir: Path) -> dict:
    from navistar.runners.serial import train
    from navistar.training import TrainConfig

    config = TrainConfig.preset(preset, time_budget_s=args.minutes * 60, seed=seed, test_episodes=args.test_episodes,
                                total_env_steps=10_000_000).with_overrides(args.overrides)
    summary = train(config, run_dir, progress=not args.no_progress)
    rows = read_csv(run_dir / "curve.csv")
    return {"test": {k: summary["test"][k] for k in KEYS}, "updates": summary["updates"],
            "env_steps": summary["env_steps"], "wall_s": summary["wall_time_s"],
            "curve": [{"minutes": r["wall_time_s"] / 60, "success": r["val_success_rate"],
                       "env_steps": r["env_steps"], "updates": r["updates"]} for r in rows],
            "curve_kind": "validation (val cases)"}


def plot(result: dict, orca: dict, png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    curve = result["curve"]
    ax.plot([r["minutes"] for r in curve], [r["success"] for r in curve], lw=1.2,
            label=f"{result['encoder']}: {result['curve_kind']}")
    ax.axhline(result["test"]["success_rate"], color="C0", ls="--", lw=1,
               label=f"{result['encoder']}: test {result['test']['success_rate']:.3f}")
    ax.axhline(orca["success_rate"], color="gray", ls=":", lw=1, label=f"ORCA: test {orca['success_rate']:.3f}")
    ax.set(xlabel="wall time (min)", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def append_result(row: dict) -> None:
    append_row(RESULTS, RESULT_COLUMNS, row)


def fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[4:]))
    parser.add_argument("--encoder", choices=sorted(PRESET_OF), default="star",
                        help="star: the quick preset (default); mlp: the quick-mlp preset (ablation); sarl / cadrl: "
                             "the quick-sarl / quick-cadrl presets (CrowdNav's value-network baselines)")
    parser.add_argument("--minutes", type=float, default=30.0, help="training wall-clock budget per run (default 30)")
    parser.add_argument("--seed", type=int, nargs="+", default=[0], help="run seeds, one run each (default 0)")
    parser.add_argument("--serial", action="store_true", help="train in one process instead of the local cluster")
    parser.add_argument("--out", help="parent folder of the run folders (default runs/learning_quick-<time>)")
    parser.add_argument("--test-episodes", type=int, default=500, help="test cases for SAC and ORCA (default 500)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a TrainConfig field, e.g. --set learner.batch_size=256 (repeatable)")
    parser.add_argument("--no-results", action="store_true", help=f"do not append to {RESULTS.relative_to(ROOT)}")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    # The encoder's bench: on the handcrafted reward, as its rows before the quick preset's default became the
    # learned reward (bench/reward_e2e.py measures that); a --set reward.kind=learned still wins (applied later).
    args.overrides = ["reward.kind=handcrafted", *args.overrides]
    warnings.filterwarnings("ignore")

    from crowd_env.orca_policy import OrcaPolicy
    from navistar.evaluation import evaluate_policy
    from navistar.training import TrainConfig

    preset = PRESET_OF[args.encoder]
    placement = "serial" if args.serial else "cluster"
    out = Path(args.out or f"runs/learning_quick-{time.strftime('%Y%m%d-%H%M%S')}")
    env_cfg = TrainConfig.preset(preset).with_overrides(args.overrides).env
    orca = evaluate_policy(OrcaPolicy(env_cfg), env_cfg, episodes=args.test_episodes, stream="test",
                           progress=not args.no_progress, name="ORCA").metrics
    for seed in args.seed:
        gflops = reference_gflops()
        run_dir = out / f"{args.encoder}-seed{seed}"
        print(f"[{time.strftime('%H:%M:%S')}] {preset} ({placement}) seed {seed}, {args.minutes:g} min -> {run_dir}; "
              f"machine reference {gflops:.1f} GFLOP/s (1 thread)", flush=True)
        train = train_serial if args.serial else train_cluster
        result = {"encoder": args.encoder, **train(preset, args, seed, run_dir)}
        ups = result["updates"] / max(result["wall_s"], 1e-9)
        title = (f"{preset} ({placement}), seed {seed}: {int(result['env_steps']):,} env steps, "
                 f"{int(result['updates']):,} updates in {args.minutes:g} min ({ups:.1f} updates/s)")
        plot(result, orca, run_dir / "learning_curve.png", title)
        print(f"\n{title}\n  {'metric':<22} {args.encoder:>12} {'ORCA':>8}")
        for key in KEYS:
            print(f"  {key:<22} {fmt(result['test'][key]):>12} {fmt(orca[key]):>8}")
        (run_dir / "learning_quick.json").write_text(json.dumps(
            {"preset": preset, "placement": placement, "seed": seed, "minutes": args.minutes,
             "overrides": args.overrides, "reference_gflops": gflops, **result, "orca": orca}, indent=2) + "\n")
        if not args.no_results:
            append_result({"date": time.strftime("%Y-%m-%d %H:%M"), "encoder": args.encoder, "preset": preset,
                           "placement": placement, "seed": seed, "minutes": args.minutes,
                           "overrides": " ".join(args.overrides), "reference_gflops": gflops,
                           "updates": result["updates"], "env_steps": result["env_steps"], "updates_per_s": ups,
                           **{k: result["test"][k] for k in ("success_rate", "collision_rate", "timeout_rate",
                                                            "nav_time", "social_score")},
                           "orca_success_rate": orca["success_rate"], "orca_social_score": orca["social_score"]})
        print(f"wrote {run_dir / 'learning_curve.png'} and {run_dir / 'learning_quick.json'}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
