"""The paper-cpu Table I study so far: every seed in docs/results/table1_paper_cpu_runs.csv, as means and intervals.

    python bench/table1_study.py [--runs docs/results/table1_paper_cpu_runs.csv]
                                 [--out docs/results/table1_paper_cpu.md]
                                 [--append OUT --commit REV --placement TEXT [--release DIR]]

The study's runs accumulate over sessions (one row per cell and checkpoint, appended as each lands); this reads
them all and prints, per setting, method and checkpoint rule (``last``: the run's last checkpoint, the benchmark's
rule; ``best``: its highest-validation checkpoint), the seeds, and the mean of each metric with the half-width of
its 95 % confidence interval (Student's t; none for one seed). Rows that disagree on the preset or the env-step
budget are never pooled: they are grouped apart. Writes the same table as Markdown to ``--out`` (overwritten; the
rows are the record). Below it, the issue's claims on the seeds so far (``claims``): NaviSTAR beside each other
row of its setting, the difference of the means with a 95 % Welch interval, and whether the claim holds, is
contradicted or is not established.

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

from navistar.sweep import T975, mean_ci95  # noqa: E402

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


NAVISTAR = "NaviSTAR"
HANDCRAFTED = "STAR+SAC (handcrafted reward)"
T1_ABLATION = "env.history_length=1"  # the override that makes a variant the T = 1 ablation of its preset


def _values(rows: list[dict[str, str]], column: str) -> list[float]:
    return [float(r[column]) for r in rows if r.get(column, "") not in ("", "nan")]


def difference_ci95(a: list[float], b: list[float], b_is_constant: bool = False) -> tuple[float, float | None]:
    """mean(a) − mean(b) and the half-width of its 95 % interval: Welch's t, its degrees of freedom rounded down
    (conservative). ``b_is_constant``: b is one evaluation of a deterministic baseline (ORCA, stand still), not a
    sample of seeds, so it adds no variance. None: a group of one seed leaves the interval unknown."""
    mean_a, mean_b = sum(a) / len(a), sum(b) / len(b)
    terms = []
    for values, constant in ((a, False), (b, b_is_constant)):
        if constant:
            continue
        if len(values) < 2:
            return mean_a - mean_b, None
        mean = sum(values) / len(values)
        terms.append((sum((v - mean) ** 2 for v in values) / (len(values) - 1) / len(values), len(values) - 1))
    variance = sum(v for v, _ in terms)
    if variance == 0.0:
        return mean_a - mean_b, 0.0
    dof = variance ** 2 / sum(v ** 2 / d for v, d in terms if v > 0)
    t = T975[min(max(int(dof), 1), len(T975)) - 1]
    return mean_a - mean_b, t * variance ** 0.5


def verdict(difference: float, half: float | None, higher_is_claimed: bool = True) -> str:
    """A claim that the difference is ≥ 0 (``higher_is_claimed``) or ≤ 0, read off its 95 % interval."""
    d = difference if higher_is_claimed else -difference
    if half is None:
        return "not established (one seed)"
    if half < 1e-9:  # every seed alike (sums of equal floats leave a rounding-sized spread)
        return "holds" if d >= -1e-9 else "contradicted"
    if d - half > 0:
        return "holds"
    if d + half < 0:
        return "contradicted"
    return "not established (interval spans 0)"


def _claim(subject: dict, mine: list[dict[str, str]], claim: str, column: str, other: list[float],
           other_seeds: str, higher: bool = True, constant: bool = False) -> dict | None:
    a = _values(mine, column)
    if not a or not other:
        return None
    d, h = difference_ci95(a, other, b_is_constant=constant)
    return {**subject, "claim": claim, "mean": sum(a) / len(a), "other_seeds": other_seeds,
            "other_mean": sum(other) / len(other), "difference": d, "half": h, "verdict": verdict(d, h, higher)}


def claims(rows: list[dict[str, str]]) -> list[dict]:
    """Issue 29's targets, per setting, budget and checkpoint rule, tested on the seeds so far: NaviSTAR's success
    beside every other method of its preset (ORCA and stand still as constants), ≥ 0.80 at FOV 360, its discomfort
    beside STAR+SAC on the handcrafted reward, and T = 4 beside its T = 1 ablation. Only rows of one preset without
    overrides (and its T = 1 variant) are compared; another budget is another comparison."""
    groups: dict[tuple, list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        groups[(row["setting"], row["preset"], row["budget_env_steps"], row["method"],
                checkpoint_rule(row["policy"]))].append(row)
    out: list[dict | None] = []
    for (setting, preset, budget, method, rule), mine in groups.items():
        if method != NAVISTAR or rule == "-" or " " in preset:
            continue
        subject = {"setting": setting, "preset": preset, "budget": budget, "checkpoint": rule,
                   "seeds": ", ".join(sorted({r["seed"] for r in mine}, key=int))}
        for (o_setting, o_preset, o_budget, o_method, o_rule), theirs in groups.items():
            if o_setting != setting or (o_method == NAVISTAR and o_preset == preset):
                continue
            seeds = ", ".join(sorted({r["seed"] for r in theirs if r["seed"]}, key=int)) or "-"
            success, discomfort = _values(theirs, "success_rate"), _values(theirs, "discomfort_frequency")
            if o_rule == "-" and o_preset == preset:  # an evaluated baseline: the same cases, nothing trained
                out.append(_claim(subject, mine, f"success ≥ {o_method}", "success_rate", success, seeds,
                                  constant=True))
            elif o_rule == rule and o_budget == budget and o_preset == preset:
                out.append(_claim(subject, mine, f"success ≥ {o_method}", "success_rate", success, seeds))
                if o_method == HANDCRAFTED:
                    out.append(_claim(subject, mine, f"discomfort ≤ {o_method}", "discomfort_frequency",
                                      discomfort, seeds, higher=False))
            elif (o_rule == rule and o_budget == budget and o_method == NAVISTAR
                  and o_preset == f"{preset} {T1_ABLATION}"):
                out.append(_claim(subject, mine, "success: T = 4 ≥ T = 1 (its ablation)", "success_rate", success,
                                  seeds))
        if setting == "fov360":
            out.append(_claim(subject, mine, "success ≥ 0.80 (Fig. 5)", "success_rate", [0.80], "-", constant=True))
    return [c for c in out if c is not None]


def claims_markdown(entries: list[dict]) -> str:
    lines = ["| setting | checkpoint | NaviSTAR's claim | NaviSTAR seeds | mean | other seeds | other mean | "
             "difference ± 95 % | verdict |", "|---|---|---|---|---|---|---|---|---|"]
    for e in entries:
        half = "" if e["half"] is None else f" ± {e['half']:.3f}"
        lines.append(f"| {e['setting']} | {e['checkpoint']} | {e['claim']} | {e['seeds']} | {e['mean']:.3f} | "
                     f"{e['other_seeds']} | {e['other_mean']:.3f} | {e['difference']:+.3f}{half} | {e['verdict']} |")
    return "\n".join(lines) + "\n"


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
        # a variant of the preset (the T = 1 ablation) keeps its method's name: say what it changed
        method = e["method"] + (f" ({e['preset'].split(' ', 1)[1]})" if " " in e["preset"] else "")
        lines.append(f"| {e['setting']} | {method} | {e['checkpoint']} | {seeds} | "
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
    tested = claims(rows)
    claims_text = ("\n## The issue's claims on these seeds\n\nNaviSTAR beside each row of its setting: the "
                   "difference of the means and its 95 % interval (Welch's t, degrees of freedom rounded down; ORCA "
                   "and stand still are one deterministic evaluation on the same cases, so they add no variance). "
                   "*holds*: the interval lies on the claimed side of 0; *contradicted*: on the other side; "
                   "*not established*: it spans 0, or a group has one seed.\n\n" + claims_markdown(tested))
    args.out.write_text(header + text + claims_text)
    print(text, end="")
    print(claims_markdown(tested), end="")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
