"""What both placements do around the roles: validation (curve.csv, best.pt) and the final test."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from runtime.files import WriteError, atomic_write_text

if TYPE_CHECKING:
    from learner.main import LearnerLoop
    from navistar.training import TrainConfig

log = logging.getLogger("navistar.runners")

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
    return cfg.encoder.kind.upper() if cfg.encoder.is_value_network else cfg.learner.algorithm.upper()


def final_test(cfg: TrainConfig, run_dir: Path, progress: bool) -> dict[str, Any] | None:
    """The run's test: ``test_episodes`` held-out cases with the ``test_checkpoint`` policy -> ``test.json``.

    With ``test_checkpoint=best`` and no validation yet (no best.pt), the last policy is tested (and said).
    """
    from learner.agent import load_policy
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
