"""What ``navistar evaluate`` and ``navistar render`` play: a policy (ORCA, the robot that stands still, or a
trained checkpoint) in an environment (a named preset or a config file, or the checkpoint's own, with the
command line's scenario flags applied on top), and the two commands on it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.config import ConfigError
from runtime.files import WriteError, check_writable

if TYPE_CHECKING:
    from crowd_env.config import EnvConfig


@dataclass(frozen=True)
class Scenario:
    """The command line's scenario flags: a preset or an environment config file, then the changes on top."""

    preset: str = "crowdnav"
    env_config: str | None = None  # an environment config JSON instead of the preset
    scenario: str | None = None  # human placement
    humans: int | None = None
    fov: float | None = None  # the robot's field of view, degrees
    overrides: Sequence[str] = ()  # KEY=VALUE

    def env(self) -> EnvConfig:
        """The environment of the preset (or the config file) with the flags applied."""
        from crowd_env.config import EnvConfig, preset

        cfg = EnvConfig.load(self.env_config) if self.env_config else preset(self.preset)
        changes = {}
        if self.scenario is not None:
            changes["scenario"] = self.scenario
        if self.humans is not None:
            changes["num_humans"] = self.humans
        if self.fov is not None:
            changes["fov_deg"] = self.fov
        if changes:
            cfg = type(cfg).from_dict({**cfg.to_dict(), **changes})
        return cfg.with_overrides(self.overrides)

    def on_checkpoint(self, checkpoint: str) -> EnvConfig:
        """The checkpoint's environment, with the scenario flags the user gave applied on top."""
        from crowd_env.config import EnvConfig
        from learner.checkpoint import load_checkpoint

        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
        cfg = EnvConfig.from_dict(load_checkpoint(path)["env_config"])
        changes = {k: v for k, v in (("scenario", self.scenario), ("num_humans", self.humans), ("fov_deg", self.fov))
                   if v is not None}
        if changes:
            cfg = EnvConfig.from_dict({**cfg.to_dict(), **changes})
        return cfg.with_overrides(self.overrides)


def policy_to_play(policy: str, checkpoint: str | None, env_cfg: EnvConfig) -> tuple[Callable, str]:
    """The policy and its name: the checkpoint's when one is given, else ``policy`` (orca or still)."""
    if checkpoint:
        from learner.checkpoint import load_checkpoint
        from navistar.builders import load_policy

        played, _ = load_policy(checkpoint)
        learner = load_checkpoint(checkpoint)["learner_config"]
        return played, f"{learner.get('algorithm', 'sac').upper()} ({Path(checkpoint).name})"
    if policy == "orca":
        from crowd_env.orca_policy import OrcaPolicy

        return OrcaPolicy(env_cfg), "ORCA"
    if policy == "still":
        from crowd_env.orca_policy import StandStillPolicy

        return StandStillPolicy(env_cfg), "Stand still"
    raise ConfigError(f"--policy: unknown policy {policy!r} (available: orca, still, or give a CHECKPOINT)")


def evaluate_command(scenario: Scenario, policy: str = "orca", checkpoint: str | None = None, *,
                     episodes: int = 500, stream: str = "test", num_envs: int = 16, progress: bool = True,
                     fsc_reading: str, json_path: str | None = None) -> int:
    """``navistar evaluate``: run the policy on ``episodes`` cases of ``stream`` and print the metrics table
    (``json_path``: also write the figures there)."""
    from navistar.evaluation import evaluate_policy

    if json_path:  # before the work, not after it: a path that cannot hold the figures is refused now (exit 2)
        try:
            check_writable(json_path)
        except WriteError as err:
            raise ConfigError(f"--json: {err}") from None
    env_cfg = scenario.on_checkpoint(checkpoint) if checkpoint else scenario.env()
    played, name = policy_to_play(policy, checkpoint, env_cfg)
    result = evaluate_policy(played, env_cfg, episodes=episodes, stream=stream, num_envs=num_envs,
                             progress=progress, name=name, fsc_reading=fsc_reading)
    print(result.table())
    if json_path:
        result.save_json(json_path)
        print(f"wrote {json_path}")
    return 0


def render_command(scenario: Scenario, policy: str = "orca", checkpoint: str | None = None, *,
                   cases: Sequence[int] = (0,), stream: str = "test", out: str = "renders") -> int:
    """``navistar render``: write a GIF of the policy playing each case of ``stream`` into ``out``."""
    from crowd_env.cases import Case
    from navistar.evaluation import render_episodes

    env_cfg = scenario.on_checkpoint(checkpoint) if checkpoint else scenario.env()
    played, _ = policy_to_play(policy, checkpoint, env_cfg)
    for path in render_episodes(played, env_cfg, [Case(stream, i) for i in cases], out):
        print(path)
    return 0


def export_policy(checkpoint: str | Path, out: str | Path) -> tuple[Path, int, int]:
    """Write ``checkpoint``'s released policy (:meth:`learner.agent.AgentBase.save_policy`) to ``out``; returns
    (its path, its size, the checkpoint's size). ``out`` must not exist (a release is never overwritten)."""
    from navistar.builders import agent_from_checkpoint

    checkpoint, out = Path(checkpoint), Path(out)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint {str(checkpoint)!r} does not exist")
    if out.exists():
        raise ConfigError(f"{out}: already exists (a released policy is never overwritten; name another file)")
    check_writable(out)
    agent, extra = agent_from_checkpoint(checkpoint, device="cpu")
    written = agent.save_policy(out, extra={**extra, "released_from": checkpoint.name})
    return written, written.stat().st_size, checkpoint.stat().st_size
