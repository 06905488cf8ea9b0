"""Environment configuration and the named scenario presets."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Literal

from runtime.config import Config, ConfigError, doc


@dataclasses.dataclass(frozen=True)
class RewardConfig(Config):
    """Handcrafted reward (DSRNN-style shaping by default; see docs/environment.md)."""

    success: float = field(default=10.0, metadata=doc("reward for reaching the goal"))
    collision: float = field(default=-20.0, metadata=doc("reward for colliding with a human"))
    timeout: float = field(default=0.0, metadata=doc("reward when the time limit ends the episode"))
    discomfort_dist: float = field(
        default=0.25, metadata=doc("the handcrafted reward's discomfort zone (m, surface to surface; CrowdNav's "
                                   "name); the metrics' d_u is env.discomfort_dist")
    )
    discomfort_factor: float = field(
        default=10.0, metadata=doc("discomfort penalty = factor * (d - discomfort_dist) * time_step")
    )
    progress: float = field(
        default=2.0, metadata=doc("shaping weight on the decrease of the distance to the goal (m)")
    )

    @property
    def outcome_only(self) -> bool:
        """Whether only the episode's end pays (no progress shaping, no discomfort penalty): a sparse reward."""
        return self.progress == 0 and self.discomfort_factor == 0

    def validate(self) -> None:
        self._require(self.discomfort_dist >= 0, "discomfort_dist", "must be >= 0")
        self._require(self.discomfort_factor >= 0, "discomfort_factor", "must be >= 0")
        for name in ("success", "collision", "timeout", "progress"):
            self._require(math.isfinite(getattr(self, name)), name, "must be finite")


# The sparse, outcome-only control of the paper's claims (issue 29): CrowdNav's outcome values (an arrival +1, a
# collision -0.25), a timeout 0 and nothing between; SAC sees no progress and no discomfort, only how an episode ends.
SPARSE_REWARD = {"success": 1.0, "collision": -0.25, "timeout": 0.0, "progress": 0.0, "discomfort_factor": 0.0}


@dataclasses.dataclass(frozen=True)
class EnvConfig(Config):
    """Crowd-navigation environment (CrowdNav-compatible semantics)."""

    scenario: Literal["circle_crossing", "square_crossing"] = field(
        default="circle_crossing", metadata=doc("how humans are placed: circle_crossing or square_crossing")
    )
    num_humans: int = field(default=5, metadata=doc("number of humans"))
    circle_radius: float = field(default=4.0, metadata=doc("circle_crossing: radius (m) of the humans' circle"))
    square_width: float = field(default=10.0, metadata=doc("square_crossing: side (m) of the square"))
    goal_distance: float | None = field(
        default=None, metadata=doc("robot start-to-goal distance (m); null = 2 * circle_radius (CrowdNav)")
    )
    arena_size: tuple[float, float] | None = field(
        default=None, metadata=doc("open-space size (width, height) in m, for rendering; null = fit the scenario")
    )
    time_step: float = field(default=0.25, metadata=doc("simulation step (s)"))
    time_limit: float = field(default=25.0, metadata=doc("episode time limit (s); reaching it is a timeout"))
    human_radius: float = field(default=0.3, metadata=doc("human radius (m)"))
    human_v_pref: float = field(default=1.0, metadata=doc("human preferred speed (m/s)"))
    randomize_human_attributes: bool = field(
        default=False, metadata=doc("draw each human's v_pref ~ U(0.5,1.5) and radius ~ U(0.3,0.5)")
    )
    robot_radius: float = field(default=0.3, metadata=doc("robot radius (m)"))
    robot_v_pref: float = field(default=1.0, metadata=doc("robot preferred (= maximum) speed (m/s)"))
    robot_visible: bool = field(default=False, metadata=doc("whether humans' ORCA sees (and avoids) the robot"))
    fov_deg: float = field(default=360.0, metadata=doc("robot field of view in degrees, in (0, 360]"))
    sensor_range: float | None = field(default=None, metadata=doc("max observation distance (m); null = unlimited"))
    history_length: int = field(default=4, metadata=doc("T: observation history window (steps)"))
    observation_frame: Literal["goal", "world"] = field(
        default="goal",
        metadata=doc("frame of observations and actions: 'goal' (robot at origin, x toward goal) or 'world' axes"),
    )
    discomfort_dist: float = field(
        default=0.45, metadata=doc("d_u (m): separation below which a step counts as a discomfort event in "
                                   "info/metrics (F_SC); the scripted teacher's is reward.teacher.discomfort_dist")
    )
    orca_neighbor_dist: float = field(default=10.0, metadata=doc("ORCA neighbour distance (m)"))
    orca_max_neighbors: int = field(default=10, metadata=doc("ORCA max neighbours"))
    orca_time_horizon: float = field(default=5.0, metadata=doc("ORCA time horizon w.r.t. agents (s)"))
    orca_time_horizon_obst: float = field(default=5.0, metadata=doc("ORCA time horizon w.r.t. obstacles (s)"))
    orca_safety_space: float = field(default=0.0, metadata=doc("extra radius (m) ORCA keeps around each human"))
    placement_noise: float = field(
        default=0.5, metadata=doc("circle_crossing: half-width (m, times v_pref) of the uniform start jitter")
    )
    reward: RewardConfig = field(default_factory=RewardConfig, metadata=doc("handcrafted reward"))

    def validate(self) -> None:
        self._require(self.num_humans > 0, "num_humans", "must be > 0")
        self._require(self.num_humans <= 200, "num_humans", "must be <= 200")
        self._require(self.circle_radius > 0, "circle_radius", "must be > 0")
        self._require(self.square_width > 0, "square_width", "must be > 0")
        self._require(self.goal_distance is None or self.goal_distance > 0, "goal_distance", "must be > 0")
        self._require(
            self.arena_size is None or min(self.arena_size) > 0, "arena_size", "sides must be > 0"
        )
        self._require(self.time_step > 0, "time_step", "must be > 0")
        self._require(self.time_limit >= self.time_step, "time_limit", "must be >= time_step")
        for name in ("human_radius", "human_v_pref", "robot_radius", "robot_v_pref"):
            self._require(getattr(self, name) > 0, name, "must be > 0")
        self._require(0 < self.fov_deg <= 360, "fov_deg", "must be in (0, 360]")
        self._require(self.sensor_range is None or self.sensor_range > 0, "sensor_range", "must be > 0")
        self._require(1 <= self.history_length <= 64, "history_length", "must be in [1, 64]")
        self._require(self.discomfort_dist >= 0, "discomfort_dist", "must be >= 0")
        self._require(self.orca_neighbor_dist > 0, "orca_neighbor_dist", "must be > 0")
        self._require(self.orca_max_neighbors > 0, "orca_max_neighbors", "must be > 0")
        self._require(self.orca_time_horizon > 0, "orca_time_horizon", "must be > 0")
        self._require(self.orca_time_horizon_obst > 0, "orca_time_horizon_obst", "must be > 0")
        self._require(self.orca_safety_space >= 0, "orca_safety_space", "must be >= 0")
        self._require(self.placement_noise >= 0, "placement_noise", "must be >= 0")
        if self.scenario == "circle_crossing":
            # Humans need room on the circle: circumference vs. summed diameters.
            max_radius = 0.5 if self.randomize_human_attributes else self.human_radius
            if 2 * math.pi * self.circle_radius < self.num_humans * 2 * max_radius * 1.2:
                raise ConfigError(
                    f"num_humans: {self.num_humans} humans do not fit on a circle of radius "
                    f"{self.circle_radius} m; raise circle_radius or lower num_humans"
                )

    @property
    def robot_goal_distance(self) -> float:
        return self.goal_distance if self.goal_distance is not None else 2.0 * self.circle_radius

    @property
    def max_steps(self) -> int:
        return math.ceil(self.time_limit / self.time_step - 1e-9)


PRESETS: dict[str, dict] = {
    # CrowdNav's env.config defaults.
    "crowdnav": {},
    # The NaviSTAR paper's open space: 22 m x 20 m, humans on an 8 m circle, 18 m goal distance.
    "paper": {
        "num_humans": 10,
        "circle_radius": 8.0,
        "goal_distance": 18.0,
        "arena_size": [22.0, 20.0],
        "time_limit": 50.0,
    },
}
for _n in (10, 15, 20):
    PRESETS[f"paper-{_n}h"] = {**PRESETS["paper"], "num_humans": _n}
for _fov in (90, 180, 360):
    PRESETS[f"paper-fov{_fov}"] = {**PRESETS["paper"], "fov_deg": float(_fov)}


def preset(name: str, **overrides) -> EnvConfig:
    """An EnvConfig from a named preset, with field overrides."""
    if name not in PRESETS:
        raise ConfigError(f"preset: unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return EnvConfig.from_dict({**PRESETS[name], **overrides})
