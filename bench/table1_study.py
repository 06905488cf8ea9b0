"""The paper-cpu Table I study so far: every seed in docs/results/table1_paper_cpu_runs.csv, as means and intervals.

    python bench/table1_study.py [--runs docs/results/table1_paper_cpu_runs.csv]
                                 [--out docs/results/table1_paper_cpu.md]
                                 [--append OUT --commit REV --placement TEXT [--release DIR]]

The study's runs accumulate over sessions (one row per cell and checkpoint, appended as each lands); this reads
them all and prints, per setting, method and checkpoint rule (``last``: the run's last checkpoint, the benchmark's
rule; ``best``: its highest-validation checkpoint), the seeds, and the mean of each metric with the half-width of
its 95 % confidence interval (Student's t; none for one seed). Rows that disagree on the preset or the env-step
budget are never pooled: they are grouped apart. Writes the same table as Markdown to ``--out`` (overwritten; the
rows are the record).

``--append OUT`` first adds what a ``navistar benchmark`` folder trained: for each of ``OUT/cells/*/result.json``
not yet in ``--runs`` a row for the cell as the benchmark tested it (its last checkpoint) and a row for its
``best.pt``, evaluated here on the same test cases; ``--release DIR`` also exports each best checkpoint there
(``navistar export-policy``: the configs and acting weights, so ``navistar evaluate DIR/FILE.pt`` reproduces the
row). The machine's reference figure is measured once, when the rows are appended.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(ROOT / "bench"))

from results import reference_gflops  # noqa: E402

from navistar.sweep import mean_ci95  # noqa: E402

RUNS = ROOT / "docs" / "results" / "table1_paper_cpu_runs.csv"
COLUMNS = ("date", "commit", "preset", "budget_env_steps", "placement", "policy", "cell", "method", "setting", "seed",
           "fov_deg", "num_humans", "episodes", "success_rate", "collision_rate", "timeout_rate", "nav_time",
           "discomfort_frequency", "social_score", "updates", "env_steps", "train_s", "updates_per_s", "eval_s",
           "reference_gflops", "released_policy")
BEST_POLICY = "best.pt (highest validation success, 100 val cases)"
METRICS = (("success_rate", "success", 3), ("collision_rate", "collision", 3), ("timeout_rate", "timeout", 3),
           ("nav_time", "nav time (s)", 2), ("discomfort_frequency", "discomfort freq.", 3),
           ("social_score", "F_SC", 1))


def checkpoint_rule(policy: str) -> str:
    """``last``, ``best`` or ``-`` (an evaluated baseline, nothing trained) from a row's ``policy`` column."""
    policy = policy.strip()
    if not policy:
        return "-"
    return "best" if policy.startswith("best") else "last"


def summarise(rows: list[dict[str, str]]) -> list[dict]:
    """One entry per (setting, preset, budget, method, checkpoint rule): its seeds and (mean, half-width) per
    metric, in the order the groups first appear."""
    groups: dict[tuple, list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        key = (row["setting"], row["preset"], row["budget_env_steps"], row["method"], checkpoint_rule(row["policy"]))
        groups[key].append(row)
    out = []
    for (setting, preset, budget, method, rule), members in groups.items():
        seeds = sorted({m["seed"] for m in members if m["seed"] != ""}, key=int)  # baselines have none
        entry = {"setting": setting, "preset": preset, "budget": budget, "method": method, "checkpoint": rule,
                 "seeds": seeds, "runs": len(members)}
        for column, _, _ in METRICS:
            values = [float(m[column]) for m in members if m.get(column, "") not in ("", "nan")]
            entry[column] = mean_ci95(values) if values else None
        out.append(entry)
    return out


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def release_name(spec: dict, cell: str) -> str:
    """The released best policy's file name: preset, the overrides the cells trained with (if any; a hash of them
    where spelt out they would make the name long), cell."""
    overrides = "".join(f"-{re.sub(r'[^A-Za-z0-9]+', '_', o).strip('_')}" for o in spec.get("overrides", []))
    if len(overrides) > 48:
        overrides = "-o" + hashlib.sha1(" ".join(spec["overrides"]).encode()).hexdigest()[:10]
    return f"{spec['preset'].replace('-', '_')}{overrides}-{cell}-best.pt"


def append_benchmark(runs: Path, out: Path, commit: str, placement: str, release: Path | None) -> list[dict]:
    """Rows for the trained cells of benchmark folder ``out`` that ``runs`` lacks (the last checkpoint as the
    benchmark tested it, and best.pt evaluated here), appended to ``runs``; returns them."""
    import datetime
    import time

    import torch

    from navistar.builders import load_policy
    from navistar.evaluation import evaluate_policy
    from navistar.policies import export_policy
    from navistar.training import TrainConfig

    torch.set_num_threads(1)  # beside training cells, two threads each made the evaluations 5-10x slower here
    runs, release = runs.resolve(), release.resolve() if release is not None else None
    spec = json.loads((out / "sweep.json").read_text())
    variant = " ".join([spec["preset"], *spec.get("overrides", [])])  # a T=1 ablation's cells keep their names
    have = ({(r["preset"], r["cell"], checkpoint_rule(r["policy"])) for r in read_rows(runs)}
            if runs.exists() else set())
    reference = round(reference_gflops(), 1)
    new = []
    for result_path in sorted(out.glob("cells/*/result.json")):
        result = json.loads(result_path.read_text())
        run_dir = result_path.parent / "run"
        if result.get("method") in ("orca", "still"):  # evaluated on the same cases, nothing trained
            if (variant, result["cell"], "-") not in have:
                new.append({"date": datetime.date.today().isoformat(), "commit": commit, "preset": variant,
                            "placement": "evaluation only", "policy": "", "cell": result["cell"],
                            "method": result["label"], "setting": result["setting"], "fov_deg": result["fov_deg"],
                            "num_humans": result["num_humans"], "episodes": result["episodes"],
                            **{c: "" if result[c] is None else result[c] for c, _, _ in METRICS},
                            "eval_s": result["eval_s"], "reference_gflops": reference})
            continue
        if result.get("method") == "run" or not (run_dir / "config.json").exists():
            continue  # found runs carry no training of this study
        cfg = TrainConfig.load(run_dir / "config.json")
        common = {"date": datetime.date.today().isoformat(), "commit": commit,
                  "preset": variant,
                  "budget_env_steps": cfg.total_env_steps, "placement": placement, "cell": result["cell"],
                  "method": result["label"], "setting": result["setting"], "seed": result["seed"],
                  "fov_deg": result["fov_deg"], "num_humans": result["num_humans"], "episodes": result["episodes"],
                  **{k: result.get(k, "") for k in ("updates", "env_steps", "train_s", "updates_per_s")},
                  "reference_gflops": reference}
        best = run_dir / "checkpoints" / "best.pt"
        released = ""
        if release is not None and best.is_file():
            path = release / release_name(spec, result["cell"])
            released = str(path.relative_to(runs.parent)) if path.is_relative_to(runs.parent) else str(path)
            if not path.exists():
                export_policy(best, path)
        if (variant, result["cell"], "last") not in have:
            new.append({**common, "policy": Path(result["checkpoint"]).name,
                        **{c: result[c] for c, _, _ in METRICS}, "eval_s": result["eval_s"],
                        "released_policy": ""})
        if (variant, result["cell"], "best") not in have and best.is_file():
            policy, env = load_policy(best)
            started = time.monotonic()
            figures = evaluate_policy(policy, env, episodes=int(result["episodes"]), progress=False,
                                      name=result["label"]).metrics
            new.append({**common, "policy": BEST_POLICY, **{c: figures[c] for c, _, _ in METRICS},
                        "eval_s": round(time.monotonic() - started, 2), "released_policy": released})
    if new:
        fresh = not runs.exists()
        with runs.open("a", newline="") as f:
            writer = csv.DictWriter(f, COLUMNS)
            if fresh:
                writer.writeheader()
            writer.writerows(new)
    return new


def _cell(figure: tuple[float, float | None] | None, digits: int) -> str:
    if figure is None:
        return "-"
    mean, half = figure
    return f"{mean:.{digits}f}" + (f" ± {half:.{digits}f}" if half is not None else "")


def markdown(entries: list[dict]) -> str:
    lines = ["| setting | method | checkpoint | seeds | " + " | ".join(name for _, name, _ in METRICS) + " |",
             "|---|---|---|---|" + "---|" * len(METRICS)]
    for e in entries:
        seeds = ", ".join(e["seeds"]) if e["seeds"] else "-"
        lines.append(f"| {e['setting']} | {e['method']} | {e['checkpoint']} | {seeds} | "
                     + " | ".join(_cell(e[c], d) for c, _, d in METRICS) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=RUNS, help="the study's rows (CSV)")
    parser.add_argument("--out", type=Path, default=RUNS.with_name("table1_paper_cpu.md"),
                        help="where the Markdown table goes (overwritten)")
    parser.add_argument("--append", type=Path, metavar="OUT",
                        help="first append the trained cells of this `navistar benchmark` folder (see above)")
    parser.add_argument("--commit", help="with --append: the revision the cells ran at (required)")
    parser.add_argument("--placement", help="with --append: how they ran, e.g. 'serial; 2 cells at a time'")
    parser.add_argument("--release", type=Path, metavar="DIR",
                        help="with --append: export each cell's best.pt policy into DIR")
    args = parser.parse_args(argv)
    if args.append is not None:
        if not (args.append / "sweep.json").is_file():
            parser.error(f"--append: {args.append} is not a benchmark folder (no sweep.json)")
        if not args.commit or not args.placement:
            parser.error("--append: give --commit (the revision the cells ran at) and --placement")
        for row in append_benchmark(args.runs, args.append, args.commit, args.placement, args.release):
            print(f"appended {row['cell']} ({row['policy']}): success {row['success_rate']:.3f}", flush=True)
    try:
        rows = read_rows(args.runs)
    except OSError as err:
        parser.error(f"--runs: cannot read {args.runs}: {err.strerror}")
    if not rows:
        parser.error(f"--runs: {args.runs} holds no rows")
    entries = summarise(rows)
    text = markdown(entries)
    budgets = sorted({f"{e['preset']} at {e['budget'] or '-'} env steps" for e in entries})
    header = (f"# Table I at the paper-cpu budget: the seeds so far\n\nWritten by `python bench/table1_study.py` "
              f"from `{args.runs.name}` ({len(rows)} rows; {'; '.join(budgets)}). Mean ± the half-width of the "
              "95 % confidence interval over seeds (Student's t); one seed: the mean alone. `last`: the run's "
              "last checkpoint (the benchmark's rule, every method alike); `best`: its highest-validation "
              "checkpoint (100 validation cases, never the test cases).\n\n")
    args.out.write_text(header + text)
    print(text, end="")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
