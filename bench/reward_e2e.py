"""End to end: SAC on the learned (preference) reward vs on the handcrafted reward, same budget, one run.

    python bench/reward_e2e.py [--minutes 30] [--preset quick] [--seeds 0 1 2] [--out runs/reward_e2e]
                               [--only learned] [--load N] [--together] [--set key=value ...]

Runs ``navistar train`` through the local cluster twice with the same preset,
seed and wall-clock budget: once with ``reward.kind=handcrafted`` (the
ablation) and once with ``reward.kind=learned`` (reward model + scripted
teacher processes; the learner relabels every batch with the newest r̂).
Each run ends with the 500-case test evaluation ``navistar train`` always
does. Prints both test tables, the success ratio learned / handcrafted (issue
target: >= 0.90) and the social scores, and writes into ``--out``:
``reward_e2e.json``, ``reward_e2e.png`` (training success and env steps vs
time for both) and the two run folders ``handcrafted/`` and ``learned/``. Each run's best checkpoint on
validation (``checkpoints/best.pt``) is also tested on the same cases (``best_success_rate``: a late
regression shows as the gap to the last checkpoint's ``success_rate``).

The learned run carries two extra processes on the same cores, so it gets
fewer env steps and updates in the same wall time; the table shows both.

With several ``--seeds`` the pair runs once per seed (``OUT/seed<k>/``). Every
finished run appends one row to ``docs/results/reward_e2e.csv`` (seed, reward,
budget, updates, updates/s, env steps, labels, test success / collision /
timeout, F_SC, and the machine's reference GFLOP/s measured before the run), so
seeds accumulate across invocations and sessions. With ``--load N``, N busy
processes compete for the cores during each run (the learner deliberately
slowed, as on a shared machine). With ``--together`` the pair trains at the
same time: one comparison at the same moments on the same machine. On a 2-core
machine one run leaves about a core idle (its learner is single-threaded, its
actors wait on the replay ratio): each of the pair ran 12.1-12.4 updates/s
where a run alone ran 12.7, so this is not a slowed learner (``--load`` is).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from pathlib import Path

from results import append_row, reference_gflops

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "reward_e2e.csv"
RESULT_COLUMNS = ("date", "commit", "preset", "reward", "seed", "minutes", "overrides", "reference_gflops",
                  "updates", "updates_per_s", "env_steps", "labels", "success_rate", "collision_rate",
                  "timeout_rate", "nav_time", "social_score", "load", "reward_model_cpu", "teacher_agreement",
                  "together", "best_success_rate", "best_collision_rate", "best_social_score")
KEYS = ("success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_frequency", "social_score")
TARGET_RATIO = 0.90


BUSY = "import time\nwhile True:\n    time.perf_counter()\n"  # one core's worth of a competing program


def start(kind: str, args: argparse.Namespace, run_dir: Path, seed: int) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "navistar.cli", "train", "--preset", args.preset, "--minutes", str(args.minutes),
           "--run-dir", str(run_dir), "--no-progress", "--set", f"reward.kind={kind}", "--set", f"seed={seed}"]
    for override in args.overrides:
        cmd += ["--set", override]
    print(f"[{time.strftime('%H:%M:%S')}] {kind}: {' '.join(cmd[2:])}", flush=True)
    return subprocess.Popen(cmd)


def finish(kind: str, proc: subprocess.Popen, run_dir: Path, started: float) -> dict:
    code = proc.wait()
    if code != 0:
        raise SystemExit(f"reward_e2e: the {kind} run exited with code {code}; see {run_dir / 'logs'}")
    test = json.loads((run_dir / "test.json").read_text())
    curve = read_curve(run_dir / "cluster_curve.csv")
    result = {"wall_s": time.monotonic() - started, "test": {k: test[k] for k in KEYS},
              "env_steps": curve[-1]["env_steps"] if curve else 0.0, "updates": curve[-1]["updates"] if curve else 0.0,
              "curve": curve}
    return {**result, **label_count(run_dir), **curve_figures(curve), **best_test(run_dir, int(test["episodes"]))}


def best_test(run_dir: Path, episodes: int) -> dict[str, float]:
    """The same test cases for the run's best checkpoint on validation (checkpoints/best.pt), besides the last
    one its own test used: a late regression shows as the gap. Kept in test_best.json (a rerun reuses it)."""
    saved = run_dir / "test_best.json"
    if not saved.exists():
        best = run_dir / "checkpoints" / "best.pt"
        if not best.is_file():
            return {}
        cmd = [sys.executable, "-m", "navistar.cli", "evaluate", str(best), "--episodes", str(episodes),
               "--no-progress", "--json", str(saved)]
        if subprocess.call(cmd, stdout=subprocess.DEVNULL) != 0:
            raise SystemExit(f"reward_e2e: evaluating {best} failed")
    test = json.loads(saved.read_text())
    return {f"best_{k}": float(test[k]) for k in ("success_rate", "collision_rate", "social_score")}


def train(kinds: list[str], args: argparse.Namespace, out: Path, seed: int) -> dict[str, dict]:
    """Train each of ``kinds`` (one after the other, or all at once with --together) under --load."""
    # --load: busy processes beside the run, as on a shared machine (the learner gets fewer updates per second)
    busy = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(args.load)]
    results: dict[str, dict] = {}
    try:
        if args.together:  # both at the same moments on the same machine
            started = time.monotonic()
            procs = {kind: start(kind, args, out / kind, seed) for kind in kinds}
            try:
                results = {kind: finish(kind, proc, out / kind, started) for kind, proc in procs.items()}
            finally:  # one failed: the other is not left training on its own
                for proc in procs.values():
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
        else:
            for kind in kinds:
                started = time.monotonic()
                results[kind] = finish(kind, start(kind, args, out / kind, seed), out / kind, started)
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    return results


def curve_figures(curve: list[dict[str, float]]) -> dict[str, float]:
    """The reward model's mean CPU share (cores) and its last teacher agreement, from the run's curve."""
    cpu = [r["reward_model_cpu"] for r in curve if r.get("reward_model_cpu", 0.0) > 0]
    agreement = [r["reward_teacher_agreement"] for r in curve
                 if r.get("reward_teacher_agreement", float("nan")) == r.get("reward_teacher_agreement")]
    return {"reward_model_cpu": sum(cpu) / len(cpu) if cpu else 0.0,
            "teacher_agreement": agreement[-1] if agreement else float("nan")}


def append_result(row: dict) -> None:
    append_row(RESULTS, RESULT_COLUMNS, row)


def commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True).strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def label_count(run_dir: Path) -> dict[str, int]:
    labels = run_dir / "reward_model" / "labels.sqlite"
    if not labels.exists():
        return {}
    with closing(sqlite3.connect(labels)) as db:
        return {"labels": db.execute("select count(*) from labels").fetchone()[0]}


def read_curve(path: Path) -> list[dict[str, float]]:
    with open(path) as fh:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def plot(results: dict[str, dict], png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_steps) = plt.subplots(1, 2, figsize=(10, 4))
    for kind, res in results.items():
        rows = [r for r in res["curve"] if r["env_steps"] > 0]
        minutes = [r["wall_time_s"] / 60 for r in rows]
        line, = ax.plot(minutes, [r["success_rate"] for r in rows], lw=1.2, label=f"{kind} (training episodes)")
        ax.axhline(res["test"]["success_rate"], color=line.get_color(), ls="--", lw=1,
                   label=f"{kind}: test {res['test']['success_rate']:.3f}")
        ax_steps.plot(minutes, [r["env_steps"] / 1000 for r in rows], label=kind)
    ax.set(xlabel="wall time (min)", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax_steps.set(xlabel="wall time (min)", ylabel="env steps (thousands)", title="collection")
    for a in (ax, ax_steps):
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def run_pair(args: argparse.Namespace, seed: int, out: Path) -> dict:
    """Both runs (or ``--only`` one) for one seed; prints the table; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    kinds = [args.only] if args.only else ["handcrafted", "learned"]
    results: dict[str, dict] = {}
    to_train = []
    for kind in kinds:
        run_dir = out / kind
        if (run_dir / "test.json").exists():  # a finished run from an earlier, interrupted bench
            print(f"{kind}: reusing the finished run in {run_dir}")
            test = json.loads((run_dir / "test.json").read_text())
            curve = read_curve(run_dir / "cluster_curve.csv")
            results[kind] = {"test": {k: test[k] for k in KEYS}, "curve": curve,
                             "env_steps": curve[-1]["env_steps"], "updates": curve[-1]["updates"],
                             **label_count(run_dir), **curve_figures(curve),
                             **best_test(run_dir, int(test["episodes"]))}
            continue
        if run_dir.exists():  # an unfinished run: training starts over, it is not resumed
            print(f"{kind}: {run_dir} holds an unfinished run; removing it and training again")
            shutil.rmtree(run_dir)
        to_train.append(kind)
    # with --together the pair trains at once, so one reference figure stands for both
    batches = [to_train] if args.together else [[kind] for kind in to_train]
    for batch in batches:
        if not batch:
            continue
        gflops = reference_gflops()
        print(f"machine reference before the {' + '.join(batch)} run: {gflops:.1f} GFLOP/s "
              f"(1 thread, 256x256 matmuls)")
        trained = train(batch, args, out, seed)
        results.update(trained)
        if args.no_results:
            continue
        for kind, res in trained.items():
            append_result({"date": time.strftime("%Y-%m-%d %H:%M"), "commit": commit(), "preset": args.preset,
                           "reward": kind, "seed": seed, "minutes": args.minutes, "overrides": " ".join(args.overrides),
                           "reference_gflops": f"{gflops:.1f}", "updates": int(res["updates"]),
                           "updates_per_s": f"{res['updates'] / (args.minutes * 60):.2f}",
                           "env_steps": int(res["env_steps"]), "labels": res.get("labels", 0),
                           **{k: round(res["test"][k], 4) for k in KEYS}, "load": args.load,
                           "reward_model_cpu": round(res["reward_model_cpu"], 3),
                           "teacher_agreement": "" if res["teacher_agreement"] != res["teacher_agreement"]
                           else round(res["teacher_agreement"], 3),
                           "together": int(args.together and len(batch) > 1),
                           **{k: round(res[k], 4) for k in ("best_success_rate", "best_collision_rate",
                                                             "best_social_score") if k in res}})
    results = {kind: results[kind] for kind in kinds}  # table order: handcrafted, learned

    print(f"\nseed {seed}{'':15s}" + "".join(f"{k:>14s}" for k in results))
    for key in (*KEYS, "best_success_rate", "env_steps", "updates", "labels"):
        cells = [results[k]["test"].get(key) if key in KEYS else results[k].get(key) for k in results]
        print(f"{key:22s}" + "".join(f"{'-' if c is None else f'{c:.3f}' if abs(c) < 100 else f'{c:.0f}':>14s}"
                                     for c in cells))
    summary = {"minutes": args.minutes, "preset": args.preset, "seed": seed, "overrides": args.overrides,
               **{k: {kk: v for kk, v in r.items() if kk != "curve"} for k, r in results.items()}}
    if len(results) == 2:
        ratio = results["learned"]["test"]["success_rate"] / max(results["handcrafted"]["test"]["success_rate"], 1e-9)
        summary["success_ratio"] = ratio
        verdict = "meets" if ratio >= TARGET_RATIO else "misses"
        print(f"\nseed {seed}: success ratio learned / handcrafted: {ratio:.3f} ({verdict} the {TARGET_RATIO:.2f} "
              f"target); social score {results['learned']['test']['social_score']:.1f} vs "
              f"{results['handcrafted']['test']['social_score']:.1f}")
        if all("best_success_rate" in results[k] for k in ("learned", "handcrafted")):
            best = results["learned"]["best_success_rate"] / max(results["handcrafted"]["best_success_rate"], 1e-9)
            summary["best_success_ratio"] = best
            print(f"seed {seed}: with each run's best checkpoint on validation: {best:.3f}")
    (out / "reward_e2e.json").write_text(json.dumps(summary, indent=2))
    plot(results, out / "reward_e2e.png", f"{args.preset} preset, seed {seed}, {args.minutes:g} min each")
    print(f"wrote {out / 'reward_e2e.json'} and {out / 'reward_e2e.png'}")
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="wall-clock budget of each run (default 30)")
    parser.add_argument("--preset", default="quick", help="training preset (default quick)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="run seeds (default 0); a pair per seed")
    parser.add_argument("--out", default=None, help="output folder (default runs/reward_e2e-<time>)")
    parser.add_argument("--only", choices=("handcrafted", "learned"), help="run one of the two (for reruns)")
    parser.add_argument("--no-results", action="store_true", help=f"do not append to {RESULTS.relative_to(ROOT)}")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override applied to both runs")
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="N busy processes beside each run (a shared machine: the learner gets fewer "
                             "updates per second); recorded in the results' load column")
    parser.add_argument("--together", action="store_true",
                        help="train the pair at the same moments on the same machine (on 2 cores, where one run "
                             "leaves a core idle, each kept about its solo speed); results' together column")
    args = parser.parse_args(argv)
    out = Path(args.out or time.strftime("runs/reward_e2e-%Y%m%d-%H%M%S"))
    summaries = [run_pair(args, seed, out / f"seed{seed}" if len(args.seeds) > 1 else out) for seed in args.seeds]
    ratios = [s["success_ratio"] for s in summaries if "success_ratio" in s]
    if len(ratios) > 1:
        worst = min(ratios)
        print(f"\nseeds {args.seeds}: success ratios {', '.join(f'{r:.3f}' for r in ratios)}; worst {worst:.3f} "
              f"({'meets' if worst >= TARGET_RATIO else 'misses'} the {TARGET_RATIO:.2f} target on every seed)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
