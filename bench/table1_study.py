"""The paper-cpu Table I study so far: every seed in docs/results/table1_paper_cpu_runs.csv, as means and intervals.

    python bench/table1_study.py [--runs docs/results/table1_paper_cpu_runs.csv]
                                 [--out docs/results/table1_paper_cpu.md]

The study's runs accumulate over sessions (one row per cell and checkpoint, appended as each lands); this reads
them all and prints, per setting, method and checkpoint rule (``last``: the run's last checkpoint, the benchmark's
rule; ``best``: its highest-validation checkpoint), the seeds, and the mean of each metric with the half-width of
its 95 % confidence interval (Student's t; none for one seed). Rows that disagree on the preset or the env-step
budget are never pooled: they are grouped apart. Writes the same table as Markdown to ``--out`` (overwritten; the
rows are the record).
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from navistar.sweep import mean_ci95  # noqa: E402

RUNS = ROOT / "docs" / "results" / "table1_paper_cpu_runs.csv"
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
        seeds = sorted({m["seed"] for m in members}, key=lambda s: (s == "", s))
        entry = {"setting": setting, "preset": preset, "budget": budget, "method": method, "checkpoint": rule,
                 "seeds": [s for s in seeds if s != ""], "runs": len(members)}
        for column, _, _ in METRICS:
            values = [float(m[column]) for m in members if m.get(column, "") not in ("", "nan")]
            entry[column] = mean_ci95(values) if values else None
        out.append(entry)
    return out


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
    args = parser.parse_args(argv)
    try:
        with args.runs.open(newline="") as f:
            rows = list(csv.DictReader(f))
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
