"""Navigation metrics over a set of finished episodes, including the paper's social score F_SC.

The paper's F_SC (NaviSTAR §IV) is ambiguous; this module implements one
precise reading, documented in docs/metrics.md:

    F_SC   = 100 * [ v * F_time + (1 - v) * F_scc - v' * FF ]     (v = 0.35, v' = 0.25 as a penalty)
    FF     = (collisions + timeouts) / K
    F_time = 1 - mean_k (t_k - t_min) / (t_max - t_min)           over the K1 successes;
             t_min, t_max = fastest / slowest success;
             F_time = 1 if t_max == t_min, 0 if K1 == 0
    F_scc  = 1 - 1/2 * [ mean_{k in U} sigmoid(d_u * dt_k / integral_k(dis dt) - 1) + K2 / K ]
             U = episodes with at least one uncomfortable step (separation < d_u), K2 = |U|;
             the integral and dt_k run over that episode's uncomfortable steps, so the
             ratio is d_u / (mean separation while uncomfortable) >= 1;
             F_scc = 1 if K2 == 0; a zero mean separation gives sigmoid(inf) = 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from crowd_env.sim import EpisodeSummary

SOCIAL_V = 0.35
SOCIAL_V_PENALTY = 0.25


def _sigmoid(x: float) -> float:
    if x == math.inf:
        return 1.0
    return 1.0 / (1.0 + math.exp(-x))


def time_score(success_times: Sequence[float]) -> float:
    """F_time in [0, 1]: 1 when every success is as fast as the fastest one."""
    if len(success_times) == 0:
        return 0.0
    t = np.asarray(success_times, dtype=float)
    span = t.max() - t.min()
    if span <= 0:
        return 1.0
    return float(1.0 - np.mean((t - t.min()) / span))


def discomfort_intensity(discomfort_steps: int, separation_sum: float, d_u: float) -> float:
    """sigmoid(d_u * dt / integral(dis dt) - 1) for one episode's uncomfortable steps, in [0.5, 1]."""
    if discomfort_steps <= 0:
        raise ValueError("discomfort_intensity: needs at least one uncomfortable step")
    if separation_sum <= 0:
        return 1.0
    return _sigmoid(d_u * discomfort_steps / separation_sum - 1.0)


def social_compliance_score(episodes: Sequence[EpisodeSummary], d_u: float) -> float:
    """F_scc in [0, 1]: 1 when no episode has an uncomfortable step."""
    uncomfortable = [e for e in episodes if e.discomfort_steps > 0]
    if not uncomfortable:
        return 1.0
    intensity = np.mean([discomfort_intensity(e.discomfort_steps, e.discomfort_separation_sum, d_u)
                         for e in uncomfortable])
    return float(1.0 - 0.5 * (intensity + len(uncomfortable) / len(episodes)))


def social_score(
    episodes: Sequence[EpisodeSummary], d_u: float = 0.45, v: float = SOCIAL_V, v_penalty: float = SOCIAL_V_PENALTY
) -> float:
    """F_SC in [-100 * v_penalty, 100]; see the module docstring."""
    if not episodes:
        raise ValueError("social_score: no episodes")
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"social_score: v must be in [0, 1], got {v}")
    if v_penalty < 0:
        raise ValueError(f"social_score: v_penalty is a penalty magnitude and must be >= 0, got {v_penalty}")
    failures = sum(e.outcome != "success" for e in episodes) / len(episodes)
    f_time = time_score([e.nav_time for e in episodes if e.outcome == "success"])
    f_scc = social_compliance_score(episodes, d_u)
    return 100.0 * (v * f_time + (1.0 - v) * f_scc - v_penalty * failures)


def summarize(episodes: Sequence[EpisodeSummary], d_u: float = 0.45) -> dict[str, float | int | None]:
    """All evaluation figures; values that do not exist (e.g. nav_time without successes) are None."""
    if not episodes:
        raise ValueError("summarize: no episodes")
    k = len(episodes)
    successes = [e for e in episodes if e.outcome == "success"]
    total_steps = sum(e.length for e in episodes)
    disc_steps = sum(e.discomfort_steps for e in episodes)

    def mean_or_none(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    return {
        "episodes": k,
        "success_rate": len(successes) / k,
        "collision_rate": sum(e.outcome == "collision" for e in episodes) / k,
        "timeout_rate": sum(e.outcome == "timeout" for e in episodes) / k,
        "nav_time": mean_or_none([e.nav_time for e in successes]),
        "path_length": mean_or_none([e.path_length for e in successes]),
        "discomfort_frequency": disc_steps / total_steps,
        "discomfort_separation": (sum(e.discomfort_separation_sum for e in episodes) / disc_steps
                                  if disc_steps else None),
        "min_separation": float(np.mean([e.min_separation for e in episodes])),
        "return": float(np.mean([e.episode_return for e in episodes])),
        "social_score": social_score(episodes, d_u=d_u),
    }
