"""Run a policy on held-out cases and report the paper's metrics."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from crowd_env.cases import Case, CaseCounter, Stream
from crowd_env.config import EnvConfig
from crowd_env.sim import CrowdSimBatch, EpisodeSummary
from navistar.metrics import DEFAULT_FSC_READING, summarize
from runtime.files import atomic_write_text

Policy = Callable[[dict[str, np.ndarray]], np.ndarray]

_ROWS = [
    ("success_rate", "success rate", "{:.3f}"),
    ("collision_rate", "collision rate", "{:.3f}"),
    ("timeout_rate", "timeout rate", "{:.3f}"),
    ("nav_time", "nav time (s, successes)", "{:.2f}"),
    ("path_length", "path length (m, successes)", "{:.2f}"),
    ("discomfort_frequency", "discomfort frequency", "{:.3f}"),
    ("discomfort_separation", "separation when uncomfortable (m)", "{:.3f}"),
    ("min_separation", "min separation (m, mean)", "{:.3f}"),
    ("return", "return (mean)", "{:.2f}"),
    ("social_score", "social score F_SC", "{:.1f}"),
]


@dataclass
class EvaluationResult:
    """Figures of one evaluation plus the per-episode summaries behind them."""

    name: str
    env_config: EnvConfig
    stream: str
    metrics: dict[str, float | int | None]
    episodes: list[EpisodeSummary] = field(repr=False, default_factory=list)

    def table(self) -> str:
        cfg = self.env_config
        lines = [
            f"{self.name}: {self.metrics['episodes']} {self.stream} cases, {cfg.scenario}, "
            f"{cfg.num_humans} humans, FOV {cfg.fov_deg:g} deg, goal {cfg.robot_goal_distance:g} m",
        ]
        width = max(len(label) for _, label, _ in _ROWS)
        for key, label, fmt in _ROWS:
            value = self.metrics[key]
            lines.append(f"  {label:<{width}}  {'n/a' if value is None else fmt.format(value)}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"policy": self.name, "stream": self.stream, "env": self.env_config.to_dict(), **self.metrics}

    def save_json(self, path: str | Path) -> None:
        """Write the figures atomically (:class:`runtime.files.WriteError`: one line naming the file and why)."""
        atomic_write_text(path, json.dumps(self.to_json(), indent=2) + "\n")


def run_episodes(
    policy: Policy, env_config: EnvConfig, episodes: int, stream: Stream = "test", start: int = 0,
    num_envs: int = 16, progress: bool = True, desc: str = "evaluating",
) -> list[EpisodeSummary]:
    """Play cases ``start .. start+episodes-1`` of ``stream``; summaries sorted by case index."""
    if episodes <= 0:
        raise ValueError(f"episodes: must be > 0, got {episodes}")
    counter = CaseCounter(stream, start)
    batch = CrowdSimBatch(env_config, min(num_envs, episodes), cases=counter, autoreset=True)
    batch.reset()
    done: dict[int, EpisodeSummary] = {}
    end = start + episodes
    with tqdm(total=episodes, desc=desc, unit="ep", disable=not progress, leave=False) as bar:
        while len(done) < episodes:
            result = batch.step(policy(batch.obs))
            for _, summary in result.episodes:
                if summary.case.index < end and summary.case.index not in done:
                    done[summary.case.index] = summary
                    bar.update(1)
    return [done[i] for i in sorted(done)]


def evaluate_policy(
    policy: Policy, env_config: EnvConfig, episodes: int = 500, stream: Stream = "test", num_envs: int = 16,
    progress: bool = True, name: str = "policy", fsc_reading: str = DEFAULT_FSC_READING,
) -> EvaluationResult:
    """Evaluate ``policy`` (batched obs -> actions) on the first ``episodes`` cases of ``stream``."""
    summaries = run_episodes(policy, env_config, episodes, stream, num_envs=num_envs, progress=progress)
    metrics = summarize(summaries, d_u=env_config.discomfort_dist, reading=fsc_reading)
    return EvaluationResult(name, env_config, stream, metrics, summaries)


def render_episodes(
    policy: Policy, env_config: EnvConfig, cases: list[Case], out_dir: str | Path
) -> list[Path]:
    """Play ``cases`` one by one with recording on and write one GIF per case."""
    from crowd_env.render import save_episode_gif

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for case in cases:
        sim = CrowdSimBatch(env_config, 1, autoreset=False, record=True)
        sim.reset([case])
        outcome = "running"
        while outcome == "running":
            result = sim.step(policy(sim.obs))
            if result.episodes:
                outcome = result.episodes[0][1].outcome
        path = out / f"{case.stream}_{case.index:04d}_{outcome}.gif"
        save_episode_gif(env_config, sim.trajectories[0], sim.robot_goal[0], sim.human_radius[0], path,
                         title=f"{case.stream} case {case.index}: {outcome}")
        paths.append(path)
    return paths
