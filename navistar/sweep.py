"""Table I as a sweep of independent cells: a local pool, a Slurm job array or a Kubernetes Indexed Job.

A **cell** is one run of the benchmark: a baseline (ORCA, the robot that stands still) in a setting, a method
trained in a setting with one seed (then evaluated), or a trained run found under ``--runs`` (evaluated). The
cells of a sweep are a function of its :class:`SweepSpec` alone (:func:`sweep_cells`, found runs after them), so
cell ``i`` is the same cell on every machine: a Slurm array task and a Kubernetes completion index each run cell
``i``. Every cell keeps its own folder on the (shared) filesystem::

    OUT/sweep.json            the spec (written by `navistar benchmark`, `--plan` or the first array task)
    OUT/cells.txt             the cell names, one a line: line i+1 is cell i
    OUT/cells/NAME/cell.json  what the cell is
    OUT/cells/NAME/cell.log   its worker's output, every attempt appended
    OUT/cells/NAME/run/       its training run folder (config.json, checkpoints/, logs/, curve.csv, cluster_curve.csv)
    OUT/cells/NAME/attempt.json  who runs it: host, pid, start (written first by every attempt)
    OUT/cells/NAME/result.json   its metrics, checkpoint and training speed (written last: the cell is done)
    OUT/cells/NAME/failed.json   why its last attempt failed (a retry removes it)

A cell with ``result.json`` is done and never run again; every other one (failed, killed, never started)
runs on the next invocation. Whichever way the cells ran, :func:`merge` makes the one table from the
results (``table1.csv``: a row per method and setting, the mean over seeds and a 95 % interval where there
are two or more, its rank in its setting on the unambiguous metrics; ``table1_runs.csv``: a row per cell;
``table1.md``, ``table1.png``; ``curves.png``: the trained runs' validation curves) and names every cell
that is missing: why, and where its log is. A worker that is killed leaves ``attempt.json`` without a result:
the pool reports the signal, the merge reports a worker that is gone.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import hashlib
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from navistar.table1 import (
    BASELINES,
    METHOD_CHANGES,
    METHOD_PRESET,
    METRICS,
    SETTING_FIELDS,
    SETTING_NAMES,
    SETTINGS,
    TRAINABLE,
    Setting,
    evaluated_settings,
    find_runs,
    markdown,
    method_of,
    paper_value,
    plot,
    ranks,
)
from runtime.config import Config, ConfigError, doc
from runtime.files import atomic_write_text

# The fields that decide what a cell computes: a folder's results are reused only by a sweep that agrees on
# them (settings, methods and seeds may change between invocations: they only choose cells).
CONTENT_FIELDS = ("minutes", "preset", "overrides", "serial", "episodes", "num_envs")


@dataclass(frozen=True)
class SweepSpec(Config):
    """What a sweep runs; its cells are :func:`sweep_cells` of it."""

    settings: tuple[str, ...] = field(default=SETTING_NAMES, metadata=doc(
        "Table I columns (fov90 fov180 fov360 humans10 humans15 humans20; humans10 is fov360's environment)"))
    baselines: tuple[str, ...] = field(default=("orca",), metadata=doc(
        "methods evaluated in every setting without training: orca, still (the robot that never moves)"))
    train: tuple[str, ...] = field(default=(), metadata=doc(
        "methods trained in every setting and seed (navistar.table1.TRAINABLE)"))
    seeds: tuple[int, ...] = field(default=(0,), metadata=doc("training seeds: one run per method, setting, seed"))
    minutes: float = field(default=30.0, metadata=doc("wall-clock training budget of each run, minutes"))
    preset: str = field(default="quick", metadata=doc("training preset; each run gets its setting's environment"))
    overrides: tuple[str, ...] = field(default=(), metadata=doc("training config overrides KEY=VALUE for every run"))
    serial: bool = field(default=False, metadata=doc(
        "train each run in one process (navistar train --serial) instead of a local cluster"))
    episodes: int = field(default=500, metadata=doc("test cases evaluated per cell"))
    num_envs: int = field(default=16, metadata=doc("environments stepped together when evaluating"))
    runs: str = field(default="", metadata=doc("folder searched for trained runs to evaluate too ('' none)"))

    def validate(self) -> None:
        self._require(bool(self.settings), "settings", "must name at least one setting")
        unknown = [s for s in self.settings if s not in SETTING_NAMES]
        if unknown:
            raise ConfigError(f"settings: unknown {unknown} (known: {', '.join(SETTING_NAMES)})")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise ConfigError(f"baselines: unknown {unknown} (known: {', '.join(BASELINES)})")
        self._require(len(set(self.baselines)) == len(self.baselines), "baselines", "names a method twice")
        self._require(bool(self.baselines or self.train or self.runs), "baselines",
                      "no baseline, no trained method (train) and no runs: the sweep has no cell")
        bad = [m for m in self.train if m not in TRAINABLE]
        if bad:
            raise ConfigError(f"train: unknown method(s) {bad} (trainable: {', '.join(TRAINABLE)})")
        self._require(len(set(self.train)) == len(self.train), "train", "names a method twice")
        self._require(bool(self.seeds) and len(set(self.seeds)) == len(self.seeds) and min(self.seeds) >= 0,
                      "seeds", "must be distinct integers >= 0")
        self._require(math.isfinite(self.minutes) and self.minutes > 0, "minutes", "must be a number > 0")
        self._require(self.episodes >= 1, "episodes", "must be >= 1")
        self._require(self.num_envs >= 1, "num_envs", "must be >= 1")
        from navistar.training import TRAIN_PRESETS

        if self.preset not in TRAIN_PRESETS:
            raise ConfigError(f"preset: unknown {self.preset!r} (known: {', '.join(sorted(TRAIN_PRESETS))})")
        for method in self.train:  # a bad --set fails here, once, not in every cell
            train_config(self, method, SETTINGS[0], self.seeds[0])


@dataclass(frozen=True)
class Cell:
    """One independent run of a sweep."""

    method: str  # a BASELINES method ("orca", "still"), a TRAINABLE one, or "run" (a trained run found under --runs)
    setting: str  # the evaluated setting (fov360 stands for humans10 too)
    seed: int | None = None  # the training seed (None: nothing is trained)
    checkpoint: str = ""  # a found run's checkpoint

    @property
    def name(self) -> str:
        if self.method in BASELINES:
            return f"{self.method}-{self.setting}"
        if self.method == "run":  # the run folder's name, and a digest: two folders may share a name
            run = Path(self.checkpoint).parents[1].name
            return f"run-{run}-{hashlib.sha1(self.checkpoint.encode()).hexdigest()[:8]}"
        return f"{self.method}-{self.setting}-seed{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        return {"method": self.method, "setting": self.setting, "seed": self.seed, "checkpoint": self.checkpoint}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Cell:
        return cls(str(data["method"]), str(data["setting"]), data.get("seed"), str(data.get("checkpoint", "")))


class CellError(RuntimeError):
    """A cell's training or evaluation failed; the message is the one-line reason."""


def sweep_cells(spec: SweepSpec) -> list[Cell]:
    """The spec's cells in a fixed order (each baseline per setting, then method x setting x seed): index i is the
    same cell wherever it runs."""
    evaluated = evaluated_settings(spec.settings)
    cells = [Cell(b, s.name) for b in spec.baselines for s in evaluated]
    cells += [Cell(m, s.name, seed) for m in spec.train for s in evaluated for seed in spec.seeds]
    return cells


def found_cells(spec: SweepSpec) -> list[Cell]:
    """A cell for every trained run under ``spec.runs`` in one of the spec's settings (sorted by path)."""
    if not spec.runs:
        return []
    wanted = {s.name for s in evaluated_settings(spec.settings)}
    return [Cell("run", e.setting.name, None, e.checkpoint) for e in find_runs(Path(spec.runs))
            if e.setting.name in wanted]


def train_config(spec: SweepSpec, method: str, setting: Setting, seed: int):
    """The training config of ``method`` in ``setting`` with ``seed`` (the preset, the method's own learner
    settings and config changes, the overrides, then the setting's environment)."""
    from crowd_env.config import EnvConfig
    from navistar.training import TrainConfig, _merge

    encoder, reward = TRAINABLE[method]
    base = TrainConfig.preset(spec.preset)
    if method in METHOD_PRESET:  # CrowdNav's value learning, PPO's settings (docs/baselines.md)
        own = TrainConfig.preset(METHOD_PRESET[method])
        base = base.replace(learner=own.learner, updates_per_step=own.updates_per_step,
                            warmup_steps=own.warmup_steps, reward=own.reward)
    if method in METHOD_CHANGES:  # the controls: the sparse reward, the learned one without prior and dominance
        base = TrainConfig.from_dict(_merge(base.to_dict(), METHOD_CHANGES[method]))
    try:
        base = base.with_overrides(list(spec.overrides))
    except ConfigError as err:
        raise ConfigError(f"--set: {err}") from None
    env = {**base.env.to_dict(), **{k: v for k, v in setting.env().to_dict().items() if k in SETTING_FIELDS}}
    cfg = base.with_overrides([f"encoder.kind={encoder}", f"reward.kind={reward}", "test_episodes=0",
                               f"seed={seed}"])
    return cfg.replace(env=EnvConfig.from_dict(env), time_budget_s=spec.minutes * 60)


# ------------------------------------------------------------------------------------------------ the folder
def cell_dir(out: Path, cell: Cell) -> Path:
    return out / "cells" / cell.name


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def plan(out: Path, spec: SweepSpec) -> list[Cell]:
    """Write ``OUT/sweep.json`` and ``OUT/cells.txt`` for ``spec`` (refused where ``out`` holds a sweep whose
    cells compute something else) and return its indexed cells."""
    check_compatible(out, spec)
    cells = sweep_cells(spec)
    out.mkdir(parents=True, exist_ok=True)
    spec.save(out / "sweep.json")
    atomic_write_text(out / "cells.txt", "".join(f"{c.name}\n" for c in cells))
    return cells


def check_compatible(out: Path, spec: SweepSpec) -> None:
    """ConfigError naming the first field where ``out``'s sweep computes its cells otherwise than ``spec``."""
    path = out / "sweep.json"
    if not path.exists():
        return
    old = SweepSpec.load(path)
    for name in CONTENT_FIELDS:
        if getattr(old, name) != getattr(spec, name):
            raise ConfigError(f"--out: {out} holds a sweep with {name}={getattr(old, name)!r}, this one has "
                              f"{getattr(spec, name)!r}: its cells would not compare; use another --out or the "
                              "same options")


def load_spec(out: Path, spec_path: Path | None = None) -> SweepSpec:
    """The sweep of ``out`` (``spec_path``: a spec file instead; written into ``out`` if it has none yet)."""
    if spec_path is None:
        if not (out / "sweep.json").is_file():
            raise ConfigError(f"--out: {out} holds no sweep (no sweep.json); plan one with "
                              "`navistar benchmark --out OUT --plan [options]`")
        return SweepSpec.load(out / "sweep.json")
    spec = SweepSpec.load(spec_path)
    check_compatible(out, spec)
    if not (out / "sweep.json").exists():
        plan(out, spec)
    return spec


# ------------------------------------------------------------------------------------------------ one cell
def run_cell(out: Path, spec: SweepSpec, cell: Cell, progress: bool = False) -> dict[str, Any]:
    """Train (if the cell's method is trained here) and evaluate ``cell`` in this process; write and return its
    result. KeyboardInterrupt: the training was interrupted (it resumes next time); CellError: it failed."""
    from navistar.evaluation import evaluate_policy

    folder = cell_dir(out, cell)
    setting = next(s for s in SETTINGS if s.name == cell.setting)
    speed: dict[str, Any] = {}
    if cell.method in BASELINES:
        from crowd_env.orca_policy import OrcaPolicy, StandStillPolicy

        env, checkpoint, label = setting.env(), "", BASELINES[cell.method]
        policy = (OrcaPolicy if cell.method == "orca" else StandStillPolicy)(env)
    else:
        from crowd_env.config import EnvConfig
        from learner.checkpoint import load_checkpoint
        from navistar.builders import load_policy
        from navistar.training import TrainConfig

        if cell.method == "run":
            run_dir = Path(cell.checkpoint).parents[1]
            checkpoint = cell.checkpoint
        else:
            run_dir = folder / "run"
            train_cell(spec, cell, setting, run_dir, progress)
            cfg = TrainConfig.load(run_dir / "config.json")
            best = run_dir / "checkpoints" / f"{cfg.test_checkpoint}.pt"
            checkpoint = str(best if best.is_file() else run_dir / "checkpoints" / "last.pt")
        label = method_of(TrainConfig.load(run_dir / "config.json"))
        speed = run_speed(run_dir)
        env = EnvConfig.from_dict(load_checkpoint(checkpoint)["env_config"])
        policy = load_policy(checkpoint)[0]
    started = time.monotonic()
    result = evaluate_policy(policy, env, episodes=spec.episodes, num_envs=spec.num_envs, progress=progress,
                             name=label)
    row = {"cell": cell.name, **cell.to_dict(), "label": label, "fov_deg": env.fov_deg, "num_humans": env.num_humans,
           "episodes": spec.episodes, **{k: result.metrics[k] for k in METRICS}, "checkpoint": checkpoint,
           "eval_s": round(time.monotonic() - started, 2), "host": socket.gethostname(), **speed}
    _write_json(folder / "result.json", row)
    with contextlib.suppress(FileNotFoundError):
        (folder / "failed.json").unlink()
    return row


def train_cell(spec: SweepSpec, cell: Cell, setting: Setting, run_dir: Path, progress: bool) -> None:
    """Train the cell's run in ``run_dir`` unless it finished before (``trained.json``); resume a started one."""
    done = run_dir / "trained.json"
    if done.exists():
        return
    cfg = train_config(spec, cell.method, setting, int(cell.seed or 0))
    resume = (run_dir / "checkpoints" / "last.pt").is_file()
    if not resume and run_dir.exists():  # what a killed attempt left before its first checkpoint is not a run
        shutil.rmtree(run_dir)
    print(f"benchmark: {'resuming' if resume else 'training'} {cell.method} in {cell.setting} (seed {cell.seed}, "
          f"{spec.minutes:g} min{', serial' if spec.serial else ''}) in {run_dir}", flush=True)
    started = time.monotonic()
    if spec.serial:
        from navistar.runners.serial import train

        train(cfg, run_dir, resume=resume, progress=progress)
    else:
        from navistar.cluster import launch

        code, summary = launch(cfg, run_dir, run_id=f"bench-{cell.name}"[:64], resume=resume, progress=progress)
        if summary["interrupted"]:  # Ctrl-C / SIGTERM: stop; the run resumes next time
            raise KeyboardInterrupt(f"benchmark: interrupted while training {cell.method} in {cell.setting}; "
                                    "run the same command again to resume")
        if code != 0:
            raise CellError(f"training {cell.method} in {cell.setting} (seed {cell.seed}) failed (exit {code}); "
                             f"see {run_dir / 'logs'}")
    _write_json(done, {"method": cell.method, "setting": cell.setting, "seed": cell.seed, "minutes": spec.minutes,
                       "train_s": round(time.monotonic() - started, 1)})


def run_speed(run_dir: Path) -> dict[str, Any]:
    """The run's training speed from its own curve (cluster_curve.csv's last row: its final status): updates,
    env steps, seconds and updates/s over the run (empty when the run left no curve)."""
    try:
        with open(run_dir / "cluster_curve.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError:
        return {}
    if not rows:
        return {}
    last = rows[-1]
    wall, updates = float(last["wall_time_s"]), float(last["updates"])
    return {"updates": int(updates), "env_steps": int(float(last["env_steps"])), "train_s": round(wall, 1),
            "updates_per_s": round(updates / wall, 3) if wall > 0 else None}


def attempt_record(out: Path, cell: Cell) -> dict[str, Any]:
    where = {k: os.environ[k] for k in ("SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX")
             if k in os.environ}
    return {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(),
            "log": str(cell_dir(out, cell) / "cell.log"), **where}


def work_cell(out: Path, spec: SweepSpec, cell: Cell, progress: bool = False) -> int:
    """Run one cell as a worker does: its attempt recorded, its failure written down. Exit code: 0 done (or
    done before), 1 failed (``failed.json`` says why), 130 interrupted."""
    folder = cell_dir(out, cell)
    if (folder / "result.json").exists():
        print(f"benchmark: cell {cell.name} is done already ({folder / 'result.json'})", flush=True)
        return 0
    folder.mkdir(parents=True, exist_ok=True)
    _write_json(folder / "cell.json", cell.to_dict())
    with contextlib.suppress(FileNotFoundError):
        (folder / "failed.json").unlink()
    attempt = attempt_record(out, cell)
    _write_json(folder / "attempt.json", attempt)
    try:
        run_cell(out, spec, cell, progress)
    except KeyboardInterrupt:  # said so, so that the next invocation does not call it killed
        _write_json(folder / "failed.json", {**attempt, "reason": "interrupted (Ctrl-C or SIGTERM); its training "
                                             "resumes from its last checkpoint", "at": time.time()})
        raise
    except Exception as err:  # the cell failed; the sweep goes on and retries it next time
        traceback.print_exc()
        reason = " ".join(f"{type(err).__name__}: {err}".split())
        _write_json(folder / "failed.json", {**attempt, "reason": reason, "at": time.time()})
        print(f"benchmark: cell {cell.name} failed: {reason}", file=sys.stderr, flush=True)
        return 1
    return 0


@contextlib.contextmanager
def output_to(log: Path) -> Iterator[None]:
    """This process's stdout and stderr appended to ``log`` (the cell's log on the shared filesystem), restored
    after."""
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    try:
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


def work_cell_logged(out: Path, spec: SweepSpec, cell: Cell, label: str) -> int:
    """:func:`work_cell` with its output in the cell's log; one line before and after on the caller's output."""
    log = cell_dir(out, cell) / "cell.log"
    print(f"benchmark: {label} {cell.name}: log {log}", flush=True)
    with output_to(log):
        print(f"==== {time.strftime('%Y-%m-%d %H:%M:%S')} {cell.name} on {socket.gethostname()} pid {os.getpid()}",
              flush=True)
        code = work_cell(out, spec, cell)
    failed = _read_json(cell_dir(out, cell) / "failed.json")
    print(f"benchmark: {label} {cell.name}: " + ("done" if code == 0 else f"failed: {(failed or {}).get('reason')}"),
          flush=True)
    return code


# ------------------------------------------------------------------------------------------------ the pool
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _running_here(out: Path, cell: Cell) -> int | None:
    """The pid of a live process on this host that runs ``cell`` (another worker), else None."""
    attempt = _read_json(cell_dir(out, cell) / "attempt.json")
    if not attempt or attempt.get("host") != socket.gethostname() or not _pid_alive(int(attempt.get("pid", 0))):
        return None
    try:
        cmdline = Path(f"/proc/{attempt['pid']}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return None
    return int(attempt["pid"]) if cell.name in cmdline or str(out) in cmdline else None


def why_missing(out: Path, cell: Cell) -> str:
    """Why ``cell`` has no result: failed (its reason), its worker gone (killed), running, or never started."""
    folder = cell_dir(out, cell)
    log = folder / "cell.log"
    failed = _read_json(folder / "failed.json")
    if failed:
        return f"failed: {failed.get('reason', '?')} (on {failed.get('host', '?')}; log {failed.get('log', log)})"
    attempt = _read_json(folder / "attempt.json")
    if not attempt:
        return "not run yet"
    host, pid = attempt.get("host", "?"), int(attempt.get("pid", 0))
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(attempt.get("started", 0))))
    if host == socket.gethostname():
        if _pid_alive(pid):
            return f"running (pid {pid} on {host} since {since}; log {attempt.get('log', log)})"
        return (f"killed: its worker (pid {pid} on {host}, started {since}) ended without a result or an error "
                f"(log {attempt.get('log', log)})")
    return (f"started on {host} (pid {pid}) at {since}, no result: still running there, or its worker was killed "
            f"(log {attempt.get('log', log)})")


@contextlib.contextmanager
def _locked(path: Path, wait: bool = True) -> Iterator[None]:
    """An exclusive lock on ``path`` (flock; on NFS the client maps it to a POSIX lock)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            fh.seek(0)
            raise ConfigError(f"--out: another navistar benchmark runs the cells of {path.parent} "
                              f"({fh.read().strip() or 'pid unknown'}); wait for it or use another --out") from None
        if not wait:
            fh.seek(0)
            fh.truncate()
            fh.write(f"pid {os.getpid()} on {socket.gethostname()}")
            fh.flush()
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def run_pool(out: Path, spec: SweepSpec, cells: Sequence[Cell], workers: int, progress: bool = True) -> list[str]:
    """Run every unfinished cell of ``cells``, ``workers`` at a time, each in a worker process (``workers`` 0:
    one after another in this process); returns a line per cell that failed."""
    failures: list[str] = []
    with _locked(out / ".pool.lock", wait=False):
        todo = []
        for cell in cells:
            if (cell_dir(out, cell) / "result.json").exists():
                continue
            pid = _running_here(out, cell)
            if pid is not None:
                print(f"benchmark: cell {cell.name} is being run by pid {pid} on this host; not started again")
                continue
            if (cell_dir(out, cell) / "attempt.json").exists():
                print(f"benchmark: running {cell.name} again; last time it {why_missing(out, cell)}", flush=True)
            todo.append(cell)
        if len(todo) < len(cells):
            print(f"benchmark: {len(cells) - len(todo)} cells done in {out / 'cells'}; {len(todo)} to run", flush=True)
        if workers == 0:
            for cell in tqdm(todo, desc="Table I", unit="cell", disable=not progress):
                if work_cell(out, spec, cell, progress) != 0:
                    failures.append(f"{cell.name}: {why_missing(out, cell)}")
            return failures
        return _pool(out, todo, workers, progress)


def worker_argv(out: Path, cell: Cell) -> list[str]:
    return [sys.executable, "-m", "navistar.cli", "benchmark", "--out", str(out), "--cell", cell.name, "--no-progress"]


def _pool(out: Path, todo: Sequence[Cell], workers: int, progress: bool) -> list[str]:
    failures: list[str] = []
    queue = deque(todo)
    running: dict[subprocess.Popen, tuple[Cell, float]] = {}
    bar = tqdm(total=len(todo), desc=f"Table I ({workers} workers)", unit="cell", disable=not progress)

    def stop(signum: int, frame: object) -> None:  # SIGTERM stops the pool as Ctrl-C does: no worker left behind
        raise KeyboardInterrupt(f"benchmark: stopped by {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        while queue or running:
            while queue and len(running) < workers:
                cell = queue.popleft()
                folder = cell_dir(out, cell)
                folder.mkdir(parents=True, exist_ok=True)
                _write_json(folder / "cell.json", cell.to_dict())  # what the worker reads
                with open(folder / "cell.log", "ab") as log:
                    # The pool stops a worker with SIGINT: a worker must hear it even when the pool itself was
                    # started with SIGINT ignored (a background job), which it would otherwise inherit.
                    proc = subprocess.Popen(worker_argv(out, cell), stdin=subprocess.DEVNULL, stdout=log,
                                            stderr=subprocess.STDOUT, preexec_fn=_sigint_at_default)
                running[proc] = (cell, time.monotonic())
                bar.set_postfix_str(" ".join(c.name for c, _ in running.values()), refresh=True)
            time.sleep(0.2)
            for proc in [p for p in running if p.poll() is not None]:
                cell, started = running.pop(proc)
                ok, line = _finished(out, cell, proc, time.monotonic() - started)
                tqdm.write(f"benchmark: cell {line}", file=sys.stdout)
                if not ok:
                    failures.append(line)
                bar.update(1)
                bar.set_postfix_str(" ".join(c.name for c, _ in running.values()), refresh=True)
    except KeyboardInterrupt:
        # Ctrl-C reaches the workers too (one process group), and each stops its run with a checkpoint; a
        # worker that did not get it (SIGTERM, or a signal to this process alone) is sent SIGINT.
        deadline = time.monotonic() + 10
        while any(p.poll() is None for p in running) and time.monotonic() < deadline:
            time.sleep(0.2)
        for proc in running:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGINT)
        for proc in running:
            try:
                proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise KeyboardInterrupt(f"benchmark: interrupted with {len(running) + len(queue)} cells unfinished; run "
                                "the same command again to resume") from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        bar.close()
    return failures


def _sigint_at_default() -> None:
    """In a new worker, before it runs Python: SIGINT at its default, so Python turns it into KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _finished(out: Path, cell: Cell, proc: subprocess.Popen, seconds: float) -> tuple[bool, str]:
    """Whether the cell is done, and its report line; a worker that died without saying why gets its
    failed.json."""
    folder = cell_dir(out, cell)
    result = _read_json(folder / "result.json")
    if result is not None and proc.returncode == 0:
        speed = result.get("updates_per_s")
        return True, (f"{cell.name}: done in {seconds:.0f} s"
                      + ("" if speed is None else f" ({result.get('updates', 0)} updates, {speed} updates/s)"))
    if _read_json(folder / "failed.json") is None:
        code = proc.returncode
        reason = (f"its worker (pid {proc.pid}) was killed by {signal.Signals(-code).name}" if code < 0 else
                  f"its worker (pid {proc.pid}) exited with code {code} without a result")
        attempt = _read_json(folder / "attempt.json") or attempt_record(out, cell)
        _write_json(folder / "failed.json", {**attempt, "pid": proc.pid, "reason": reason, "at": time.time()})
    return False, f"{cell.name}: {why_missing(out, cell)}"


# ------------------------------------------------------------------------------------------------ the table
# Student's t, 97.5th percentile, by degrees of freedom (1..30); beyond 30 the normal's 1.96 is within 2 %.
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def _finite(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def mean_ci95(values: Sequence[float]) -> tuple[float, float | None]:
    """The mean and the half-width of its 95 % confidence interval (Student's t; None for one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, None
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    t = T975[n - 2] if n - 1 <= len(T975) else 1.96
    return mean, t * sd / math.sqrt(n)


RUN_COLUMNS = ("cell", "method", "setting", "seed", "fov_deg", "num_humans", "episodes", *METRICS, "updates",
               "env_steps", "train_s", "updates_per_s", "eval_s", "host", "checkpoint")
TABLE_COLUMNS = ("method", "setting", "rank", "fov_deg", "num_humans", "episodes", "seeds",
                 *[c for m in METRICS for c in (m, f"{m}_ci95")], "paper_social_score", "updates_per_s",
                 "checkpoint")


def _labels(results: list[dict[str, Any]]) -> None:
    """Each result's Table I row name: its method; found runs that would share a row are told apart by their run
    folder (trained seeds of one method share their row: that is what the mean is over)."""
    seen: dict[tuple[str, str], int] = {}
    for r in results:
        seen[(r["label"], r["setting"])] = seen.get((r["label"], r["setting"]), 0) + (r["method"] == "run")
    for r in results:
        shared = seen[(r["label"], r["setting"])] > 1 or (r["method"] == "run" and any(
            o["method"] != "run" and (o["label"], o["setting"]) == (r["label"], r["setting"]) for o in results))
        r["row"] = f"{r['label']} [{Path(r['checkpoint']).parents[1].name}]" if r["method"] == "run" and shared \
            else r["label"]


def merge(out: Path, spec: SweepSpec, cells: Sequence[Cell], progress: bool = True) -> list[dict[str, Any]]:
    """The one table from every finished cell (module docstring); prints and returns the rows shown."""
    with _locked(out / ".merge.lock"):  # two workers finishing together: the later merge sees both results
        results = [r for r in (_read_json(cell_dir(out, c) / "result.json") for c in cells) if r is not None]
        missing = [f"{c.name}: {why_missing(out, c)}" for c in cells if not (cell_dir(out, c) / "result.json").exists()]
        _labels(results)
        _write_csv(out / "table1_runs.csv", RUN_COLUMNS,
                   [{**r, "method": r["row"], "seed": "" if r["seed"] is None else r["seed"]} for r in results])
        groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for r in results:
            groups.setdefault((r["row"], r["setting"]), []).append(r)
        table = []
        for (row, setting_name), members in groups.items():
            setting = next(s for s in SETTINGS if s.name == setting_name)
            entry: dict[str, Any] = {"method": row, "setting": setting_name, "fov_deg": members[0]["fov_deg"],
                                     "num_humans": members[0]["num_humans"], "episodes": members[0]["episodes"],
                                     "seeds": len(members), "paper_social_score": paper_value(row, setting),
                                     "checkpoint": ";".join(m["checkpoint"] for m in members)}
            for metric in METRICS:  # (a metric may be undefined in a run: nav time without an arrival)
                values = [float(m[metric]) for m in members if _finite(m.get(metric))]
                entry[metric], entry[f"{metric}_ci95"] = mean_ci95(values) if values else (None, None)
            speeds = [float(m["updates_per_s"]) for m in members if m.get("updates_per_s") is not None]
            entry["updates_per_s"] = round(sum(speeds) / len(speeds), 3) if speeds else None
            table.append(entry)
        for entry, rank in zip(table, ranks(table), strict=True):  # within its setting, unambiguous metrics only
            entry["rank"] = rank
        _write_csv(out / "table1.csv", TABLE_COLUMNS, table)
        rows = [{k: "" if v is None else str(v) for k, v in r.items()} for r in table]
        rows += [{**r, "setting": "humans10", "paper_social_score": str(paper_value(r["method"], SETTINGS[3]) or "")}
                 for r in list(rows) if r["setting"] == "fov360" and "humans10" in spec.settings]
        rows = [r for r in rows if r["setting"] in spec.settings]
        chosen = [s for s in SETTINGS if s.name in spec.settings]
        text = markdown(rows, chosen, spec.episodes)
        if missing:
            text += "\n**Cells not in this table**\n\n" + "".join(f"- {line}\n" for line in missing)
        atomic_write_text(out / "table1.md", text)
        partial = out / "table1.partial.png"
        plot(rows, chosen, partial)
        os.replace(partial, out / "table1.png")
        curves = write_curves(out, results)
    for line in missing:
        print(f"benchmark: missing cell {line}", file=sys.stderr)
    print(f"benchmark: {len(results)} of {len(cells)} cells in {out / 'table1.csv'}, {out / 'table1.md'} and "
          f"{out / 'table1.png'} (one row per cell: {out / 'table1_runs.csv'})"
          + (f"; learning curves of {curves} run(s) in {out / 'curves.png'}" if curves else ""))
    return rows


def write_curves(out: Path, results: Sequence[dict[str, Any]]) -> int:
    """``OUT/curves.png``: the validation curves of the results' trained runs (navistar.curves), a line per method
    and setting over its seeds; returns the number of runs drawn (0: none has a validation row, nothing written)."""
    from navistar.curves import plot_curves, read_run

    folders = [Path(r["checkpoint"]).parents[1] for r in results if r.get("checkpoint")]
    folders = [f for f in dict.fromkeys(folders) if (f / "curve.csv").is_file() and read_run(f).rows]
    if not folders:
        return 0
    plot_curves(folders, out / "curves.png", title="Table I's trained runs: validation curves, mean over seeds, "
                                                   "band = their range")
    return len(folders)


def _write_csv(path: Path, columns: Sequence[str], rows: list[dict[str, Any]]) -> None:
    import io

    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(columns), extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row.get(k) for k in columns})
    atomic_write_text(path, buffer.getvalue())


def all_cells(spec: SweepSpec) -> list[Cell]:
    """The indexed cells, then the found runs' (those run only where the sweep is started by hand)."""
    return [*sweep_cells(spec), *found_cells(spec)]


def cell_by_name(out: Path, name: str) -> Cell:
    data = _read_json(out / "cells" / name / "cell.json")
    if data is None:
        raise ConfigError(f"--cell: {out / 'cells' / name / 'cell.json'} does not exist or is not a cell")
    return Cell.from_dict(data)


def cell_by_index(spec: SweepSpec, index: int) -> Cell:
    cells = sweep_cells(spec)
    if not 0 <= index < len(cells):
        raise ConfigError(f"--cell-index: the sweep has cells 0..{len(cells) - 1}, got {index}")
    return cells[index]
