"""Batched crowd simulator: B independent episodes stepped together.

Everything except the ORCA solve is vectorised over the batch with numpy; the
only per-human Python work is the unavoidable RVO2 binding calls (set a
preferred velocity, read back the new position). Each environment has its own
RVO2 simulator, so a batched episode is bit-identical to the same case run
alone. The gymnasium environment (:mod:`crowd_env.env`) is this batch with B=1.

Outcomes are checked in the order collision, success, timeout (see
docs/environment.md for how this differs from CrowdNav's order).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from crowd_env.cases import Case, CaseCounter
from crowd_env.config import EnvConfig
from crowd_env.observation import ObservationBuilder
from crowd_env.scenarios import Layout, generate_layout

try:
    import pyrvo
except ImportError as _err:  # pragma: no cover - exercised only on broken installs
    raise ImportError(
        "crowd_env needs the RVO2 bindings 'pyrvo'. Install them with "
        "`pip install --no-deps pyrvo==0.4.3` (scripts/install.sh does this)."
    ) from _err

RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision", TIMEOUT: "timeout"}
REWARD_COMPONENTS = ("success", "collision", "timeout", "discomfort", "progress")
ORCA_RADIUS_PAD = 0.01  # CrowdNav pads every ORCA radius by 1 cm
GOAL_SLOWDOWN_M = 1.0  # CrowdNav's ORCA: within this distance of the goal the preferred speed is the distance


def preferred_velocity(to_goal: np.ndarray, v_pref: np.ndarray | float) -> np.ndarray:
    """ORCA's preferred velocity toward the goal, CrowdNav's rule (crowd_sim/envs/policy/orca.py): full speed
    beyond ``GOAL_SLOWDOWN_M`` of the goal, within it the vector to the goal itself (speed = distance in m/s),
    both capped at ``v_pref``. CrowdNav's full speed is 1 m/s, its agents' v_pref; here it is v_pref.
    ``to_goal`` is (..., 2); ``v_pref`` broadcasts over its leading dimensions."""
    dist = np.linalg.norm(to_goal, axis=-1)
    speed = np.minimum(v_pref, np.where(dist > GOAL_SLOWDOWN_M, np.inf, dist))
    return to_goal * (speed / np.maximum(dist, 1e-9))[..., None]


@dataclass
class EpisodeSummary:
    """Statistics of one finished episode (what the evaluator and actors report)."""

    case: Case
    outcome: str
    length: int  # steps
    nav_time: float  # s
    episode_return: float
    path_length: float  # m, robot
    min_separation: float  # m, smallest surface-to-surface robot-human distance
    discomfort_steps: int  # steps with separation < config.discomfort_dist
    discomfort_separation_sum: float  # sum of separations (m) over those steps
    time_step: float
    goal_distance: float
    separation_sum: float = 0.0  # sum over every step of the nearest separation (m, clipped at 0)


@dataclass
class BatchStep:
    """Result of one batched step. ``obs`` is the observation reached by the step (terminal
    observations included); after auto-reset, :attr:`CrowdSimBatch.obs` holds the new starts."""

    obs: dict[str, np.ndarray]
    reward: np.ndarray  # (B,)
    terminated: np.ndarray  # (B,) collision or success
    truncated: np.ndarray  # (B,) timeout
    outcome: np.ndarray  # (B,) RUNNING/SUCCESS/COLLISION/TIMEOUT
    min_separation: np.ndarray  # (B,) this step
    discomfort: np.ndarray  # (B,) bool
    reward_components: dict[str, np.ndarray]
    episodes: list[tuple[int, EpisodeSummary]] = field(default_factory=list)  # (env index, summary)


def _closest_distance_to_origin(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Distance from the origin to segments p0->p1 (arrays (..., 2))."""
    d = p1 - p0
    dd = np.einsum("...i,...i->...", d, d)
    t = np.where(dd > 0, -np.einsum("...i,...i->...", p0, d) / np.where(dd > 0, dd, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = p0 + t[..., None] * d
    return np.sqrt(np.einsum("...i,...i->...", closest, closest))


def _rotation(angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.cos(angle), np.sin(angle)


class CrowdSimBatch:
    """B crowd-navigation episodes; see module docstring.

    Args:
        config: environment configuration.
        num_envs: batch size B.
        cases: callable returning the next :class:`Case` (default: training stream from ``seed``).
        seed: run seed for the default training stream.
        autoreset: reset finished episodes inside :meth:`step` with the next case.
        record: keep world-frame trajectories (for rendering) in :attr:`trajectories`.
    """

    def __init__(
        self,
        config: EnvConfig,
        num_envs: int = 1,
        cases: Callable[[], Case] | None = None,
        seed: int = 0,
        autoreset: bool = True,
        record: bool = False,
    ) -> None:
        if num_envs <= 0:
            raise ValueError(f"num_envs: must be > 0, got {num_envs}")
        self.config = config
        self.num_envs = B = num_envs
        self.next_case = cases or CaseCounter("train", 0, seed)
        self.autoreset = autoreset
        self.record = record
        N, T = config.num_humans, config.history_length
        self.num_humans = N
        self.observer = ObservationBuilder(config)
        self._sims: list = [None] * B
        self.cases: list[Case | None] = [None] * B
        self.human_pos = np.zeros((B, N, 2))
        self.human_vel = np.zeros((B, N, 2))
        self.human_goal = np.zeros((B, N, 2))
        self.human_radius = np.zeros((B, N))
        self.human_v_pref = np.zeros((B, N))
        self.robot_pos = np.zeros((B, 2))
        self.robot_vel = np.zeros((B, 2))
        self.robot_goal = np.zeros((B, 2))
        self.robot_heading = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        # History of world-frame states, slot T-1 newest; agent 0 is the robot.
        self.hist_pos = np.zeros((B, T, N + 1, 2))
        self.hist_vel = np.zeros((B, T, N + 1, 2))
        self.hist_visible = np.zeros((B, T, N + 1), dtype=bool)
        self.agent_radius = np.zeros((B, N + 1))
        # Episode accumulators.
        self._return = np.zeros(B)
        self._path = np.zeros(B)
        self._min_sep = np.full(B, np.inf)
        self._disc_steps = np.zeros(B, dtype=np.int64)
        self._disc_sum = np.zeros(B)
        self._sep_sum = np.zeros(B)
        self.trajectories: list[list[dict]] = [[] for _ in range(B)]
        self.obs: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ reset
    def reset(self, cases: Sequence[Case] | None = None) -> dict[str, np.ndarray]:
        """Start a new episode in every environment (given cases, or the next ones)."""
        if cases is not None and len(cases) != self.num_envs:
            raise ValueError(f"cases: expected {self.num_envs} cases, got {len(cases)}")
        for b in range(self.num_envs):
            self._reset_env(b, cases[b] if cases is not None else self.next_case())
        self.obs = self.observer.build(self, np.arange(self.num_envs))
        return self.obs

    def place(self, b: int, layout: Layout, case: Case | None = None) -> dict[str, np.ndarray]:
        """Start env ``b`` from an explicit layout (constructed scenarios, tests); returns all observations."""
        if layout.human_pos.shape != (self.num_humans, 2):
            raise ValueError(f"layout.human_pos: expected shape ({self.num_humans}, 2), got {layout.human_pos.shape}")
        self._start_episode(b, layout, case or Case("train", 0))
        self.obs = self.observer.build(self, np.arange(self.num_envs))
        return self.obs

    def _reset_env(self, b: int, case: Case) -> None:
        self._start_episode(b, generate_layout(self.config, case.rng()), case)

    def _start_episode(self, b: int, layout: Layout, case: Case) -> None:
        cfg = self.config
        self.cases[b] = case
        self.human_pos[b] = layout.human_pos
        self.human_vel[b] = 0.0
        self.human_goal[b] = layout.human_goal
        self.human_radius[b] = layout.human_radius
        self.human_v_pref[b] = layout.human_v_pref
        self.robot_pos[b] = layout.robot_pos
        self.robot_vel[b] = 0.0
        self.robot_goal[b] = layout.robot_goal
        to_goal = layout.robot_goal - layout.robot_pos
        self.robot_heading[b] = math.atan2(to_goal[1], to_goal[0])
        self.steps[b] = 0
        self._return[b] = self._path[b] = self._disc_sum[b] = self._sep_sum[b] = 0.0
        self._disc_steps[b] = 0
        self._min_sep[b] = np.inf
        self._sims[b] = self._make_rvo(b)
        self.agent_radius[b, 0] = cfg.robot_radius
        self.agent_radius[b, 1:] = layout.human_radius
        self.hist_pos[b] = 0.0
        self.hist_vel[b] = 0.0
        self.hist_visible[b] = False
        self._push_history(np.array([b]))
        if self.record:
            self.trajectories[b] = [self._snapshot(b)]

    def _make_rvo(self, b: int):
        cfg = self.config
        sim = pyrvo.RVOSimulator(
            cfg.time_step, cfg.orca_neighbor_dist, cfg.orca_max_neighbors, cfg.orca_time_horizon,
            cfg.orca_time_horizon_obst, cfg.human_radius + ORCA_RADIUS_PAD, cfg.human_v_pref,
        )
        pad = ORCA_RADIUS_PAD + cfg.orca_safety_space
        for i in range(self.num_humans):
            sim.add_agent((float(self.human_pos[b, i, 0]), float(self.human_pos[b, i, 1])))
            sim.set_agent_radius(i, float(self.human_radius[b, i] + pad))
            sim.set_agent_max_speed(i, float(self.human_v_pref[b, i]))
        if cfg.robot_visible:
            sim.add_agent((float(self.robot_pos[b, 0]), float(self.robot_pos[b, 1])))
            sim.set_agent_radius(self.num_humans, cfg.robot_radius + ORCA_RADIUS_PAD)
            sim.set_agent_max_speed(self.num_humans, cfg.robot_v_pref)
        return sim

    # ------------------------------------------------------------------- step
    def world_actions(self, actions: np.ndarray) -> np.ndarray:
        """Validate observation-frame actions (B, 2) and return world-frame velocities within v_pref."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (self.num_envs, 2):
            raise ValueError(f"action: expected shape ({self.num_envs}, 2), got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            bad = np.argwhere(~np.isfinite(actions).all(axis=1)).ravel().tolist()
            raise ValueError(f"action: non-finite (NaN/inf) velocity for env(s) {bad}: {actions[bad].tolist()}")
        cos, sin = _rotation(self.observer.frame_angle(self))
        world = np.stack([cos * actions[:, 0] - sin * actions[:, 1], sin * actions[:, 0] + cos * actions[:, 1]], -1)
        speed = np.linalg.norm(world, axis=1)
        v_max = self.config.robot_v_pref
        scale = np.where(speed > v_max, v_max / np.maximum(speed, 1e-12), 1.0)
        return world * scale[:, None]

    def step(self, actions: np.ndarray) -> BatchStep:
        cfg = self.config
        dt = cfg.time_step
        velocity = self.world_actions(actions)
        old_robot = self.robot_pos.copy()
        old_humans = self.human_pos.copy()
        old_goal_dist = np.linalg.norm(self.robot_goal - old_robot, axis=1)

        self._step_humans(velocity)
        self.robot_pos = old_robot + velocity * dt
        self.robot_vel = velocity
        moving = np.linalg.norm(velocity, axis=1) > 1e-3
        self.robot_heading = np.where(moving, np.arctan2(velocity[:, 1], velocity[:, 0]), self.robot_heading)
        self.steps += 1

        # Closest robot-human approach over the step (both move linearly within it).
        dist = _closest_distance_to_origin(old_humans - old_robot[:, None], self.human_pos - self.robot_pos[:, None])
        separation = (dist - self.human_radius - cfg.robot_radius).min(axis=1)
        goal_dist = np.linalg.norm(self.robot_goal - self.robot_pos, axis=1)
        collision = separation < 0
        success = ~collision & (goal_dist < cfg.robot_radius)
        timeout = ~collision & ~success & (self.steps >= cfg.max_steps)
        outcome = np.select([collision, success, timeout], [COLLISION, SUCCESS, TIMEOUT], RUNNING)

        components = self._reward_components(collision, success, timeout, separation, old_goal_dist - goal_dist)
        reward = sum(components.values())
        discomfort = separation < cfg.discomfort_dist

        self._return += reward
        self._path += np.linalg.norm(velocity, axis=1) * dt
        self._min_sep = np.minimum(self._min_sep, separation)
        self._disc_steps += discomfort
        self._disc_sum += np.where(discomfort, np.maximum(separation, 0.0), 0.0)
        self._sep_sum += np.maximum(separation, 0.0)

        self._push_history(np.arange(self.num_envs))
        if self.record:
            for b in range(self.num_envs):
                self.trajectories[b].append(self._snapshot(b))
        obs = self.observer.build(self, np.arange(self.num_envs))
        done = outcome != RUNNING
        result = BatchStep(
            obs=obs, reward=reward, terminated=collision | success, truncated=timeout, outcome=outcome,
            min_separation=separation, discomfort=discomfort, reward_components=components,
        )
        done_idx = np.flatnonzero(done)
        result.episodes = [(int(b), self._summary(int(b), int(outcome[b]))) for b in done_idx]
        if self.autoreset and done_idx.size:
            for b in done_idx:
                self._reset_env(int(b), self.next_case())
            fresh = self.observer.build(self, done_idx)
            self.obs = {k: v.copy() for k, v in obs.items()}
            for k in self.obs:
                self.obs[k][done_idx] = fresh[k]
        else:
            self.obs = obs
        return result

    def _step_humans(self, robot_velocity: np.ndarray) -> None:
        cfg = self.config
        dt = cfg.time_step
        pref_list = preferred_velocity(self.human_goal - self.human_pos, self.human_v_pref).tolist()
        N = self.num_humans
        positions: list[tuple[float, float]] = []
        for b, sim in enumerate(self._sims):
            prefs = pref_list[b]
            for i in range(N):
                sim.set_agent_pref_velocity(i, prefs[i])
            if cfg.robot_visible:
                rv = (float(robot_velocity[b, 0]), float(robot_velocity[b, 1]))
                sim.set_agent_position(N, (float(self.robot_pos[b, 0]), float(self.robot_pos[b, 1])))
                sim.set_agent_velocity(N, rv)
                sim.set_agent_pref_velocity(N, rv)
            sim.do_step()
            get = sim.get_agent_position
            positions.extend([get(i).to_tuple() for i in range(N)])
        new_pos = np.array(positions).reshape(self.human_pos.shape)
        self.human_vel = (new_pos - self.human_pos) / dt
        self.human_pos = new_pos

    def _reward_components(self, collision, success, timeout, separation, progress) -> dict[str, np.ndarray]:
        r = self.config.reward
        dt = self.config.time_step
        uncomfortable = ~collision & (separation < r.discomfort_dist)
        return {
            "success": np.where(success, r.success, 0.0),
            "collision": np.where(collision, r.collision, 0.0),
            "timeout": np.where(timeout, r.timeout, 0.0),
            "discomfort": np.where(uncomfortable, r.discomfort_factor * (separation - r.discomfort_dist) * dt, 0.0),
            "progress": np.where(collision, 0.0, r.progress * progress),
        }

    # ---------------------------------------------------------------- helpers
    def _push_history(self, envs: np.ndarray) -> None:
        """Shift the history window of ``envs`` and append the current state and visibility."""
        self.hist_pos[envs, :-1] = self.hist_pos[envs, 1:]
        self.hist_vel[envs, :-1] = self.hist_vel[envs, 1:]
        self.hist_visible[envs, :-1] = self.hist_visible[envs, 1:]
        self.hist_pos[envs, -1, 0] = self.robot_pos[envs]
        self.hist_pos[envs, -1, 1:] = self.human_pos[envs]
        self.hist_vel[envs, -1, 0] = self.robot_vel[envs]
        self.hist_vel[envs, -1, 1:] = self.human_vel[envs]
        self.hist_visible[envs, -1, 0] = True
        self.hist_visible[envs, -1, 1:] = self.visible_humans(envs)

    def visible_humans(self, envs: np.ndarray) -> np.ndarray:
        """(len(envs), N) bool: humans whose centre lies in the FOV wedge (and sensor range)."""
        cfg = self.config
        rel = self.human_pos[envs] - self.robot_pos[envs, None]
        dist = np.linalg.norm(rel, axis=2)
        visible = np.ones(dist.shape, dtype=bool)
        if cfg.fov_deg < 360.0:
            heading = np.stack([np.cos(self.robot_heading[envs]), np.sin(self.robot_heading[envs])], -1)
            cos_angle = np.einsum("bni,bi->bn", rel, heading) / np.maximum(dist, 1e-9)
            visible &= cos_angle >= math.cos(math.radians(cfg.fov_deg) / 2) - 1e-12
        if cfg.sensor_range is not None:
            visible &= dist <= cfg.sensor_range
        return visible

    def _summary(self, b: int, outcome: int) -> EpisodeSummary:
        dt = self.config.time_step
        return EpisodeSummary(
            case=self.cases[b], outcome=OUTCOME_NAMES[outcome], length=int(self.steps[b]),
            nav_time=float(self.steps[b] * dt), episode_return=float(self._return[b]),
            path_length=float(self._path[b]), min_separation=float(self._min_sep[b]),
            discomfort_steps=int(self._disc_steps[b]), discomfort_separation_sum=float(self._disc_sum[b]),
            time_step=dt, goal_distance=self.config.robot_goal_distance, separation_sum=float(self._sep_sum[b]),
        )

    def _snapshot(self, b: int) -> dict:
        return {
            "robot_pos": self.robot_pos[b].copy(), "robot_heading": float(self.robot_heading[b]),
            "human_pos": self.human_pos[b].copy(), "visible": self.hist_visible[b, -1, 1:].copy(),
            "time": float(self.steps[b] * self.config.time_step),
        }
