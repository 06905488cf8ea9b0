"""Initial placement of the robot and the humans for each scenario."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from crowd_env.config import EnvConfig

_MAX_TRIES = 10_000


@dataclass
class Layout:
    """Start state of one episode (world frame)."""

    robot_pos: np.ndarray  # (2,)
    robot_goal: np.ndarray  # (2,)
    human_pos: np.ndarray  # (N, 2)
    human_goal: np.ndarray  # (N, 2)
    human_radius: np.ndarray  # (N,)
    human_v_pref: np.ndarray  # (N,)


def _human_attributes(cfg: EnvConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = cfg.num_humans
    if cfg.randomize_human_attributes:
        return rng.uniform(0.3, 0.5, n), rng.uniform(0.5, 1.5, n)
    return np.full(n, cfg.human_radius), np.full(n, cfg.human_v_pref)


def _is_free(x: float, y: float, radius: float, occupied: list[tuple[float, float, float]], margin: float) -> bool:
    # Plain floats: for ~20 discs this beats numpy's per-call overhead several times over.
    return all(math.hypot(x - ox, y - oy) - orad - radius >= margin for ox, oy, orad in occupied)


def generate_layout(cfg: EnvConfig, rng: np.random.Generator) -> Layout:
    """Place the robot on the y-axis below the origin with its goal mirrored above, then the humans.

    A human's start and goal must keep ``reward.discomfort_dist`` clear of every
    start and goal already placed (the robot's included), as in CrowdNav;
    failed draws are redrawn.
    """
    half = cfg.robot_goal_distance / 2
    radius, v_pref = _human_attributes(cfg, rng)
    margin = cfg.reward.discomfort_dist
    n = cfg.num_humans
    occupied = [(0.0, -half, cfg.robot_radius), (0.0, half, cfg.robot_radius)]
    starts, goals = np.empty((n, 2)), np.empty((n, 2))
    for i in range(n):
        r = float(radius[i])
        for _ in range(_MAX_TRIES):
            sx, sy, gx, gy = _draw_human(cfg, rng.random(5), float(v_pref[i]))
            if _is_free(sx, sy, r, occupied, margin) and _is_free(gx, gy, r, occupied, margin):
                break
        else:
            raise RuntimeError(
                f"could not place human {i} of {n} without overlap after {_MAX_TRIES} "
                f"tries; the scenario is too crowded (raise circle_radius/square_width)"
            )
        starts[i], goals[i] = (sx, sy), (gx, gy)
        occupied += [(sx, sy, r), (gx, gy, r)]
    return Layout(np.array([0.0, -half]), np.array([0.0, half]), starts, goals, radius, v_pref)


def _draw_human(cfg: EnvConfig, u: np.ndarray, v_pref: float) -> tuple[float, float, float, float]:
    """One candidate (start x, start y, goal x, goal y) from five uniform numbers ``u``."""
    u0, u1, u2, u3, u4 = u.tolist()
    if cfg.scenario == "circle_crossing":
        angle = 2 * math.pi * u0
        noise = cfg.placement_noise * v_pref
        sx = cfg.circle_radius * math.cos(angle) + (2 * u1 - 1) * noise
        sy = cfg.circle_radius * math.sin(angle) + (2 * u2 - 1) * noise
        return sx, sy, -sx, -sy
    # square_crossing: start on one side (x < 0 or x > 0), goal on the other side.
    side = 1.0 if u0 > 0.5 else -1.0
    w = cfg.square_width
    return side * u1 * w / 2, (u2 - 0.5) * w, -side * u3 * w / 2, (u4 - 0.5) * w
