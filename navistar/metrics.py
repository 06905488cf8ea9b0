"""Navigation metrics over a set of finished episodes, including the paper's social score F_SC.

The paper's F_SC (NaviSTAR §IV) is ambiguous; this module implements its plausible readings
(``FSC_READINGS``, docs/metrics.md) behind one switch, the default being the one that reproduces the
paper's ORCA row best:

    F_SC   = 100 * [ v * F_time + (1 - v) * F_scc - v' * FF ]     (v = 0.35, v' = 0.25 as a penalty)
    FF     = (collisions + timeouts) / K
    F_time = 1 - mean_k (t_k - t_min) / (t_max - t_min)           over the K1 successes;
             t_min, t_max = fastest / slowest success;
             F_time = 1 if t_max == t_min, 0 if K1 == 0
    F_scc  = 1 - 1/2 * [ mean_{k in U} sigmoid(d_u * dt_k / integral_k(dis dt) - 1) + term ]
             U = episodes with at least one uncomfortable step (separation < d_u), K2 = |U|;
             "episode" (default): the integral and dt_k run over the whole episode (ratio d_u / mean
             separation of its steps), term K2 / K; "uncomfortable": over its uncomfortable steps only;
             "literal" / "episode-literal": term K1 / K2 as printed;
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


# The readings of the paper's F_scc (docs/metrics.md, "Readings"): where the integral and dt run, and what the
# second bracket term is.
#   uncomfortable: over the episode's uncomfortable steps; term K2 / K                      (F_SC in [-25, 100])
#   episode:       over the whole episode (mean separation of every step); term K2 / K       (F_SC in [-25, 100])
#   literal:       over the uncomfortable steps; term K1 / K2 as printed (unbounded below)
#   episode-literal: over the whole episode; term K1 / K2
FSC_READINGS = ("uncomfortable", "episode", "literal", "episode-literal")
DEFAULT_FSC_READING = "episode"  # closest to the paper's ORCA row (bench/fsc_readings.py, docs/metrics.md)


def _episode_intensity(e: EpisodeSummary, d_u: float) -> float:
    """sigmoid(d_u * T / integral(dis dt) - 1) over the whole episode (d_u / mean separation of its steps)."""
    if e.separation_sum <= 0:
        return 1.0
    return _sigmoid(d_u * e.length / e.separation_sum - 1.0)


def _scc_parts(episodes: Sequence[EpisodeSummary], d_u: float, reading: str) -> tuple[float | None, float | None]:
    """F_scc's two bracket terms under ``reading``: the mean sigmoid over U and the second term (None, None
    when no episode has an uncomfortable step)."""
    if reading not in FSC_READINGS:
        raise ValueError(f"social score reading: must be one of {', '.join(FSC_READINGS)}, got {reading!r}")
    uncomfortable = [e for e in episodes if e.discomfort_steps > 0]
    if not uncomfortable:
        return None, None
    if reading.startswith("episode"):
        intensity = float(np.mean([_episode_intensity(e, d_u) for e in uncomfortable]))
    else:
        intensity = float(np.mean([discomfort_intensity(e.discomfort_steps, e.discomfort_separation_sum, d_u)
                                   for e in uncomfortable]))
    if reading.endswith("literal"):
        term = sum(e.outcome == "success" for e in episodes) / len(uncomfortable)  # K1 / K2 as printed
    else:
        term = len(uncomfortable) / len(episodes)
    return intensity, term


def social_compliance_score(episodes: Sequence[EpisodeSummary], d_u: float,
                            reading: str = DEFAULT_FSC_READING) -> float:
    """F_scc under ``reading`` (FSC_READINGS): 1 when no episode has an uncomfortable step."""
    intensity, term = _scc_parts(episodes, d_u, reading)
    if intensity is None or term is None:
        return 1.0
    return float(1.0 - 0.5 * (intensity + term))


def social_terms(episodes: Sequence[EpisodeSummary], d_u: float = 0.45,
                 reading: str = DEFAULT_FSC_READING) -> dict[str, float | None]:
    """F_SC's terms under ``reading`` (docs/metrics.md, "The top end"): F_time, F_scc, F_scc's mean sigmoid
    over U (``intensity``) and second term (``scc_term``; both None when U is empty), K2 / K (``uncomfortable_share``)
    and FF (``failure_rate``)."""
    if not episodes:
        raise ValueError("social_terms: no episodes")
    intensity, term = _scc_parts(episodes, d_u, reading)
    return {"f_time": time_score([e.nav_time for e in episodes if e.outcome == "success"]),
            "f_scc": social_compliance_score(episodes, d_u, reading), "intensity": intensity, "scc_term": term,
            "uncomfortable_share": sum(e.discomfort_steps > 0 for e in episodes) / len(episodes),
            "failure_rate": sum(e.outcome != "success" for e in episodes) / len(episodes)}


def social_score(
    episodes: Sequence[EpisodeSummary], d_u: float = 0.45, v: float = SOCIAL_V, v_penalty: float = SOCIAL_V_PENALTY,
    reading: str = DEFAULT_FSC_READING,
) -> float:
    """F_SC (in [-100 * v_penalty, 100] but for the literal readings); see the module docstring."""
    if not episodes:
        raise ValueError("social_score: no episodes")
    if not 0.0 <= v <= 1.0:
        raise ValueError(f"social_score: v must be in [0, 1], got {v}")
    if v_penalty < 0:
        raise ValueError(f"social_score: v_penalty is a penalty magnitude and must be >= 0, got {v_penalty}")
    failures = sum(e.outcome != "success" for e in episodes) / len(episodes)
    f_time = time_score([e.nav_time for e in episodes if e.outcome == "success"])
    f_scc = social_compliance_score(episodes, d_u, reading)
    return 100.0 * (v * f_time + (1.0 - v) * f_scc - v_penalty * failures)


def summarize(episodes: Sequence[EpisodeSummary], d_u: float = 0.45,
              reading: str = DEFAULT_FSC_READING) -> dict[str, float | int | None]:
    """All evaluation figures; values that do not exist (e.g. nav_time without successes) are None.

    ``social_score`` is F_SC under ``reading``; ``social_score_<reading>`` gives every reading."""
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
        "social_score": social_score(episodes, d_u=d_u, reading=reading),
        **{f"social_score_{r}": social_score(episodes, d_u=d_u, reading=r) for r in FSC_READINGS},
    }
