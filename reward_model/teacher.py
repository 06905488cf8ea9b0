"""The scripted teacher: a documented social ground truth and B-Pref's simulated-teacher options.

Ground-truth reward of one step (all read from the observations the query
carries, newest history slot, so a teacher in any language can compute it):

* progress: ``w_p * (|g| - |g'|)`` (metres gained toward the goal; 0 on a collision step);
* arrival: ``+success_bonus`` when the step ends the episode (``terminated``) within one robot
  radius of the goal;
* collision: ``-collision_penalty`` when the step ends the episode anywhere else;
* discomfort: ``-w_d * (d_u - d)`` when the closest visible human's surface distance ``d`` in the
  reached observation is below ``d_u = 0.45 m`` (the paper's social-score threshold);
* time: ``-time_penalty`` every step.

Padded steps (``valid = 0``) count nothing. A segment's return is
``Σ_t γ^(L-1-t) r_t`` (γ = 1 unless myopic). Labels (B-Pref): skip when both
|returns| are below ``skip_threshold`` x the mean |segment return| seen so far;
equal when the returns differ by less than ``equal_threshold`` x that mean;
otherwise the larger return wins (β <= 0) or the winner is drawn with
``P[right] = sigmoid(β (R1 - R0))``; then flipped with probability ``eps_mistake``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from reward_model.config import TeacherConfig


def step_rewards(arrays: Mapping[str, np.ndarray], cfg: TeacherConfig) -> np.ndarray:
    """Ground-truth reward per step (..., L) of segment arrays with leading dims (..., L)."""
    robot = np.asarray(arrays["robot"], np.float64)
    nxt_robot = np.asarray(arrays["next_robot"], np.float64)
    humans = np.asarray(arrays["next_agents"], np.float64)[..., -1, 1:, :]
    visible = np.asarray(arrays["next_visible"])[..., -1, 1:] != 0
    valid = np.asarray(arrays["valid"]) != 0
    terminated = np.asarray(arrays["terminated"]) != 0
    g0 = np.linalg.norm(robot[..., :2], axis=-1)
    g1 = np.linalg.norm(nxt_robot[..., :2], axis=-1)
    radius = nxt_robot[..., 5]
    dist = np.linalg.norm(humans[..., :2], axis=-1) - humans[..., 4] - radius[..., None]
    dist = np.where(visible, dist, np.inf).min(axis=-1)
    success = terminated & (g1 < radius + 1e-6)
    collision = terminated & ~success
    progress = np.where(collision, 0.0, g0 - g1)
    intrusion = np.clip(cfg.discomfort_dist - dist, 0.0, cfg.discomfort_dist)
    r = (cfg.progress_weight * progress + cfg.success_bonus * success - cfg.collision_penalty * collision
         - cfg.discomfort_weight * np.where(collision, 0.0, intrusion) - cfg.time_penalty)
    return np.where(valid, r, 0.0)


def segment_returns(arrays: Mapping[str, np.ndarray], cfg: TeacherConfig) -> np.ndarray:
    """Ground-truth (possibly myopic) return of segments: (..., L) arrays -> (...)."""
    r = step_rewards(arrays, cfg)
    L = r.shape[-1]
    weights = cfg.gamma ** np.arange(L - 1, -1, -1, dtype=np.float64)
    return (r * weights).sum(-1)


class ScriptedTeacher:
    """Labels query pairs by :func:`segment_returns` with B-Pref's teacher options."""

    def __init__(self, cfg: TeacherConfig | None = None) -> None:
        self.cfg = cfg or TeacherConfig()
        self.rng = np.random.default_rng(self.cfg.seed)
        self._abs_sum = 0.0
        self._abs_count = 0

    def label_returns(self, r0: float, r1: float) -> str:
        cfg = self.cfg
        self._abs_sum += abs(r0) + abs(r1)
        self._abs_count += 2
        scale = self._abs_sum / self._abs_count
        if cfg.skip_threshold > 0 and max(abs(r0), abs(r1)) < cfg.skip_threshold * scale:
            return "skip"
        if cfg.equal_threshold > 0 and abs(r0 - r1) < cfg.equal_threshold * scale:
            return "equal"
        if cfg.beta > 0:
            p_right = 1.0 / (1.0 + np.exp(-cfg.beta * (r1 - r0)))
            label = "right" if self.rng.random() < p_right else "left"
        elif r0 == r1:
            return "equal"
        else:
            label = "right" if r1 > r0 else "left"
        if cfg.eps_mistake > 0 and self.rng.random() < cfg.eps_mistake:
            label = "left" if label == "right" else "right"
        return label

    def label(self, query_arrays: Mapping[str, np.ndarray]) -> str:
        """Label a ``preference_query``'s arrays (leading dim 2: left, right)."""
        r = segment_returns(query_arrays, self.cfg)
        return self.label_returns(float(r[0]), float(r[1]))
