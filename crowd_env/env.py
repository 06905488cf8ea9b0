"""The gymnasium environment: one episode at a time, built on the batched simulator (B=1)."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from crowd_env.cases import Case, CaseCounter
from crowd_env.config import EnvConfig
from crowd_env.observation import action_space, observation_space
from crowd_env.sim import OUTCOME_NAMES, CrowdSimBatch


class CrowdNavEnv(gym.Env):
    """Crowd navigation with ORCA humans (see docs/environment.md).

    ``reset(seed=s)`` starts training case 0 of run seed ``s``; later resets
    without a seed continue that stream, so the same seed replays the same
    episodes. ``reset(options={"case": Case("test", 7)})`` plays one specific
    case. ``info`` carries ``outcome``, ``min_separation``, ``discomfort`` and
    ``reward_components``; at the end of an episode also ``episode`` (an
    :class:`~crowd_env.sim.EpisodeSummary`).
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        cfg = config or EnvConfig()
        if overrides:
            cfg = EnvConfig.from_dict({**cfg.to_dict(), **overrides})
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.config = cfg
        self.render_mode = render_mode
        self.observation_space = observation_space(cfg)
        self.action_space = action_space(cfg)
        self._cases = CaseCounter("train", 0, 0)
        self.sim = CrowdSimBatch(cfg, 1, cases=self._cases, autoreset=False, record=render_mode is not None)
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        case = (options or {}).get("case")
        if case is None:
            if seed is not None:
                self._cases = CaseCounter("train", 0, seed)
            case = self._cases()
        elif not isinstance(case, Case):
            raise TypeError(f"options['case']: expected a crowd_env.Case, got {type(case).__name__}")
        obs = self.sim.reset([case])
        self._done = False
        return _unbatch(obs), {"case": case}

    def step(self, action):
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        result = self.sim.step(np.asarray(action, dtype=np.float64).reshape(1, 2))
        info: dict[str, Any] = {
            "outcome": OUTCOME_NAMES[int(result.outcome[0])],
            "min_separation": float(result.min_separation[0]),
            "discomfort": bool(result.discomfort[0]),
            "reward_components": {k: float(v[0]) for k, v in result.reward_components.items()},
        }
        if result.episodes:
            info["episode"] = result.episodes[0][1]
            self._done = True
        return (
            _unbatch(result.obs), float(result.reward[0]), bool(result.terminated[0]),
            bool(result.truncated[0]), info,
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from crowd_env.render import render_frame

        return render_frame(self.config, self.sim.trajectories[0], self.sim.robot_goal[0], self.sim.human_radius[0])


def _unbatch(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v[0] for k, v in obs.items()}
