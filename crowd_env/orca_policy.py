"""The ORCA robot baseline: the robot steers toward its goal with ORCA.

It acts from observations only (what it can see, in the observation frame):
each step it solves ORCA for the robot against the visible humans, treating
their last observed velocities as current, like CrowdNav's ORCA policy. It
uses the same ORCA parameters as the humans.
"""

from __future__ import annotations

import numpy as np
import pyrvo

from crowd_env.config import EnvConfig
from crowd_env.sim import ORCA_RADIUS_PAD, preferred_velocity


class OrcaPolicy:
    """Batched callable ``obs -> actions (B, 2)`` in the observation frame."""

    def __init__(self, config: EnvConfig, safety_space: float = 0.0) -> None:
        self.config = config
        self.safety_space = safety_space

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        robot, agents, visible = obs["robot"], obs["agents"], obs["visible"]
        return np.stack([self._act(robot[b], agents[b, -1], visible[b, -1]) for b in range(len(robot))])

    def _act(self, robot: np.ndarray, agents_now: np.ndarray, visible_now: np.ndarray) -> np.ndarray:
        cfg = self.config
        v_pref = float(robot[4])
        sim = pyrvo.RVOSimulator(
            cfg.time_step, cfg.orca_neighbor_dist, cfg.orca_max_neighbors, cfg.orca_time_horizon,
            cfg.orca_time_horizon_obst, float(robot[5]) + ORCA_RADIUS_PAD + self.safety_space, v_pref,
        )
        sim.add_agent((0.0, 0.0))
        sim.set_agent_velocity(0, (float(robot[2]), float(robot[3])))
        sim.set_agent_pref_velocity(0, tuple(preferred_velocity(robot[:2].astype(np.float64), v_pref).tolist()))
        for j in np.flatnonzero(visible_now[1:]) + 1:
            px, py, vx, vy, radius = (float(x) for x in agents_now[j])
            k = sim.add_agent((px, py))
            sim.set_agent_radius(k, radius + ORCA_RADIUS_PAD)
            sim.set_agent_velocity(k, (vx, vy))
            sim.set_agent_pref_velocity(k, (vx, vy))
            sim.set_agent_max_speed(k, max(float(np.hypot(vx, vy)), 1e-3))
        sim.do_step()
        return np.array(sim.get_agent_velocity(0).to_tuple())


class StandStillPolicy:
    """The robot that never moves: zero velocity every step (a floor for Table I's rows).

    It cannot collide by its own motion (the humans, unaware of it, may still walk into it) and never
    arrives, so it times out; its social score shows what a reading of F_SC gives to doing nothing."""

    def __init__(self, config: EnvConfig) -> None:
        self.config = config

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.zeros((len(obs["robot"]), 2), dtype=np.float32)
