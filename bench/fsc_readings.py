"""Which reading of the paper's F_SC reproduces its ORCA row? Every reading on the same ORCA episodes.

    python bench/fsc_readings.py [--episodes 500] [--num-envs 16]

Plays ORCA on the first ``--episodes`` test cases of the paper's open space in
the five settings of Table I (FOV 90 / 180 / 360 with 10 humans, 15 and 20
humans at FOV 360), computes F_SC under every reading in
``navistar.metrics.FSC_READINGS`` from the same episodes, and prints each
against the paper's ORCA value (the 360 / 10-human cell appears twice in the
paper: 27.4 in the FOV half, 29.2 in the crowd half; both are compared), with
the mean absolute error per reading. Writes ``docs/results/fsc_readings.csv``.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "fsc_readings.csv"

# Paper Table I, ORCA row: (preset, fov, humans) -> published F_SC values for that setting.
PAPER_ORCA = {("paper", 90, 10): [21.1], ("paper", 180, 10): [23.2], ("paper", 360, 10): [27.4, 29.2],
              ("paper", 360, 15): [25.7], ("paper", 360, 20): [22.6]}


def main(argv: list[str] | None = None) -> int:
    from crowd_env.config import preset
    from crowd_env.orca_policy import OrcaPolicy
    from navistar.evaluation import run_episodes
    from navistar.metrics import FSC_READINGS, summarize

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--num-envs", type=int, default=16)
    args = p.parse_args(argv)
    rows = []
    for (name, fov, humans), paper in PAPER_ORCA.items():
        env = preset(name, fov_deg=float(fov), num_humans=humans)
        started = time.perf_counter()
        episodes = run_episodes(OrcaPolicy(env), env, args.episodes, num_envs=args.num_envs,
                                desc=f"ORCA FOV {fov} / {humans} humans")
        metrics = summarize(episodes, d_u=env.discomfort_dist)
        for value in paper:
            rows.append({"fov": fov, "humans": humans, "paper": value, "episodes": args.episodes,
                         "success_rate": round(metrics["success_rate"], 4),
                         "discomfort_frequency": round(metrics["discomfort_frequency"], 4),
                         **{r: round(metrics[f"social_score_{r}"], 2) for r in FSC_READINGS}})
        print(f"FOV {fov:3d}, {humans} humans ({time.perf_counter() - started:.0f} s): success "
              f"{metrics['success_rate']:.3f}; " + ", ".join(f"{r} {metrics[f'social_score_{r}']:.1f}"
                                                               for r in FSC_READINGS) + f"; paper {paper}", flush=True)
    print(f"\n{'FOV':>4s}{'humans':>7s}{'paper':>7s}" + "".join(f"{r:>17s}" for r in FSC_READINGS))
    for row in rows:
        print(f"{row['fov']:>4d}{row['humans']:>7d}{row['paper']:>7.1f}"
              + "".join(f"{row[r]:>9.1f} ({row[r] - row['paper']:+5.1f})" for r in FSC_READINGS))
    errors = {r: sum(abs(row[r] - row["paper"]) for row in rows) / len(rows) for r in FSC_READINGS}
    print("mean |error|" + "".join(f"{errors[r]:>17.1f}" for r in FSC_READINGS))
    best = min(errors, key=errors.get)
    print(f"closest to the paper's ORCA row: {best} (mean |error| {errors[best]:.1f})")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    with open(RESULTS, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
