"""Initial placement of the robot and the humans for each scenario."""

from __future__ import annotations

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


def _is_free(point: np.ndarray, radius: float, others: list[tuple[np.ndarray, float]], margin: float) -> bool:
    return all(np.linalg.norm(point - p) >= radius + r + margin for p, r in others)


def generate_layout(cfg: EnvConfig, rng: np.random.Generator) -> Layout:
    """Place the robot on the y-axis below the origin with its goal mirrored above, then the humans.

    A human's start and goal must keep ``discomfort margin`` clear of every start
    and goal already placed (the robot's included), as in CrowdNav; failed
    draws are redrawn.
    """
    half = cfg.robot_goal_distance / 2
    robot_pos = np.array([0.0, -half])
    robot_goal = np.array([0.0, half])
    radius, v_pref = _human_attributes(cfg, rng)
    margin = cfg.reward.discomfort_dist
    occupied = [(robot_pos, cfg.robot_radius), (robot_goal, cfg.robot_radius)]
    starts, goals = [], []
    for i in range(cfg.num_humans):
        for _ in range(_MAX_TRIES):
            start, goal = _draw_human(cfg, rng, v_pref[i])
            if _is_free(start, radius[i], occupied, margin) and _is_free(goal, radius[i], occupied, margin):
                break
        else:
            raise RuntimeError(
                f"could not place human {i} of {cfg.num_humans} without overlap after {_MAX_TRIES} "
                f"tries; the scenario is too crowded (raise circle_radius/square_width)"
            )
        starts.append(start)
        goals.append(goal)
        occupied += [(start, radius[i]), (goal, radius[i])]
    return Layout(robot_pos, robot_goal, np.array(starts), np.array(goals), radius, v_pref)


def _draw_human(cfg: EnvConfig, rng: np.random.Generator, v_pref: float) -> tuple[np.ndarray, np.ndarray]:
    if cfg.scenario == "circle_crossing":
        angle = rng.uniform(0.0, 2 * np.pi)
        noise = rng.uniform(-cfg.placement_noise, cfg.placement_noise, 2) * v_pref
        start = cfg.circle_radius * np.array([np.cos(angle), np.sin(angle)]) + noise
        return start, -start
    # square_crossing: start on one side (x < 0 or x > 0), goal on the other side.
    side = 1.0 if rng.random() > 0.5 else -1.0
    w = cfg.square_width
    start = np.array([side * rng.random() * w / 2, (rng.random() - 0.5) * w])
    goal = np.array([-side * rng.random() * w / 2, (rng.random() - 0.5) * w])
    return start, goal
