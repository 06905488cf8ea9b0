"""What a training run shows while it runs, in either placement.

A :class:`RunMonitor` keeps the roles' newest status in one table and turns it into the run's
summary: the progress bar, the curve (``cluster_curve.csv`` and TensorBoard ``cluster/<column>``,
step = updates) and the warnings about the learned reward. The supervisor feeds it from the router
(status and episodes messages, liveliness); the serial runner feeds the same monitor from its
in-process roles' reports. Both call :meth:`RunMonitor.tick` about twice a second.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

log = logging.getLogger("navistar.deploy")


@dataclass
class ClusterView:
    """The newest status stats per role instance (``"role/id"``), who is alive, the recent episode outcomes."""

    status: dict[str, dict[str, float]] = field(default_factory=dict)
    alive: set[str] = field(default_factory=set)
    outcomes: deque = field(default_factory=lambda: deque(maxlen=200))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def role_stats(self, role: str) -> list[dict[str, float]]:
        with self.lock:
            return [s for key, s in self.status.items() if key.startswith(f"{role}/")]


class RunMonitor:
    """The run's status table, summary, progress bar, curve and learned-reward warnings (module docstring)."""

    CURVE_COLUMNS = ("wall_time_s", "env_steps", "updates", "updates_per_s", "env_steps_per_s", "replay_size",
                     "policy_lag", "learner_wait", "success_rate", "actors_alive", "collision_rate", "timeout_rate",
                     "learner_cpu", "replay_cpu", "actors_cpu", "reward_model_cpu", "sources_cpu",
                     "reward_version", "reward_holdout_accuracy", "reward_labels", "arrival_value", "collision_value",
                     "learner_reward_version", "learner_waiting_for_reward", "reward_teacher_agreement",
                     "sac_arrival", "sac_collision",
                     "val_success_rate", "learner_updates_lost", "replicas", "replica_shares_missed")

    def __init__(self, curve_path: Path | None = None, curve_every_s: float = 10.0, tb_dir: Path | None = None,
                 progress: bool = True, desc: str = "training", waiting_hint: str = "",
                 name: str = "supervisor", resumed: bool = False) -> None:
        """``waiting_hint``: what the warning says to do while the learner waits for its first learned reward;
        ``name`` heads the warnings (``[name] warning: ...``); ``resumed``: the run continues one whose curve is
        at ``curve_path``, and its wall time, env steps and updates continue from the curve's last row."""
        self.view = ClusterView()
        self.name = name
        self.curve_path, self.curve_every_s, self.tb_dir = curve_path, curve_every_s, tb_dir
        self.waiting_hint = waiting_hint
        self.bar = tqdm(desc=desc, unit="upd", disable=not progress, dynamic_ncols=True)
        self._started = time.monotonic()
        self._last_curve = float("-inf")  # the first row at once (monotonic time starts at boot)
        self._curve_columns: tuple[str, ...] | None = None
        self._curve_failing = False
        self._tb = None
        self._sign_checked_version = 0.0
        self._waiting_since: float | None = None
        self._last_waiting_warning = float("-inf")
        # What the run had done before this resume (zeros for a new run): the curve's newest whole row.
        self.before = self._last_curve_row() if resumed else {}
        self._started -= self.before.get("wall_time_s", 0.0)

    def _last_curve_row(self) -> dict[str, float]:
        """wall_time_s, env_steps, updates and learner_updates_lost of the curve's newest whole row ({}: none; a
        row torn by a killed supervisor is skipped)."""
        wanted = ("wall_time_s", "env_steps", "updates", "learner_updates_lost")
        try:
            lines = self.curve_path.read_text().splitlines() if self.curve_path is not None else []
        except OSError:
            return {}
        if not lines:
            return {}
        header = lines[0].split(",")
        for line in reversed(lines[1:]):
            cells = line.split(",")
            if len(cells) != len(header):
                continue
            try:
                row = {name: float(cells[header.index(name)]) for name in wanted if name in header}
            except ValueError:
                continue
            return {k: v for k, v in row.items() if v == v}  # NaN (not measured then) counts as nothing
        return {}

    # ---------------------------------------------------------------- inputs
    def record_status(self, role: str, node_id: str, state: str, stats: dict[str, float]) -> None:
        """The newest status of ``role/node_id`` (what a ``status`` message carries)."""
        key = f"{role}/{node_id}"
        stats = dict(stats)
        with self.view.lock:
            if role == "actor" and "env_steps" in stats:
                # A restarted actor counts from 0 again: keep what its predecessors collected, so the run's
                # env-step counter never goes backwards.
                before = self.view.status.get(key, {})
                offset = before.get("_env_steps_offset", 0.0)
                if stats["env_steps"] + offset < before.get("env_steps", 0.0):
                    offset = before["env_steps"]
                stats["env_steps"] += offset
                stats["_env_steps_offset"] = offset
            if role == "learner" and "updates" in stats:
                # A learner restarted from its checkpoint redoes the updates made since: the run's count stays
                # at its peak until it passes it again (curves never go back), and what was redone is counted.
                before = self.view.status.get(key) or self._learner_before()
                peak = max(before.get("_updates_peak", 0.0), before.get("updates", 0.0))
                lost = before.get("_updates_lost", 0.0)
                if stats["updates"] < before.get("_updates_seen", 0.0):
                    lost += before["_updates_seen"] - stats["updates"]
                stats["_updates_seen"] = stats["updates"]
                stats["_updates_lost"] = lost
                stats["_updates_peak"] = max(peak, stats["updates"])
            self.view.status[key] = {**stats, "_at": time.monotonic(), "_stopped": float(state == "stopped"),
                                     "_waiting_for_reward": float(state == "waiting for reward")}

    def _learner_before(self) -> dict[str, float]:
        """The learner as the resumed run's curve left it: a resumed learner below its count redid updates."""
        if "updates" not in self.before:
            return {}
        updates = self.before["updates"]
        return {"updates": updates, "_updates_peak": updates, "_updates_seen": updates,
                "_updates_lost": self.before.get("learner_updates_lost", 0.0)}

    def record_outcomes(self, outcomes: Iterable[int]) -> None:
        """Finished episodes' outcome codes (protocol OUTCOME_CODES)."""
        with self.view.lock:
            self.view.outcomes.extend(int(o) for o in outcomes)

    def set_alive(self, name: str, alive: bool) -> None:
        with self.view.lock:
            (self.view.alive.add if alive else self.view.alive.discard)(name)

    # --------------------------------------------------------------- summary
    def summary(self) -> dict[str, float]:
        learner = (self.view.role_stats("learner") or [{}])[0]
        replay = (self.view.role_stats("replay") or [{}])[0]
        reward = (self.view.role_stats("reward") or [{}])[0]
        actors = self.view.role_stats("actor")
        with self.view.lock:
            outcomes = list(self.view.outcomes)
            alive = list(self.view.alive)
            rejected = sum(s.get("rejected", 0.0) for s in self.view.status.values())
        return {
            "updates": max(learner.get("updates", 0.0), learner.get("_updates_peak", 0.0),
                           self.before.get("updates", 0.0)),
            # Updates a restarted learner had to redo (made after its newest checkpoint, before it was killed).
            "learner_updates_lost": learner.get("_updates_lost", self.before.get("learner_updates_lost", 0.0)),
            "updates_per_s": learner.get("updates_per_s", 0.0),
            "learner_waiting_for_reward": learner.get("_waiting_for_reward", 0.0),
            "learner_wait": learner.get("wait_fraction", 0.0),
            # Updates between the newest published policy and the ones actors act with.
            "policy_lag": (learner.get("policy_version", 0.0) - sum(a.get("policy_version", 0.0) for a in actors)
                           / len(actors)) if actors else 0.0,
            "sample_age": learner.get("sample_age", 0.0),
            "policy_version": learner.get("policy_version", 0.0),
            # The actors' steps, after what the run stepped before a resume (its actors count from 0 again).
            "env_steps": self.before.get("env_steps", 0.0) + sum(a.get("env_steps", 0.0) for a in actors),
            "env_steps_per_s": sum(a.get("env_steps_per_s", 0.0) for a in actors),
            "replay_size": replay.get("size", 0.0),
            # Transitions lost on the way to the replay: what it counted from the actors' skipped message numbers
            # (sent while it was down, or stored after its last snapshot), and what the actors sent after its last
            # status before it fell silent (the share of that at risk).
            "replay_missed_transitions": replay.get("missed_transitions", 0.0),
            "actors_sent_while_replay_silent": sum(a.get("sent_while_replay_silent", 0.0) for a in actors),
            # Of the newest 200 episodes (protocol OUTCOME_CODES: 1 success, 2 collision, 3 timeout).
            "success_rate": (outcomes.count(1) / len(outcomes)) if outcomes else 0.0,
            "collision_rate": (outcomes.count(2) / len(outcomes)) if outcomes else 0.0,
            "timeout_rate": (outcomes.count(3) / len(outcomes)) if outcomes else 0.0,
            "actors_alive": float(sum(1 for name in alive if name.startswith("actor/"))),
            "actor_policy_version": max((a.get("policy_version", 0.0) for a in actors), default=0.0),
            "rejected": rejected,
            # Cores each role used over its last status period (Node.report; NaN in one process, where the
            # roles share it); the learner's share is what training speed follows on a shared machine.
            "learner_cpu": learner.get("cpu_share", float("nan")),
            "replay_cpu": replay.get("cpu_share", float("nan")),
            "actors_cpu": sum(a.get("cpu_share", float("nan")) for a in actors) if actors else float("nan"),
            "reward_model_cpu": sum(s.get("cpu_share", 0.0) for s in self.view.role_stats("reward")),
            "sources_cpu": sum(s.get("cpu_share", 0.0) for s in self.view.role_stats("source")),
            # The learned reward (reward-model status; NaN in a handcrafted-reward run): version, held-out
            # preference accuracy, and what it pays for arriving / colliding, in std of an ordinary step.
            "reward_version": reward.get("reward_version", float("nan")),
            "learner_reward_version": learner.get("reward_version", 0.0),
            "reward_holdout_accuracy": reward.get("holdout_accuracy", float("nan")),
            "reward_labels": reward.get("labels", float("nan")),
            "arrival_value": reward.get("arrival_value", float("nan")),
            "collision_value": reward.get("collision_value", float("nan")),
            # How often r̂ orders the newest policy's segments as the scripted teacher's ground truth does.
            "reward_teacher_agreement": reward.get("teacher_agreement", float("nan")),
            # What SAC gets for those outcomes after outcome dominance (clamp or ratio; learner status).
            "sac_arrival": learner.get("sac_arrival", float("nan")),
            "sac_collision": learner.get("sac_collision", float("nan")),
            # The learner's newest validation (navistar.runners.hooks.Validation), NaN before the first.
            "val_success_rate": learner.get("val_success_rate", float("nan")),
            # Data-parallel replicas that took a share of the learner's last update, and shares never counted
            # (learner/replicas.py; NaN in a run without replicas).
            "replicas": learner.get("replicas", float("nan")),
            "replica_shares_missed": learner.get("replica_shares_missed", float("nan")),
        }

    def tick(self) -> dict[str, float]:
        """Bar, curve and warnings from the newest status; returns the summary."""
        s = self.summary()
        self.update_bar(s)
        self.log_curve(s)
        self.warn_if_waiting_for_reward(s)
        self.check_reward_signs(s)
        return s

    # ------------------------------------------------------------ the outputs
    def update_bar(self, s: dict[str, float]) -> None:
        self.bar.n = int(s["updates"])
        val = s["val_success_rate"]
        cpu = s["learner_cpu"]
        self.bar.set_postfix_str(
            f"env {int(s['env_steps'])} ({s['env_steps_per_s']:.0f}/s) upd/s {s['updates_per_s']:.1f} "
            f"replay {int(s['replay_size'])} lag {s['policy_lag']:.1f} "
            # The actors' newest 200 episodes (exploring, older policies): it lags the validation (val).
            f"actors' succ {s['success_rate']:.2f} coll {s['collision_rate']:.2f}"
            + ("" if val != val else f" val {val:.2f}")
            + f" actors {int(s['actors_alive'])}" + ("" if cpu != cpu else f" learner cpu {cpu:.2f}")
            + ("" if s["replicas"] != s["replicas"] else f" replicas {int(s['replicas'])}")
            + self.reward_text(s), refresh=False)
        self.bar.refresh()

    @staticmethod
    def reward_text(s: dict[str, float]) -> str:
        if s["reward_version"] != s["reward_version"]:  # NaN: no reward model in this run
            return ""
        acc, agreement = s["reward_holdout_accuracy"], s["reward_teacher_agreement"]
        return (f" r̂ v{int(s['reward_version'])} acc {'-' if acc != acc else f'{acc:.2f}'} "
                f"agr {'-' if agreement != agreement else f'{agreement:.2f}'} "
                f"arr {s['arrival_value']:+.1f} col {s['collision_value']:+.1f}"
                + ("" if s["sac_arrival"] != s["sac_arrival"]
                   else f" (SAC gets {s['sac_arrival']:+.0f}/{s['sac_collision']:+.0f})"))

    def check_reward_signs(self, s: dict[str, float] | None = None) -> None:
        """Warn once per reward version whose terminal values contradict the teacher (arrival good, collision bad)."""
        s = s or self.summary()
        version, arrival, collision = s["reward_version"], s["arrival_value"], s["collision_value"]
        if version != version or version < 1 or version == self._sign_checked_version:
            return
        if arrival != arrival or collision != collision:
            return
        self._sign_checked_version = version
        wrong = [text for text, bad in ((f"arriving {arrival:+.1f}", arrival <= 0),
                                        (f"colliding {collision:+.1f}", collision >= 0)) if bad]
        if wrong:
            text = (f"[{self.name}] warning: learned reward v{int(version)} pays {' and '.join(wrong)} std of a step: "
                    "its sign disagrees with the teacher on terminal outcomes (SAC is being paid for the wrong thing)")
            log.warning(text)
            tqdm.write(text)

    def warn_if_waiting_for_reward(self, s: dict[str, float], after_s: float = 30.0, every_s: float = 60.0) -> None:
        """Say so, every minute, while the learner has waited for the first learned reward (no labels come)."""
        now = time.monotonic()
        if not s["learner_waiting_for_reward"]:
            self._waiting_since = None
            return
        self._waiting_since = self._waiting_since or now
        if now - self._waiting_since < after_s or now - self._last_waiting_warning < every_s:
            return
        self._last_waiting_warning = now
        labels = s["reward_labels"]
        tqdm.write(f"[{self.name}] warning: the learner has waited {now - self._waiting_since:.0f} s for the first "
                   f"learned reward ({'no reward model status' if labels != labels else f'{labels:.0f} labels'}); "
                   "training and the actors are paused until a preference source answers the reward model's "
                   f"queries{self.waiting_hint}")

    def log_curve(self, s: dict[str, float] | None = None) -> None:
        """Append the summary to ``curve_path`` (CSV) and TensorBoard every ``curve_every_s`` seconds."""
        now = time.monotonic()
        if self.curve_path is None or now - self._last_curve < self.curve_every_s:
            return
        self._last_curve = now
        s = {**(s or self.summary()), "wall_time_s": now - self._started}
        try:
            if self._curve_columns is None:  # a resumed run keeps the columns its file started with
                if self.curve_path.exists():
                    with open(self.curve_path) as fh:
                        header = fh.readline().strip().split(",")
                    self._curve_columns = tuple(header)
                    with open(self.curve_path, "rb+") as fh:  # a row torn by a kill stays a line of its own
                        size = fh.seek(0, 2)
                        if size:
                            fh.seek(size - 1)
                            if fh.read(1) != b"\n":
                                fh.write(b"\n")
                else:
                    self.curve_path.write_text(",".join(self.CURVE_COLUMNS) + "\n")
                    self._curve_columns = self.CURVE_COLUMNS
            with open(self.curve_path, "a") as fh:
                fh.write(",".join(f"{s.get(c, float('nan')):.6g}" for c in self._curve_columns) + "\n")
            self._curve_failing = False
            self._log_tensorboard(s)
        except OSError as err:  # disk full or read-only: training goes on, the curve has a gap; say it once
            if not self._curve_failing:
                log.warning("cannot write %s (%s); training continues without curve rows", self.curve_path, err)
                tqdm.write(f"[{self.name}] warning: cannot write {self.curve_path} ({err.strerror or err}); "
                           "training continues, the curve will have a gap")
            self._curve_failing = True

    def _log_tensorboard(self, s: dict[str, float]) -> None:
        if self.tb_dir is None:
            return
        if self._tb is None:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.tb_dir))
        step = int(s["updates"])
        for column in self.CURVE_COLUMNS:
            value = s.get(column, float("nan"))
            if column != "updates" and value == value:
                self._tb.add_scalar(f"cluster/{column}", value, step)

    def close(self) -> None:
        """The curve's last row (the run's final status), then the bar and TensorBoard are closed."""
        self._last_curve = float("-inf")
        self.log_curve()
        self.bar.close()
        if self._tb is not None:
            with contextlib.suppress(Exception):  # a full or read-only disk must not turn a clean stop into a crash
                self._tb.close()
