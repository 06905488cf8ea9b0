"""What both placements do around the roles: the run folder's resume check, validation (curve.csv, best.pt), the
final test and the run's summary."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from navistar.builders import run_builder
from runtime.config import ConfigError
from runtime.files import WriteError, atomic_write_text

if TYPE_CHECKING:
    from learner.main import LearnerLoop
    from navistar.training import TrainConfig

log = logging.getLogger("navistar.runners")

# What either placement's train() returns (run_summary); a placement leaves None what it does not measure.
SUMMARY_KEYS = ("run_dir", "checkpoint", "best_checkpoint", "exit_code", "failure", "env_steps", "updates",
                "episodes", "train_success_rate", "episode_return", "wall_time_s", "val", "best_val_success",
                "test", "test_table", "reward_model", "status")

CURVE_COLUMNS = ("wall_time_s", "env_steps", "updates", "val_success_rate", "val_collision_rate",
                 "val_timeout_rate", "val_nav_time", "val_social_score", "val_return")


class Validation:
    """Every ``eval_interval`` env steps: the deterministic policy on ``eval_episodes`` validation cases.

    Appends a row to ``RUN_DIR/curve.csv``, writes ``val/*`` to TensorBoard and keeps the best policy
    so far in ``checkpoints/best.pt``. Runs inside the learner (either placement): while it validates,
    the replay's ratio holds the actors back, so validation costs wall time, not replay ratio.
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, writer=None) -> None:
        """``writer``: a TensorBoard SummaryWriter; None: the learner loop's own (closed with it)."""
        self.cfg, self.writer = cfg, writer
        self.curve_path, self.best_path = run_dir / "curve.csv", run_dir / "checkpoints" / "best.pt"
        self.best, self.next_at, self.last = -1.0, cfg.eval_interval, None
        self.columns = CURVE_COLUMNS
        if self.curve_path.exists():  # a resumed run: continue its curve (in its own columns) and its best
            lines = self.curve_path.read_text().splitlines()
            rows = lines[1:]
            if lines and lines[0]:
                self.columns = tuple(lines[0].split(","))
            values = [float(r.split(",")[3]) for r in rows if r]
            self.best = max(values, default=-1.0)
            if rows:
                self.next_at = int(float(rows[-1].split(",")[1])) + cfg.eval_interval
        else:
            atomic_write_text(self.curve_path, ",".join(CURVE_COLUMNS) + "\n")

    def __call__(self, loop: LearnerLoop) -> None:
        steps, every = loop.worker.env_steps, self.cfg.eval_interval
        if not every or steps < self.next_at:
            return
        self.next_at = (steps // every + 1) * every
        self.last = m = self.evaluate(loop)
        values = {"wall_time_s": loop.elapsed_s(), "env_steps": steps, "updates": loop.agent.num_updates,
                  **{f"val_{k}": m.get(k) for k in ("success_rate", "collision_rate", "timeout_rate", "nav_time",
                                                    "social_score", "return")}}
        row = [values.get(c) for c in self.columns]
        line = ",".join("" if v is None else f"{v:.6g}" if isinstance(v, float) else str(v) for v in row) + "\n"
        try:
            with open(self.curve_path, "a") as fh:
                fh.write(line)
        except OSError as err:  # disk full / read-only: validation's curve has a gap, the learner trains on
            log.warning("validation: cannot write %s (%s); training continues", self.curve_path, err)
        loop.hook_stats["val_success_rate"] = m["success_rate"]  # the run's progress bar and curve show it
        if m["success_rate"] > self.best:
            try:
                loop.checkpoint(self.best_path)
                self.best = m["success_rate"]
            except WriteError as err:  # best.pt keeps the previous best; the next better policy tries again
                log.warning("validation: %s; training continues (best.pt keeps success %.2f)", err, self.best)
        log.info("validation at %d env steps: success %.2f (best %.2f)", steps, m["success_rate"], self.best)

    def evaluate(self, loop: LearnerLoop) -> dict[str, Any]:
        from navistar.evaluation import evaluate_policy

        cfg = self.cfg
        result = evaluate_policy(loop.agent.policy(deterministic=True), cfg.env, episodes=cfg.eval_episodes,
                                 stream="val", num_envs=cfg.eval_num_envs, progress=False,
                                 name=policy_name(cfg))
        writer = self.writer if self.writer is not None else loop.writer
        if writer is not None:
            for key in ("success_rate", "collision_rate", "timeout_rate", "nav_time", "social_score", "return"):
                if result.metrics.get(key) is not None:
                    writer.add_scalar(f"val/{key}", result.metrics[key], loop.worker.env_steps)
        return result.metrics


def policy_name(cfg: TrainConfig) -> str:
    """What the tables call the trained policy: SAC's or PPO's, or the value-network baseline's (CADRL / SARL)."""
    return run_builder(cfg).policy_name(cfg)


def check_run_dir(config: TrainConfig, run_dir: Path, resume: bool) -> None:
    """Both placements' check before a run starts in ``run_dir``: a new run needs a folder without a checkpoint;
    a resumed one its checkpoint, the same env / encoder / learner sections as its saved config.json, and a
    checkpoint this run can continue (learner.agent.read_resumable)."""
    from learner.agent import read_resumable
    from navistar.training import TrainConfig

    last = run_dir / "checkpoints" / "last.pt"
    if not resume:
        if last.exists():
            raise FileExistsError(f"{str(run_dir)!r} already holds a run; pass resume=True or use a new run_dir")
        return
    if not last.is_file():
        raise FileNotFoundError(f"resume: no checkpoint at {str(last)!r}")
    saved = TrainConfig.load(run_dir / "config.json")
    for section in ("env", "encoder", "learner"):
        if getattr(saved, section) != getattr(config, section):
            raise ConfigError(f"{section}: differs from the run being resumed ({run_dir / 'config.json'})")
    read_resumable(last, config.env, config.encoder, config.learner)


def run_summary(cfg: TrainConfig, run_dir: Path, status: dict[str, float], exit_code: int = 0,
                **measured: Any) -> dict[str, Any]:
    """A run's summary, the same keys (SUMMARY_KEYS) from either placement: ``status`` is the run monitor's last
    summary (deploy.monitor.RunMonitor.summary), ``measured`` what the placement measured itself; the validation
    figures come from curve.csv unless measured."""
    summary: dict[str, Any] = dict.fromkeys(SUMMARY_KEYS)
    summary.update(run_dir=str(run_dir), checkpoint=str(run_dir / "checkpoints" / "last.pt"),
                   best_checkpoint=str(run_dir / "checkpoints" / "best.pt"), exit_code=exit_code,
                   env_steps=int(status.get("env_steps", 0)), updates=int(status.get("updates", 0)), status=status)
    if "val" not in measured:
        summary["val"], summary["best_val_success"] = _curve_validation(run_dir / "curve.csv")
    summary.update(measured)
    return summary


def _curve_validation(path: Path) -> tuple[dict[str, float] | None, float | None]:
    """The last validation row of ``curve.csv`` (its val_* columns, without the prefix) and the best success."""
    try:
        rows = [r.split(",") for r in path.read_text().splitlines()[1:] if r]
    except OSError:
        return None, None
    if not rows:
        return None, None
    columns = [c.removeprefix("val_") for c in CURVE_COLUMNS[3:]]
    last = {name: float(v) for name, v in zip(columns, rows[-1][3:], strict=False) if v}
    return last, max(float(r[3]) for r in rows)


def final_test(cfg: TrainConfig, run_dir: Path, progress: bool) -> dict[str, Any] | None:
    """The run's test: ``test_episodes`` held-out cases with the ``test_checkpoint`` policy -> ``test.json``.

    With ``test_checkpoint=best`` and no validation yet (no best.pt), the last policy is tested (and said).
    """
    from navistar.builders import load_policy
    from navistar.evaluation import evaluate_policy

    checkpoint = run_dir / "checkpoints" / f"{cfg.test_checkpoint}.pt"
    if not checkpoint.is_file():
        log.warning("no %s yet (no validation ran): testing checkpoints/last.pt", checkpoint.name)
        checkpoint = run_dir / "checkpoints" / "last.pt"
    print(f"checkpoint: {checkpoint}")
    if not cfg.test_episodes:
        return None
    policy, env_cfg = load_policy(checkpoint)
    result = evaluate_policy(policy, env_cfg, episodes=cfg.test_episodes, stream="test", num_envs=cfg.eval_num_envs,
                             progress=progress, name=policy_name(cfg))
    result.save_json(run_dir / "test.json")
    print(result.table())
    return {**result.metrics, "table": result.table()}


def final_test_summary(cfg: TrainConfig, run_dir: Path, progress: bool, writer=None,
                 env_steps: int = 0) -> dict[str, Any]:
    """The final test as summary entries (``test``, ``test_table``); ``writer``: also its test/* scalars."""
    test = final_test(cfg, run_dir, progress=progress)
    if test is None:
        return {"test": None, "test_table": None}
    table = test.pop("table")
    if writer is not None:
        for key, value in test.items():
            if isinstance(value, (int, float)):
                writer.add_scalar(f"test/{key}", value, env_steps)
    return {"test": test, "test_table": table}
