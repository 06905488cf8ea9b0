"""Can any policy score the paper's 91-99? F_SC's terms for the robot that stands still and for ORCA.

    python bench/fsc_top_end.py [--episodes 100] [--num-envs 16]

Plays the stand-still policy and ORCA on the first ``--episodes`` test cases of the paper's open space as
the ``paper-cpu`` preset sets it (10 humans, FOV 360, 8 m circle, 18 m goal) and prints, under every reading in
``navistar.metrics.FSC_READINGS``, F_SC and its terms (``navistar.metrics.social_terms``): F_time, F_scc, the
mean sigmoid over the uncomfortable episodes U, F_scc's second term, K2 / K and FF; beside them the ceiling a
policy with the same F_scc but perfect time and no failure would reach (100 * [0.35 + 0.65 * F_scc]).
Appends to ``docs/results/fsc_top_end.csv`` (with the date and commit); docs/metrics.md, "The top end", reads it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from results import append_row, commit  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "fsc_top_end.csv"


def main(argv: list[str] | None = None) -> int:
    from crowd_env.orca_policy import OrcaPolicy, StandStillPolicy
    from navistar.evaluation import run_episodes
    from navistar.metrics import FSC_READINGS, SOCIAL_V, social_score, social_terms, summarize
    from navistar.training import TrainConfig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--num-envs", type=int, default=16)
    args = p.parse_args(argv)
    env = TrainConfig.preset("paper-cpu").env
    rows = []
    for name, policy in (("stand still", StandStillPolicy(env)), ("ORCA", OrcaPolicy(env))):
        started = time.perf_counter()
        episodes = run_episodes(policy, env, args.episodes, num_envs=args.num_envs, desc=name)
        metrics = summarize(episodes, d_u=env.discomfort_dist)
        separations = [e.separation_sum / e.length for e in episodes if e.length > 0]
        print(f"{name} ({time.perf_counter() - started:.0f} s, {args.episodes} cases): success "
              f"{metrics['success_rate']:.3f}, collision {metrics['collision_rate']:.3f}, timeout "
              f"{metrics['timeout_rate']:.3f}, discomfort frequency {metrics['discomfort_frequency']:.3f}, mean "
              f"separation {sum(separations) / len(separations):.2f} m", flush=True)
        for reading in FSC_READINGS:
            terms = social_terms(episodes, d_u=env.discomfort_dist, reading=reading)
            ceiling = 100.0 * (SOCIAL_V + (1.0 - SOCIAL_V) * terms["f_scc"])
            row = {"policy": name, "reading": reading, "episodes": args.episodes,
                   "fov_deg": env.fov_deg, "num_humans": env.num_humans,
                   **{k: round(float(metrics[k]), 4) for k in ("success_rate", "collision_rate", "timeout_rate",
                                                               "discomfort_frequency")},
                   "mean_separation": round(sum(separations) / len(separations), 3),
                   "social_score": round(social_score(episodes, d_u=env.discomfort_dist, reading=reading), 2),
                   **{k: None if v is None else round(v, 4) for k, v in terms.items()},
                   "ceiling_same_fscc": round(ceiling, 2)}
            rows.append(row)
            print(f"  {reading:>15s}: F_SC {row['social_score']:6.1f} = 100 x [0.35 x {terms['f_time']:.3f} + 0.65 x "
                  f"{terms['f_scc']:.3f} - 0.25 x {terms['failure_rate']:.3f}]; F_scc = 1 - 1/2 x "
                  f"[{terms['intensity'] if terms['intensity'] is not None else float('nan'):.3f} + "
                  f"{terms['scc_term'] if terms['scc_term'] is not None else float('nan'):.3f}]; K2/K "
                  f"{terms['uncomfortable_share']:.3f}; ceiling at this F_scc {ceiling:.1f}", flush=True)
    stamp = {"date": time.strftime("%Y-%m-%d %H:%M"), "commit": commit()}
    for row in rows:  # appended with the commit, as every benchmark's rows (the policies are deterministic)
        append_row(RESULTS, ("date", "commit", *row), {**stamp, **row})
    print(f"appended {len(rows)} rows to {RESULTS}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
