"""The paper's Table I as a command: methods x settings on the same test cases, beside the published values.

``navistar benchmark`` evaluates every method it can in the six settings of Table I (the paper's
open space: FOV 90 / 180 / 360 degrees with 10 humans, and 10 / 15 / 20 humans at FOV 360) on the
first ``episodes`` (500) test cases of each, and writes into ``out``::

    table1.csv   one row per (method, setting): success, collision, timeout, nav time, discomfort
                 frequency, F_SC (docs/metrics.md, the default reading), each the mean over seeds with
                 its 95 % interval (``*_ci95``), the paper's F_SC, updates/s, the checkpoint(s)
    table1_runs.csv  one row per cell (run): its seed, metrics, updates, updates/s, host
    table1.md    Table I (F_SC, ours beside the paper's), the success rates and, per setting, the methods ranked
                 on the unambiguous metrics (success, collision, discomfort, navigation time; ``rank`` in the csv)
    table1.png   bars per setting and method, the paper's values as markers
    curves.png   the trained runs' validation success (and return) against env steps, a line per method and
                 setting: the mean over its seeds, their range as a band (navistar/curves.py)

Methods: the ``baselines`` evaluated without training (``ORCA``; ``still``: the robot that never moves, Table I's
floor, row "Stand still (never moves)") and every trained run found under ``runs`` whose environment is one
of the settings (its ``config.json`` names the method: STAR + learned reward is NaviSTAR, DSRNN's
structural RNN + learned reward is NaviSRNN, CrowdNav's value networks are CADRL and SARL; the
handcrafted-reward, SRNN+SAC and MLP-encoder ablations by their own names; the controls of what preferences add
as "STAR+SAC (sparse reward)" and "NaviSTAR (no outcome prior, no outcome dominance)"), or trained on the spot for
the settings that have none (``train``: a list of methods, each trained ``minutes`` per setting through
the local cluster). The paper's RGL row is printed with the paper's values only: it is not implemented here.

Each cell (ORCA in a setting, a method trained in a setting with one seed, a found run) is an independent run
with its own folder under ``out/cells`` (navistar/sweep.py): ``workers`` cells at a time on this machine, or
one per task of a Slurm job array or per index of a Kubernetes Indexed Job, all merged into the one table
(with two or more seeds a row is their mean and 95 % interval). Resumable: a cell with a result is not run
again, a finished training run is reused, an interrupted one resumes from its checkpoint, and a failed or
killed cell runs again on the next invocation.

This module is the command: :func:`run_benchmark` and the command's other modes (one cell, the merge, the plan);
what the table is made of lives in :mod:`navistar.table1`, the cells in :mod:`navistar.sweep`.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from navistar.sweep import (
    SweepSpec,
    all_cells,
    cell_by_index,
    cell_by_name,
    cell_dir,
    load_spec,
    merge,
    plan,
    run_pool,
    sweep_cells,
    work_cell_logged,
)
from navistar.table1 import SETTING_NAMES
from runtime.config import ConfigError


def run_benchmark(out: Path, settings: Sequence[str] = SETTING_NAMES, runs: Path | None = None,
                  train: Sequence[str] = (), minutes: float = 30.0, preset_name: str = "quick",
                  overrides: Sequence[str] = (), episodes: int = 500, num_envs: int = 16,
                  progress: bool = True, seeds: Sequence[int] = (0,), workers: int = 1,
                  serial: bool = False, baselines: Sequence[str] = ("orca",)) -> list[dict[str, Any]]:
    """Run every unfinished cell of the sweep these arguments make (navistar.sweep: ``workers`` at a time, each
    in its own process; 0: one after another in this one) and merge all finished cells into the table; returns
    the table's rows (also in ``out``)."""
    if workers < 0:
        raise ConfigError(f"--workers: must be >= 0, got {workers}")
    spec = _spec(settings, baselines, train, seeds, minutes, preset_name, overrides, serial, episodes, num_envs,
                 runs=str(runs) if runs is not None else "")
    plan(out, spec)
    cells = all_cells(spec)
    failures = run_pool(out, spec, cells, workers, progress)
    rows = merge(out, spec, cells, progress)
    if failures:
        print(f"benchmark: {len(failures)} cell(s) failed; the same command runs them again:", file=sys.stderr)
        for line in failures:
            print(f"  {line}", file=sys.stderr)
    return rows


def _spec(settings: Sequence[str], baselines: Sequence[str], train: Sequence[str], seeds: Sequence[int],
          minutes: float, preset_name: str, overrides: Sequence[str], serial: bool, episodes: int, num_envs: int,
          runs: str = "") -> SweepSpec:
    return SweepSpec(settings=tuple(settings), baselines=tuple(baselines), train=tuple(train), seeds=tuple(seeds),
                     minutes=float(minutes), preset=preset_name, overrides=tuple(overrides), serial=serial,
                     episodes=episodes, num_envs=num_envs, runs=runs)


# ------------------------------------------------------------------------------------ the command's modes
def check_modes(*, cell_index: int | None, cell: str | None, merge_only: bool, plan_only: bool, spec: str | None,
                kubernetes: str | None) -> None:
    """ConfigError where ``navistar benchmark``'s options do not go together: one of --cell-index, --cell,
    --merge and --plan at most; --spec only with --cell-index; --kubernetes only with --plan."""
    single = [name for name, given in (("--cell-index", cell_index is not None), ("--cell", cell),
                                       ("--merge", merge_only), ("--plan", plan_only)) if given]
    if len(single) > 1:
        raise ConfigError(f"{single[0]} and {single[1]}: choose one")
    if spec and cell_index is None:
        raise ConfigError("--spec: only with --cell-index")
    if kubernetes and not plan_only:
        raise ConfigError("--kubernetes: only with --plan")


def work_one_cell(out: Path, *, index: int | None = None, name: str | None = None,
                  spec_path: str | None = None) -> int:
    """Run one cell of ``out``'s sweep, its output in the cell's log: the cell folder ``name`` (what a pool's
    worker runs), or cell ``index`` (a Slurm array task, a Kubernetes completion index), which then merges the
    table: the table is whole when the array's last cell ends. Returns the cell's exit code."""
    spec = load_spec(out, Path(spec_path) if spec_path else None)
    if name:
        cell, label = cell_by_name(out, name), "cell"
    else:
        cell, label = cell_by_index(spec, index), f"cell {index}"
    code = work_cell_logged(out, spec, cell, label)
    if index is not None:
        merge(out, spec, sweep_cells(spec), progress=False)
    return code


def merge_table(out: Path, progress: bool = True) -> int:
    """Merge the finished cells of ``out``'s sweep into the table and print it; exit code 1 when no cell is done."""
    spec = load_spec(out)
    rows = merge(out, spec, all_cells(spec), progress=progress)
    print((out / "table1.md").read_text())
    return 0 if rows else 1


def plan_sweep(out: Path, *, kubernetes: str | None = None, settings: Sequence[str] = SETTING_NAMES,
               baselines: Sequence[str] = ("orca",), train: Sequence[str] = (), seeds: Sequence[int] = (0,),
               minutes: float = 30.0, preset_name: str = "quick", overrides: Sequence[str] = (),
               serial: bool = False, episodes: int = 500, num_envs: int = 16) -> int:
    """Only plan the sweep (``OUT/sweep.json``, ``OUT/cells.txt``; ``kubernetes``: also its ConfigMap there) and
    say how to run its cells."""
    cells = plan(out, _spec(settings, baselines, train, seeds, minutes, preset_name, overrides, serial, episodes,
                            num_envs))
    for i, cell in enumerate(cells):
        print(f"{i:4d} {cell.name}")
    print(f"planned {len(cells)} cells in {out / 'sweep.json'} (index -> name: {out / 'cells.txt'}); run them "
          f"with `sbatch --array=0-{len(cells) - 1} deploy/slurm/benchmark.sbatch {out}`, a Kubernetes Indexed "
          f"Job of {len(cells)} completions (deploy/k8s/benchmark.yaml), or `navistar benchmark --out {out} "
          "--workers N` with the same options")
    if kubernetes:
        from deploy.kubernetes import write_sweep_objects

        path = write_sweep_objects((out / "sweep.json").read_text(), Path(kubernetes))
        print(f"Kubernetes: `kubectl apply -f {path}` (ConfigMap navistar-sweep), then deploy/k8s/benchmark.yaml "
              f"with completions: {len(cells)}")
    return 0


def run_and_report(out: Path, **options: Any) -> int:
    """:func:`run_benchmark` with ``options``, then print the table; exit code 1 when a cell failed or the table
    is empty."""
    rows = run_benchmark(out, **options)
    print((out / "table1.md").read_text())
    failed = any((cell_dir(out, c) / "failed.json").exists() for c in all_cells(load_spec(out)))
    return 1 if failed or not rows else 0
