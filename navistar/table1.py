"""What Table I is made of: its settings, its methods (which trained run is which row), the metrics and the paper's
values, and how the table is shown (markdown, a figure, the ranking on the unambiguous metrics).

The lowest of the benchmark's modules: :mod:`navistar.sweep` (the cells and the merged table),
:mod:`navistar.curves` (a learning curve's name) and :mod:`navistar.benchmark` (the command) take these from here.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowd_env.config import SPARSE_REWARD, EnvConfig, preset
from reward_model.config import NO_OUTCOME_PRIOR
from runtime.config import ConfigError

log = logging.getLogger("navistar.benchmark")


@dataclass(frozen=True)
class Setting:
    name: str
    fov_deg: float
    num_humans: int
    half: str  # which half of Table I: "FOV" or "humans"

    def env(self) -> EnvConfig:
        return preset("paper", fov_deg=self.fov_deg, num_humans=self.num_humans)


SETTINGS = (Setting("fov90", 90.0, 10, "FOV"), Setting("fov180", 180.0, 10, "FOV"),
            Setting("fov360", 360.0, 10, "FOV"), Setting("humans10", 360.0, 10, "humans"),
            Setting("humans15", 360.0, 15, "humans"), Setting("humans20", 360.0, 20, "humans"))
SETTING_NAMES = tuple(s.name for s in SETTINGS)

# Table I of the paper (F_SC), columns in SETTINGS order. fov360 and humans10 are the same setting, printed
# twice (27.4 vs 29.2 for ORCA): we evaluate it once per method and show it under both.
PAPER_FSC: dict[str, tuple[float, ...]] = {
    "ORCA": (21.1, 23.2, 27.4, 29.2, 25.7, 22.6),
    "CADRL": (62.7, 65.4, 69.6, 77.1, 73.2, 70.1),
    "SARL": (31.3, 34.1, 39.7, 42.2, 39.1, 36.7),
    "RGL": (76.5, 81.3, 84.9, 90.3, 88.3, 86.6),
    "SRNN": (80.4, 84.7, 88.6, 87.1, 84.8, 81.2),
    "STAR+PPO": (85.1, 88.9, 91.3, 99.2, 95.4, 94.3),
    "NaviSRNN": (89.3, 91.6, 94.5, 95.7, 93.4, 91.2),
    "NaviSTAR": (91.7, 93.1, 94.2, 98.9, 98.5, 95.8),
}

# What a trained run is, from its config: (encoder kind, reward kind) -> method name.
# NaviSRNN is the paper's own (SRNN + SAC + learned reward); the paper's SRNN row is DSRNN, trained with PPO
# (PPO_METHOD_OF_ENCODER): SRNN's encoder under SAC and the handcrafted reward is a row of its own.
METHOD_OF_RUN = {("star", "learned"): "NaviSTAR", ("star", "handcrafted"): "STAR+SAC (handcrafted reward)",
                 ("srnn", "learned"): "NaviSRNN", ("srnn", "handcrafted"): "SRNN+SAC (handcrafted reward)",
                 ("mlp", "learned"): "MLP+SAC (learned reward)", ("mlp", "handcrafted"): "MLP+SAC (handcrafted reward)",
                 ("cadrl", "handcrafted"): "CADRL", ("sarl", "handcrafted"): "SARL"}
# Runs trained by PPO (learner.algorithm=ppo), by encoder kind: the paper's STAR+PPO, and its SRNN row (DSRNN,
# whose structural RNN is trained by PPO on the handcrafted reward).
PPO_METHOD_OF_ENCODER = {"star": "STAR+PPO", "srnn": "SRNN", "mlp": "MLP+PPO"}
# Methods `train` can make, and the config changes that make them.
TRAINABLE = {"navistar": ("star", "learned"), "star-handcrafted": ("star", "handcrafted"),
             "navisrnn": ("srnn", "learned"), "srnn-handcrafted": ("srnn", "handcrafted"),
             "mlp-handcrafted": ("mlp", "handcrafted"), "cadrl": ("cadrl", "handcrafted"),
             "sarl": ("sarl", "handcrafted"), "star-ppo": ("star", "handcrafted"), "srnn-ppo": ("srnn", "handcrafted"),
             "star-sparse": ("star", "handcrafted"), "navistar-no-prior": ("star", "learned")}
# A method's own training settings beyond its encoder and reward: the value baselines' presets' learner, PPO's.
METHOD_PRESET = {"cadrl": "quick-cadrl", "sarl": "quick-sarl", "star-ppo": "quick-ppo", "srnn-ppo": "quick-ppo"}
# A method's config changes over the sweep's preset (nested sections merge field by field): the controls of
# what preferences add (issue 29; the presets paper-cpu-sparse and paper-cpu-no-prior are the same changes).
METHOD_CHANGES: dict[str, dict[str, Any]] = {"star-sparse": {"env": {"reward": SPARSE_REWARD}},
                                             "navistar-no-prior": {"reward": NO_OUTCOME_PRIOR}}
# Methods evaluated in every setting without training (--baselines): their Table I row names.
BASELINES = {"orca": "ORCA", "still": "Stand still (never moves)"}


def method_of(cfg: Any) -> str:
    """The Table I row a trained run (its TrainConfig) belongs to: by encoder, learner and reward kind; a
    handcrafted reward that pays only outcomes is "(sparse reward)", a learned one without the outcome prior or
    outcome dominance says so."""
    if cfg.learner.algorithm == "ppo":
        name = PPO_METHOD_OF_ENCODER[cfg.encoder.kind]
    else:
        name = METHOD_OF_RUN[(cfg.encoder.kind, cfg.reward.kind)]
    if cfg.reward.kind == "handcrafted" and cfg.env.reward.outcome_only:
        return name.removesuffix(" (handcrafted reward)") + " (sparse reward)"
    if cfg.reward.kind == "learned":
        off = [what for on, what in ((cfg.reward.outcome_prior, "no outcome prior"),
                                     (cfg.reward.outcome_dominance, "no outcome dominance")) if not on]
        if off:
            return f"{name} ({', '.join(off)})"
    return name
# The environment fields that make a setting (a run trained elsewhere does not belong in its cell).
SETTING_FIELDS = ("scenario", "num_humans", "circle_radius", "goal_distance", "arena_size", "time_limit", "fov_deg",
                  "robot_visible", "time_step", "human_radius", "robot_radius", "human_v_pref", "robot_v_pref",
                  "sensor_range")
COLUMNS = ("method", "setting", "fov_deg", "num_humans", "episodes", "success_rate", "collision_rate",
           "timeout_rate", "nav_time", "discomfort_frequency", "social_score", "paper_social_score", "checkpoint")
METRICS = ("success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_frequency", "social_score")


def setting_of(env: EnvConfig) -> Setting | None:
    """The Table I setting ``env`` is (None: another scenario)."""
    mine = env.to_dict()
    for setting in SETTINGS:
        theirs = setting.env().to_dict()
        if setting.name != "humans10" and all(mine.get(k) == theirs.get(k) for k in SETTING_FIELDS):
            return setting  # (humans10 is fov360's environment: the run's cell is fov360)
    return None


@dataclass(frozen=True)
class Entry:
    """One method in one setting: how to get its policy."""

    method: str
    setting: Setting
    checkpoint: str  # "" for ORCA

    def policy(self) -> Callable:
        if not self.checkpoint:
            from crowd_env.orca_policy import OrcaPolicy

            return OrcaPolicy(self.env())
        from navistar.builders import load_policy

        return load_policy(self.checkpoint)[0]

    def env(self) -> EnvConfig:
        if not self.checkpoint:
            return self.setting.env()
        from learner.checkpoint import load_checkpoint

        return EnvConfig.from_dict(load_checkpoint(self.checkpoint)["env_config"])


def find_runs(runs: Path) -> list[Entry]:
    """Every trained run under ``runs`` (a folder holding config.json and checkpoints/) in a Table I setting."""
    from navistar.training import TrainConfig

    found = []
    for config_path in sorted(runs.glob("**/config.json")):
        run_dir = config_path.parent
        try:
            cfg = TrainConfig.load(config_path)
        except (ConfigError, ValueError, OSError) as err:
            log.warning("benchmark: skipping %s (%s)", run_dir, err)
            continue
        checkpoint = run_dir / "checkpoints" / f"{cfg.test_checkpoint}.pt"
        if not checkpoint.is_file():
            checkpoint = run_dir / "checkpoints" / "last.pt"
        setting = setting_of(cfg.env)
        if not checkpoint.is_file() or setting is None:
            continue
        method = method_of(cfg)
        found.append(Entry(method, setting, str(checkpoint)))
    # One run of a method in a setting is its cell; several are told apart by their run folder.
    counts: dict[tuple[str, str], int] = {}
    for e in found:
        counts[(e.method, e.setting.name)] = counts.get((e.method, e.setting.name), 0) + 1
    return [Entry(e.method if counts[(e.method, e.setting.name)] == 1
                  else f"{e.method} [{Path(e.checkpoint).parents[1].name}]", e.setting, e.checkpoint) for e in found]


def evaluated_settings(names: Sequence[str]) -> list[Setting]:
    """The settings evaluated for the columns ``names``: humans10 is fov360's environment, evaluated once and
    shown in both halves with each half's paper value."""
    chosen = [s for s in SETTINGS if s.name in names]
    return list(dict.fromkeys(SETTINGS[2] if s.name == "humans10" else s for s in chosen))


def paper_value(method: str, setting: Setting) -> float | None:
    values = PAPER_FSC.get(method)
    return None if values is None else values[SETTING_NAMES.index(setting.name)]




def _num(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if number == number else None


# How Table I ranks the methods of a setting on the unambiguous metrics (docs/metrics.md, "The top end": F_SC
# cannot reach the paper's 91-99): success first, then fewer collisions, less discomfort, a shorter navigation.
RANK_KEYS = (("success_rate", -1), ("collision_rate", 1), ("discomfort_frequency", 1), ("nav_time", 1))


def rank_key(row: dict[str, Any]) -> tuple[float, ...]:
    """Sort key of a Table I row within its setting (RANK_KEYS; a missing figure ranks last)."""
    return tuple(math.inf if _num(row.get(k)) is None else sign * _num(row.get(k)) for k, sign in RANK_KEYS)


def ranks(rows: list[dict[str, Any]]) -> list[int]:
    """Each row's rank (1 = best) among the rows of its setting, by :func:`rank_key` (ties share a rank)."""
    out = []
    for row in rows:
        mine = rank_key(row)
        out.append(1 + sum(rank_key(o) < mine for o in rows if o["setting"] == row["setting"]))
    return out


def markdown(rows: list[dict[str, Any]], settings: Sequence[Setting], episodes: int) -> str:
    """Table I (F_SC: ours / paper), the success rates and, per setting, the methods ranked on the unambiguous
    metrics, as markdown."""
    methods = list(dict.fromkeys(["ORCA", *(BASELINES.values()), *PAPER_FSC, *(r["method"] for r in rows)]))
    methods = [m for m in methods if m in PAPER_FSC or any(r["method"] == m for r in rows)]
    cell = {(r["method"], r["setting"]): r for r in rows}
    head = "| method | " + " | ".join(f"{s.half} {s.name.removeprefix('fov').removeprefix('humans')}"
                                     for s in settings) + " |"
    rule = "|---|" + "---|" * len(settings)
    lines = [f"Table I, {episodes} test cases per cell (the paper's open space). F_SC: ours / the paper's "
             "(docs/metrics.md: the `episode` reading). `—`: not run here (the baseline is not implemented, or no "
             "trained run was found for that setting). A cell trained with several seeds shows the mean over "
             "its seeds ± the half-width of its 95 % confidence interval (Student's t; table1.csv: `seeds`, "
             "`*_ci95`).", "", "**Social score F_SC (ours / paper)**", "", head, rule]
    for method in methods:
        cells = []
        for s in settings:
            ours = _num(cell.get((method, s.name), {}).get("social_score"))
            spread = _num(cell.get((method, s.name), {}).get("social_score_ci95"))
            paper = paper_value(method, s)
            mine = "—" if ours is None else f"{ours:.1f}" + ("" if spread is None else f" ± {spread:.1f}")
            cells.append(f"{mine} / {'—' if paper is None else f'{paper:.1f}'}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines += ["", "**Success rate (ours)**", "", head, rule]
    for method in methods:
        values = [_num(cell.get((method, s.name), {}).get("success_rate")) for s in settings]
        spreads = [_num(cell.get((method, s.name), {}).get("success_rate_ci95")) for s in settings]
        if any(v is not None for v in values):
            lines.append(f"| {method} | " + " | ".join(
                "—" if v is None else f"{v:.3f}" + ("" if d is None else f" ± {d:.3f}")
                for v, d in zip(values, spreads, strict=True)) + " |")
    lines += ["", "**Ranked on the unambiguous metrics** (by success, then fewer collisions, then less discomfort, "
              "then a shorter navigation; F_SC is shown, not ranked on: docs/metrics.md, \"The top end\")"]
    for s in settings:
        mine = sorted((r for r in rows if r["setting"] == s.name), key=rank_key)
        if not mine:
            continue
        lines += ["", f"{s.half} {s.name.removeprefix('fov').removeprefix('humans')}:", "",
                  "| rank | method | success | collision | timeout | nav time (s) | discomfort freq. | F_SC |",
                  "|---|---|---|---|---|---|---|---|"]
        for rank, r in zip(ranks(mine), mine, strict=True):
            def fig(key: str, fmt: str, row: dict[str, Any] = r) -> str:
                value, spread = _num(row.get(key)), _num(row.get(f"{key}_ci95"))
                return "—" if value is None else fmt.format(value) + ("" if spread is None else
                                                                      " ± " + fmt.format(spread))
            lines.append(f"| {rank} | {r['method']} | {fig('success_rate', '{:.3f}')} | "
                         f"{fig('collision_rate', '{:.3f}')} | {fig('timeout_rate', '{:.3f}')} | "
                         f"{fig('nav_time', '{:.2f}')} | {fig('discomfort_frequency', '{:.3f}')} | "
                         f"{fig('social_score', '{:.1f}')} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], settings: Sequence[Setting], path: Path) -> None:
    """Bars: our F_SC per setting and method; markers: the paper's value for the same method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(settings)), 4))
    x = np.arange(len(settings))
    cell = {(r["method"], r["setting"]): r for r in rows}
    for i, method in enumerate(methods):
        ours = [_num(cell.get((method, s.name), {}).get("social_score")) for s in settings]
        offset = x - 0.4 + width * (i + 0.5)
        bars = ax.bar(offset, [v if v is not None else 0.0 for v in ours], width, label=method)
        paper = [paper_value(method, s) for s in settings]
        if any(p is not None for p in paper):
            ax.scatter(offset, [np.nan if p is None else p for p in paper], marker="D", s=30,
                       color=bars.patches[0].get_facecolor(), edgecolors="black", linewidths=1,
                       label=f"{method}: paper", zorder=3)
    ax.set_xticks(x, [f"{s.half} {s.name.removeprefix('fov').removeprefix('humans')}" for s in settings])
    ax.set(ylabel="social score F_SC", ylim=(min(0, ax.get_ylim()[0]), 100),
           title="Table I: ours (bars), the paper's (diamonds)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
