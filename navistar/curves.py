"""Learning curves: validation success (and return) against env steps, one line per method and setting, the mean
over its seeds with their range as a band.

``navistar curves RUN_DIR... --out curves.png`` reads each run's ``curve.csv`` (written by validation,
navistar/runners/hooks.py: a row every ``eval_interval`` env steps); an argument that is not a run folder is
searched for run folders (every folder below it holding a ``curve.csv``), so ``navistar curves OUT/cells`` draws a
whole benchmark sweep. ``navistar benchmark`` writes the same figure as ``OUT/curves.png`` from its trained cells.

Runs are grouped by what they train: their ``config.json`` less the seeds and the placement (``cluster``), so the
seeds of one method in one setting make one line. A line is named by its Table I row and setting
(navistar.table1.method_of / setting_of); two groups that would share a name are told apart by the config
fields in which they differ. A group's line is the mean over its runs, each interpolated linearly onto the union of
their validation steps up to the shortest run's last one; the band spans the runs' lowest and highest value there.
The return panel is the mean validation return under the run's own environment reward (``val_return``; runs
written before that column have none): it compares runs with the same environment reward only.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.config import ConfigError, flat_fields

# What a figure panel shows: curve.csv's column and the axis label.
PANELS = (("val_success_rate", "validation success rate"),
          ("val_return", "validation return (the run's environment reward)"))


@dataclass
class Run:
    """One run's validation curve."""

    folder: Path
    config: dict[str, Any] | None  # its config.json (None: none, or unreadable)
    rows: list[dict[str, float]]  # curve.csv rows, numbers (a blank cell: absent)


def run_folders(paths: Sequence[str | Path]) -> list[Path]:
    """The run folders the arguments name: each one holding a curve.csv, or every such folder below it (sorted)."""
    found: list[Path] = []
    for given in paths:
        path = Path(given)
        if (path / "curve.csv").is_file():
            found.append(path)
        elif path.is_dir():
            below = sorted(p.parent for p in path.glob("**/curve.csv"))
            if not below:
                raise ConfigError(f"curves: {path} holds no run folder (no curve.csv in it or below it)")
            found += below
        else:
            raise ConfigError(f"curves: {path} is not a folder")
    return list(dict.fromkeys(found))


def read_run(folder: Path) -> Run:
    """The run in ``folder``: its curve (numbers only) and its config (None if it has none that parses)."""
    rows = []
    try:
        with open(folder / "curve.csv", newline="") as fh:
            for row in csv.DictReader(fh):
                numbers = {}
                for key, value in row.items():
                    try:
                        numbers[key] = float(value)
                    except (TypeError, ValueError):
                        continue
                if "env_steps" in numbers:
                    rows.append(numbers)
    except OSError as err:
        raise ConfigError(f"curves: cannot read {folder / 'curve.csv'} ({err.strerror or err})") from None
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        config = None
    return Run(folder, config if isinstance(config, dict) else None, sorted(rows, key=lambda r: r["env_steps"]))


def _flat(data: dict[str, Any]) -> dict[str, Any]:
    """A run config's fields by dotted name, lists as JSON text (hashable, comparable)."""
    return {key: json.dumps(value) if isinstance(value, list) else value for key, value in flat_fields(data).items()}


def _identity(run: Run) -> dict[str, Any]:
    """What the run trains: its config flattened, less the seeds and the placement."""
    if run.config is None:
        return {"folder": str(run.folder)}
    return {k: v for k, v in _flat(run.config).items() if not k.endswith("seed") and not k.startswith("cluster.")}


def _name(run: Run) -> str:
    if run.config is None:
        return run.folder.name
    from navistar.table1 import method_of, setting_of
    from navistar.training import TrainConfig

    try:
        cfg = TrainConfig.from_dict(run.config)
        setting = setting_of(cfg.env)
        return f"{method_of(cfg)}, {setting.name if setting else f'{cfg.env.num_humans} humans'}"
    except (ConfigError, KeyError, ValueError):
        return run.folder.name


def groups(runs: Sequence[Run]) -> dict[str, list[Run]]:
    """The runs by what they train (module docstring), each group under its line's name."""
    by_identity: dict[str, list[Run]] = {}
    for run in runs:
        by_identity.setdefault(json.dumps(_identity(run), sort_keys=True, default=str), []).append(run)
    named: dict[str, list[tuple[str, list[Run]]]] = {}
    for key, members in by_identity.items():
        named.setdefault(_name(members[0]), []).append((key, members))
    out: dict[str, list[Run]] = {}
    for name, entries in named.items():
        if len(entries) == 1:
            out[name] = entries[0][1]
            continue
        identities = [json.loads(key) for key, _ in entries]
        differing = sorted({k for ident in identities for k in ident
                            if any(other.get(k) != ident.get(k) for other in identities)})
        for ident, (_, members) in zip(identities, entries, strict=True):
            shown = ", ".join(f"{k}={ident.get(k)}" for k in differing[:3]) + (" ..." if len(differing) > 3 else "")
            out[f"{name} [{shown}]"] = members
    return out


def band(runs: Sequence[Run], column: str) -> tuple[list[float], list[float], list[float], list[float]] | None:
    """(steps, mean, low, high) of ``column`` over ``runs`` (module docstring); None if a run has no such value."""
    import numpy as np

    series = []
    for run in runs:
        points = [(r["env_steps"], r[column]) for r in run.rows if column in r]
        if not points:
            return None
        series.append((np.array([p[0] for p in points]), np.array([p[1] for p in points])))
    end = min(s[0][-1] for s in series)
    grid = np.unique(np.concatenate([s[0][s[0] <= end] for s in series]))
    values = np.stack([np.interp(grid, x, y) for x, y in series])
    return grid.tolist(), values.mean(0).tolist(), values.min(0).tolist(), values.max(0).tolist()


def plot_curves(paths: Sequence[str | Path], out: str | Path, title: str = "") -> dict[str, int]:
    """Draw the learning curves of the runs ``paths`` name into the PNG ``out``; returns each line's name and its
    number of runs (seeds). ConfigError: no run with a validation row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [read_run(folder) for folder in run_folders(paths)]
    empty = [r.folder for r in runs if not r.rows]
    runs = [r for r in runs if r.rows]
    if not runs:
        raise ConfigError(f"curves: no validation rows in {', '.join(str(p) for p in empty)} (eval_interval 0, or "
                          "the runs stopped before their first validation)")
    lines = groups(runs)
    panels = [(column, label) for column, label in PANELS if any(column in row for r in runs for row in r.rows)]
    fig, axes = plt.subplots(1, len(panels), figsize=(6.4 * len(panels), 4.4), squeeze=False)
    for ax, (column, label) in zip(axes[0], panels, strict=True):
        for i, (name, members) in enumerate(lines.items()):
            drawn = band(members, column)
            if drawn is None:
                continue
            steps, mean, low, high = drawn
            color = f"C{i % 10}"
            ax.plot(steps, mean, color=color, marker="o", markersize=3,
                    label=f"{name} ({len(members)} seed{'s' if len(members) > 1 else ''})")
            if len(members) > 1:
                ax.fill_between(steps, low, high, color=color, alpha=0.2, linewidth=0)
        ax.set(xlabel="env steps", ylabel=label)
        if column == "val_success_rate":
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(title or "Learning curves: mean over seeds, band = their range")
    fig.tight_layout()
    out = Path(out)
    partial = out.with_name(out.stem + ".partial.png")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(partial, dpi=120)
        partial.replace(out)
    except OSError as err:
        raise ConfigError(f"--out: cannot write {out} ({err.strerror or err})") from None
    finally:
        plt.close(fig)
    if empty:
        print(f"curves: {len(empty)} run(s) without a validation row left out: {', '.join(str(p) for p in empty)}")
    return {name: len(members) for name, members in lines.items()}
