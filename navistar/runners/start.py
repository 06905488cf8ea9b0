"""Starting a run as ``navistar train`` and ``navistar prepare`` do.

The run config comes from the command line's choices (:class:`RunChoices`); a new run, or one resumed from its
folder, is checked for everything that can be refused before a file is written or a process started, and a run
folder in which nothing ran is left as it was (:class:`FolderState`). Then one of the two placements trains it
(:func:`navistar.runners.serial.train`, :func:`navistar.runners.cluster.train`).
"""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.config import ConfigError
from runtime.files import WriteError

if TYPE_CHECKING:
    from navistar.training import TrainConfig


@dataclass(frozen=True)
class RunChoices:
    """What the command line chose of a run config: a preset or a config file, then the actors, the budget and
    the overrides on top."""

    preset: str = "quick"
    config: str | None = None  # a training config JSON instead of the preset
    overrides: Sequence[str] = ()  # KEY=VALUE
    actors: int | None = None  # cluster.num_actors
    minutes: float | None = None  # time_budget_s = 60 x minutes

    def train_config(self) -> TrainConfig:
        from navistar.training import TrainConfig

        cfg = TrainConfig.load(self.config) if self.config else TrainConfig.preset(self.preset)
        if self.actors is not None:
            cfg = cfg.with_overrides([f"cluster.num_actors={self.actors}"])
        if self.minutes is not None:
            cfg = cfg.replace(time_budget_s=60.0 * self.minutes)
        return cfg.with_overrides(self.overrides)


class FolderState:
    """What a run folder held before a command that may fail before anything ran: its entries, and config.json's
    bytes (a --resume may rewrite it). :meth:`restore` removes what was added and puts config.json back."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.existed = folder.exists()
        try:
            self.entries: set[str] | None = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
            config = folder / "config.json"
            self.config = config.read_bytes() if config.is_file() else None
        except OSError:  # a folder this process cannot read: it will not touch it either
            self.entries, self.config = None, None

    def restore(self) -> None:
        if self.entries is None or (self.existed and not self.folder.is_dir()):
            return
        with contextlib.suppress(OSError):  # best effort: on a read-only disk nothing was written anyway
            if not self.existed:
                if self.folder.is_dir():
                    shutil.rmtree(self.folder)
                return
            for entry in self.folder.iterdir():
                if entry.name not in self.entries:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
            config = self.folder / "config.json"
            if self.config is not None and config.read_bytes() != self.config:
                from runtime.files import atomic_write

                atomic_write(config, lambda fh: fh.write(self.config))


def train_command(choices: RunChoices, run_dir: str | None = None, *, run_id: str | None = None,
                  resume: bool = False, serial: bool = False, progress: bool = True) -> int:
    """``navistar train``: train a new run in ``run_dir`` (default runs/navistar-DATE-TIME), or with ``resume``
    continue the one there; returns the exit code. A refusal before the run started leaves the folder as it was
    and is a ConfigError (one line, exit 2)."""
    folder = Path(run_dir) if run_dir else Path("runs") / time.strftime("navistar-%Y%m%d-%H%M%S")
    before = FolderState(folder)
    started = False

    def now_started() -> None:
        nonlocal started
        started = True

    try:
        return _train(choices, folder, run_id, resume, serial, progress, now_started)
    except (ConfigError, WriteError, OSError) as err:
        if started:
            raise
        before.restore()  # nothing ran: the folder is left as it was (a new one is removed again)
        if isinstance(err, WriteError):  # refused at start, like any bad input: one line, exit 2
            raise ConfigError(str(err)) from None
        if not isinstance(err, (ConfigError, FileNotFoundError)):  # e.g. a folder that cannot be made
            raise ConfigError(f"--run-dir: cannot start a run in {str(folder)!r}: {err.strerror or err}") from None
        raise


def _train(choices: RunChoices, run_dir: Path, run_id: str | None, resume: bool, serial: bool, progress: bool,
           started: Callable[[], None]) -> int:
    """``started`` is called once the run's work begins (an error before it ran nothing)."""
    cfg = _resumed_config(choices, run_dir) if resume else _new_config(choices, run_dir)
    # Everything that can be refused is refused here, before a file is written or a process started.
    zenoh_id = None if serial else run_id_of(run_id, run_dir)
    if not serial:
        from navistar.runners.cluster import check_listen

        check_listen(cfg.cluster.listen)
    if resume:  # a damaged checkpoint, or another run's (a STAR one in an MLP run), continues nothing
        from navistar.runners.hooks import check_run_dir

        check_run_dir(cfg, run_dir, resume=True)
        cfg = resume_changes(cfg, choices, run_dir)
    if serial:
        import logging

        from navistar.runners.serial import train

        # One process: show our own milestones (reward-model versions, the PEBBLE switch), not libraries' chatter.
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        logging.getLogger("navistar").setLevel(logging.INFO)
    else:
        from navistar.runners.cluster import train
    summary = train(cfg, run_dir, resume=resume, progress=progress, started=started, run_id=zenoh_id)
    if summary["failure"] is not None:
        print(f"navistar train: {summary['failure']}", file=sys.stderr)
        return summary["exit_code"]
    print(f"run folder: {summary['run_dir']}  checkpoint: {summary['checkpoint']}")
    return 0


def _resumed_config(choices: RunChoices, run_dir: Path) -> TrainConfig:
    """The saved config of the run in ``run_dir``, refused where there is nothing to continue."""
    from navistar.training import TrainConfig

    if not (run_dir / "config.json").is_file():
        raise ConfigError(f"--resume: {str(run_dir)!r} holds no run (no config.json); drop --resume to start one")
    if not (run_dir / "checkpoints" / "last.pt").is_file():
        raise ConfigError(f"--resume: {str(run_dir)!r} has no checkpoint yet (checkpoints/last.pt), so there is "
                          "nothing to continue; start a new run in another --run-dir")
    cfg = TrainConfig.load(run_dir / "config.json")
    if choices.overrides or choices.config:
        raise ConfigError("--resume: the run's saved config.json is used; --set/--config are not allowed")
    return cfg


def _new_config(choices: RunChoices, run_dir: Path) -> TrainConfig:
    cfg = choices.train_config()
    if (run_dir / "config.json").exists():
        raise ConfigError(f"--run-dir: {str(run_dir)!r} already holds a run; use --resume or a new folder")
    return cfg


def resume_changes(cfg: TrainConfig, choices: RunChoices, run_dir: Path) -> TrainConfig:
    """--minutes / --actors given with --resume: honoured (said so, and saved in the run's config.json)."""
    changed = cfg
    if choices.minutes is not None:
        changed = changed.replace(time_budget_s=60.0 * choices.minutes)
        print(f"--resume: the run's total budget is now {choices.minutes:g} min (wall time summed over resumes; "
              f"it was {'none' if cfg.time_budget_s is None else f'{cfg.time_budget_s / 60:g} min'})")
    if choices.actors is not None:
        changed = changed.with_overrides([f"cluster.num_actors={choices.actors}"])
        print(f"--resume: {choices.actors} local actor processes (was {cfg.cluster.num_actors})")
    if changed != cfg:
        changed.save(run_dir / "config.json")  # every role of the resumed run reads it there
    return changed


def run_id_of(run_id: str | None, run_dir: Path) -> str:
    """The run's Zenoh id (--run-id, or the folder's name), checked before anything is written."""
    from protocol.keys import check_id

    chosen = run_id or run_dir.name.replace(" ", "-")[:64]
    try:
        return check_id("--run-id" if run_id else "--run-id (the run folder's name)", chosen)
    except ValueError as err:
        raise ConfigError(f"{err}{'' if run_id else '; pass --run-id'}") from None


def prepare_command(choices: RunChoices, run_dir: Path, kubernetes: str | None = None) -> int:
    """``navistar prepare``: write the run folder's config.json and credentials without starting it
    (:func:`navistar.runners.cluster.prepare`); ``kubernetes``: also the run's objects for
    deploy/k8s/navistar.yaml there."""
    from navistar.runners.cluster import prepare

    cfg = choices.train_config()
    if kubernetes and not (cfg.cluster.listen.startswith("tls/") and cfg.cluster.remote_actors > 0):
        raise ConfigError("--kubernetes: the actors' pods reach the head over the network, so the run needs "
                          "--set cluster.listen=tls/0.0.0.0:PORT and cluster.remote_actors > 0 "
                          f"(got listen={cfg.cluster.listen}, remote_actors={cfg.cluster.remote_actors})")
    if kubernetes and not cfg.cluster.listen.endswith(":7447"):
        print(f"navistar prepare: warning: deploy/k8s/navistar.yaml's Service and the actors' ROUTER use port 7447, "
              f"this run listens on {cfg.cluster.listen}: change the port there too", file=sys.stderr)
    written = prepare(cfg, run_dir)
    print(f"prepared {run_dir}: " + ", ".join(str(p.relative_to(run_dir)) for p in written))
    if len(written) > 1:
        print("the secrets/ files are passwords (mode 0600): give each machine only its own file")
    if kubernetes:
        from deploy.kubernetes import write_run_objects

        path = write_run_objects(run_dir, Path(kubernetes))
        print(f"Kubernetes: `kubectl apply -f {path}` (ConfigMap navistar-config, Secrets navistar-head and "
              f"navistar-actors), then `kubectl apply -f deploy/k8s/navistar.yaml` with the actors Job's "
              f"completions and parallelism set to {cfg.cluster.remote_actors}")
    return 0
