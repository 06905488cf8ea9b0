"""Robot-centric observation: layout, gymnasium space and the vectorised builder.

Layout (T = history_length, N = num_humans; slot T-1 is the newest step):

``agents``  float32 (T, N+1, 5)
    Per agent and step: [px, py, vx, vy, radius] in the observation frame.
    Agent 0 is the robot itself, agents 1..N the humans. Entries that are not
    visible are all zeros.
``visible`` int8 (T, N+1)
    1 where the agent was observable at that step: the robot always; a human
    when its centre was inside the FOV wedge (and sensor range). Steps before
    the episode began are 0 ("not yet seen").
``robot``   float32 (8,)
    [gx, gy, vx, vy, v_pref, radius, cos(heading), sin(heading)]: the goal
    relative to the robot, the robot's velocity, preferred speed, radius and
    heading, in the observation frame.

Observation frame: origin at the robot's current position; with
``observation_frame="goal"`` the x-axis points from the robot to its goal
(CrowdNav's rotation), with ``"world"`` the world axes are kept. Actions
``[vx, vy]`` are read in the same frame.
"""

from __future__ import annotations

from typing import Protocol

import gymnasium as gym
import numpy as np

from crowd_env.config import EnvConfig


class SimulationState(Protocol):
    """What the builder reads of a simulation (crowd_env.sim.CrowdSimBatch): B envs, N humans, T history slots."""

    num_envs: int
    num_humans: int
    robot_pos: np.ndarray  # (B, 2) world frame
    robot_vel: np.ndarray  # (B, 2)
    robot_goal: np.ndarray  # (B, 2)
    robot_heading: np.ndarray  # (B,)
    hist_pos: np.ndarray  # (B, T, N+1, 2)
    hist_vel: np.ndarray  # (B, T, N+1, 2)
    hist_visible: np.ndarray  # (B, T, N+1) bool
    agent_radius: np.ndarray  # (B, N+1)

AGENT_FEATURES = ("px", "py", "vx", "vy", "radius")
ROBOT_FEATURES = ("gx", "gy", "vx", "vy", "v_pref", "radius", "cos_heading", "sin_heading")
_BOUND = 1e4  # positions are bounded in practice; the space only needs to be finite-ish


def observation_space(cfg: EnvConfig) -> gym.spaces.Dict:
    T, n = cfg.history_length, cfg.num_humans + 1
    return gym.spaces.Dict(
        {
            "agents": gym.spaces.Box(-_BOUND, _BOUND, (T, n, len(AGENT_FEATURES)), np.float32),
            # A 0/1 int8 Box rather than MultiBinary: TorchRL's GymWrapper cannot convert a 2-D MultiBinary.
            "visible": gym.spaces.Box(0, 1, (T, n), np.int8),
            "robot": gym.spaces.Box(-_BOUND, _BOUND, (len(ROBOT_FEATURES),), np.float32),
        }
    )


def action_space(cfg: EnvConfig) -> gym.spaces.Box:
    v = cfg.robot_v_pref
    return gym.spaces.Box(-v, v, (2,), np.float32)


class ObservationBuilder:
    """Turns the simulator's world-frame history into observations for a set of envs."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg

    def frame_angle(self, sim: SimulationState, envs: np.ndarray | None = None) -> np.ndarray:
        """Rotation (rad) of the observation frame w.r.t. the world, per env."""
        envs = np.arange(sim.num_envs) if envs is None else envs
        if self.cfg.observation_frame == "world":
            return np.zeros(len(envs))
        to_goal = sim.robot_goal[envs] - sim.robot_pos[envs]
        return np.arctan2(to_goal[:, 1], to_goal[:, 0])

    def build(self, sim: SimulationState, envs: np.ndarray) -> dict[str, np.ndarray]:
        angle = self.frame_angle(sim, envs)
        cos, sin = np.cos(angle)[:, None, None], np.sin(angle)[:, None, None]
        origin = sim.robot_pos[envs][:, None, None, :]
        rel = sim.hist_pos[envs] - origin
        vel = sim.hist_vel[envs]
        visible = sim.hist_visible[envs]
        T = self.cfg.history_length
        agents = np.empty((len(envs), T, sim.num_humans + 1, 5), dtype=np.float32)
        # Rotate world vectors by -angle into the observation frame.
        agents[..., 0] = cos * rel[..., 0] + sin * rel[..., 1]
        agents[..., 1] = -sin * rel[..., 0] + cos * rel[..., 1]
        agents[..., 2] = cos * vel[..., 0] + sin * vel[..., 1]
        agents[..., 3] = -sin * vel[..., 0] + cos * vel[..., 1]
        agents[..., 4] = sim.agent_radius[envs][:, None, :]
        agents *= visible[..., None]

        c, s = cos[:, 0, 0], sin[:, 0, 0]
        goal = sim.robot_goal[envs] - sim.robot_pos[envs]
        rv = sim.robot_vel[envs]
        heading = sim.robot_heading[envs] - angle
        robot = np.stack(
            [
                c * goal[:, 0] + s * goal[:, 1], -s * goal[:, 0] + c * goal[:, 1],
                c * rv[:, 0] + s * rv[:, 1], -s * rv[:, 0] + c * rv[:, 1],
                np.full(len(envs), self.cfg.robot_v_pref), np.full(len(envs), self.cfg.robot_radius),
                np.cos(heading), np.sin(heading),
            ],
            axis=-1,
        ).astype(np.float32)
        return {"agents": agents, "visible": visible.astype(np.int8), "robot": robot}
