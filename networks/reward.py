"""The learned reward r̂(s, a): per-transition features, the ensemble, Bradley-Terry loss, and the learner's
:class:`LearnedReward`.

Shared by the reward-model service (which trains it on preferences) and the
learner (which relabels sampled batches with the newest weights it received).

Features (:func:`reward_features`) are computed from a stored transition: the
observation ``s`` (its newest history slot), the action ``a`` and the newest
slot of the observation reached, so r̂ can see the consequence of the action
(goal reached, contact with a human) without any handcrafted reward term:

* ``robot`` of ``s`` without its goal vector (6), the unit direction to the goal in ``s`` (2),
  ``action`` (2), the velocity of ``s'`` (2);
* progress: goal distance in ``s`` minus in ``s'`` (1);
* for the ``A - 1`` humans of ``s'`` sorted by surface distance (nearest first):
  ``[px, py, vx, vy, d]`` with ``d = |p| - r_human - r_robot`` (invisible ones
  are parked at ``d = FAR`` with zero position and velocity) (5 (A - 1));
* the smallest surface distance in ``s'`` and in ``s`` (2);
* the outcome switch (2): the goal distance of ``s'`` in robot radii (clipped to 3; below 1 =
  arrived) and ``terminated``: the step ended the episode (arrival or collision; a timeout is
  not terminal).

The MLPs read everything but the outcome switch, and nothing that says how far the
goal is: the teacher's return (and any sensible one) pays for how a step moves
relative to the goal, not for where the goal is, and an MLP that could see the
distance learned "close to the goal is good" from the arrivals and paid SAC more
for hovering 0.1 m short of the goal than for arriving (docs/reward_model.md). A
terminal step's r̂ is not the MLP's but a learned value per outcome and member
(``outcome``: arrival, collision), chosen by the outcome switch.

Positions and velocities are divided by ``SCALE`` (4 m) and clipped, progress is
multiplied by ``PROGRESS_SCALE``, surface distances are clipped to [-0.5, FAR = 2 m]:
the network sees finite O(1) inputs. The
ensemble is ``members`` MLPs (default 3 x 256, LeakyReLU, tanh output, after
B-Pref/PEBBLE) times ``output_scale``; r̂ is the ensemble mean. The outcome values
are unbounded: one step (an arrival, a collision) must be able to outweigh the
rest of a segment, which a bounded reward cannot do when a segment holds one step
against another's fifty.

Preference predictor (paper eq. 17) and loss (eq. 19): for segments ε0, ε1 of
``L`` steps with step masks, ``P[ε1 > ε0] = softmax(Σ_t r̂(ε0_t) - b, Σ_t r̂(ε1_t) - b)[1]``
and ``L = -E[ω0 log P[ε0 > ε1] + ω1 log P[ε1 > ε0]]`` with ω = (1, 0) for
"left better", (0, 1) for "right better", (0.5, 0.5) for "equal". ``b`` is the
mean r̂ of an ordinary (valid, non-terminal) step, so the masked steps after an
episode's end count as average steps (see :meth:`RewardEnsemble.centred_member_returns`).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

FAR = 2.0  # surface distances (m) are clipped here; humans that are not visible get it
SCALE = 4.0  # positions and velocities are divided by this (metres -> O(1))
CLIP = 5.0  # ... and clipped to +-CLIP
PROGRESS_SCALE = 4.0  # metres of progress per step (<= v_pref dt = 0.25) -> O(1)
LABEL_TARGETS = {"left": (1.0, 0.0), "right": (0.0, 1.0), "equal": (0.5, 0.5)}


def feature_dim(num_agents: int) -> int:
    """Length of the feature vector for observations with ``num_agents`` (= humans + 1) agents."""
    return 6 + 2 + 2 + 2 + 1 + 5 * (num_agents - 1) + 2 + OUTCOME_FEATURES


OUTCOME_FEATURES = 2  # the last features: goal distance in robot radii, terminated


def _t(x) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(torch.float32)
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


def human_block(agents, visible, robot) -> tuple[torch.Tensor, torch.Tensor]:
    """Humans of the newest slot, nearest first: ``[px, py, vx, vy, d]`` (..., A-1, 5) and ``d`` (..., A-1).

    ``d`` is the surface distance clipped to [-0.5, FAR]; invisible humans are parked at ``d = FAR`` with
    zero position and velocity, so the block does not depend on where an unseen human is.
    """
    nxt = _t(agents)[..., -1, 1:, :]
    vis = _t(visible)[..., -1, 1:] > 0
    dist = torch.linalg.vector_norm(nxt[..., :2], dim=-1) - nxt[..., 4] - _t(robot)[..., 5:6]
    dist = torch.where(vis, dist, torch.full_like(dist, FAR)).clamp(-0.5, FAR)
    order = torch.argsort(dist, dim=-1)
    humans = torch.cat([(nxt[..., :4] / SCALE).clamp(-CLIP, CLIP), dist[..., None]], -1)
    humans = torch.where(vis[..., None], humans, torch.cat([torch.zeros_like(humans[..., :4]),
                                                            dist[..., None]], -1))
    return torch.gather(humans, -2, order[..., None].expand(*order.shape, 5)), dist


def reward_features(agents, visible, robot, action, next_agents, next_visible, next_robot,
                    terminated=None) -> torch.Tensor:
    """Features (..., F) of transitions with any leading dims; see the module docstring for the layout.

    ``agents`` (..., T, A, 5), ``visible`` (..., T, A), ``robot`` (..., 8), ``action`` (..., 2) and the
    ``next_`` counterparts, ``terminated`` (...) or (..., 1) whether the step ended the episode by a
    collision or an arrival (None = no); numpy arrays or tensors.
    """
    robot, action, next_robot = _t(robot), _t(action), _t(next_robot)
    humans, dist = human_block(next_agents, next_visible, next_robot)
    closest_before = human_block(agents, visible, robot)[1].min(dim=-1, keepdim=True).values
    robot_radius = next_robot[..., 5:6]
    g0 = torch.linalg.vector_norm(robot[..., :2], dim=-1, keepdim=True)
    g1 = torch.linalg.vector_norm(next_robot[..., :2], dim=-1, keepdim=True)
    to_goal = robot[..., :2] / g0.clamp(min=1e-6)
    parts = [
        (robot[..., 2:] / SCALE).clamp(-CLIP, CLIP), to_goal, action,
        (next_robot[..., 2:4] / SCALE).clamp(-CLIP, CLIP), ((g0 - g1) * PROGRESS_SCALE).clamp(-2.0, 2.0),
        humans.flatten(-2), dist.min(dim=-1, keepdim=True).values, closest_before,
        (g1 / robot_radius.clamp(min=1e-3)).clamp(max=3.0),
        torch.zeros_like(g0) if terminated is None else _t(terminated).reshape(g0.shape),
    ]
    return torch.cat(parts, -1)


def batch_features(batch) -> torch.Tensor:
    """Features (B, F) of a learner batch (TensorDict with obs keys, ``action`` and ``("next", ...)``)."""
    nxt = batch.get("next")
    return reward_features(batch.get("agents"), batch.get("visible"), batch.get("robot"), batch.get("action"),
                           nxt.get("agents"), nxt.get("visible"), nxt.get("robot"), nxt.get("terminated", None))


def arrays_features(arrays: Mapping[str, np.ndarray]) -> torch.Tensor:
    """Features of wire-format transition arrays (``agents``, ..., ``next_robot``), any leading dims."""
    return reward_features(arrays["agents"], arrays["visible"], arrays["robot"], arrays["action"],
                           arrays["next_agents"], arrays["next_visible"], arrays["next_robot"],
                           arrays.get("terminated"))


def ordinary_steps(features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Valid steps that did not end the episode (the last feature is ``terminated``), as 0/1 floats."""
    return mask.to(features.dtype) * (features[..., -1] < 0.5).to(features.dtype)


class RewardEnsemble(nn.Module):
    """``members`` independent MLPs ``F - 2 -> hidden... -> 1`` (LeakyReLU, tanh output) and outcome values.

    Features (..., F) end with the outcome switch (goal distance in robot radii, terminated); see the
    module docstring.
    """

    def __init__(self, in_dim: int, members: int = 3, hidden: Sequence[int] = (256, 256, 256),
                 output_scale: float = 1.0) -> None:
        super().__init__()
        self.in_dim, self.num_members, self.hidden = in_dim, members, tuple(hidden)
        # |r̂| per step <= output_scale; travels with the weights (a buffer), so the learner uses the same bound.
        self.register_buffer("output_scale", torch.tensor([float(output_scale)]))
        # Statistics of r̂ on ordinary (valid, non-terminal) labelled steps, set by fit_statistics()
        # after each training round and shipped with the weights: per-member mean, ensemble-mean std.
        self.register_buffer("baseline", torch.zeros(members))
        self.register_buffer("scale", torch.ones(1))
        # r̂ of a step that ends the episode, per member: [arrival, collision]. Learned scalars, not the
        # MLP, so the arrival bonus stays on the arrival step instead of leaking into the states before it.
        self.outcome = nn.Parameter(torch.zeros(members, 2))

        def mlp() -> nn.Sequential:
            layers: list[nn.Module] = []
            width = in_dim - OUTCOME_FEATURES
            for h in hidden:
                layers += [nn.Linear(width, h), nn.LeakyReLU()]
                width = h
            layers += [nn.Linear(width, 1), nn.Tanh()]
            return nn.Sequential(*layers)

        self.members = nn.ModuleList([mlp() for _ in range(members)])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Per-member rewards (M, ..., 1) for features (..., F)."""
        steps = torch.stack([m(features[..., :-OUTCOME_FEATURES]) for m in self.members]) * self.output_scale
        outcome = self.outcome.reshape(self.num_members, *([1] * (features.dim() - 1)), 2)
        return self._with_outcomes(features, steps, outcome)

    def member(self, m: int, features: torch.Tensor) -> torch.Tensor:
        """Rewards (..., 1) of member ``m`` alone."""
        steps = self.members[m](features[..., :-OUTCOME_FEATURES]) * self.output_scale
        return self._with_outcomes(features, steps, self.outcome[m])

    @staticmethod
    def _with_outcomes(features: torch.Tensor, steps: torch.Tensor, outcome: torch.Tensor) -> torch.Tensor:
        """``steps`` with terminal steps replaced by the arrival or the collision value (``outcome`` (..., 2)).

        Reads the last two features: ``terminated`` and the goal distance in robot radii (< 1 = arrived),
        the scripted teacher's rule (a terminal step that did not arrive collided; the environment
        checks collision first, so a collision inside the goal radius counts as an arrival here).
        """
        terminal = features[..., -1:] > 0.5
        arrived = features[..., -2:-1] < 1.0
        value = torch.where(arrived, outcome[..., 0:1], outcome[..., 1:2])
        return torch.where(terminal, value, steps)

    def reward(self, features: torch.Tensor) -> torch.Tensor:
        """Ensemble-mean reward (..., 1)."""
        return self(features).mean(0)

    def segment_returns(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Σ_t (r̂ - baseline) per member over segments: features (N, L, F), mask (N, L) -> (M, N)."""
        r = self(features).squeeze(-1) - self.baseline[:, None, None]  # (M, N, L)
        return (r * mask.to(r.dtype)).sum(-1)

    def centred_member_returns(self, m: int, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Training form of :meth:`segment_returns` for member ``m``: centred on this batch's ordinary steps.

        The mean is taken with its gradient, so the loss cannot move r̂ by a constant: a step after
        the end of an episode (padding) is worth exactly an average step, and an arrival or a
        collision has to be told apart by the reward of its own step, not by the length of the
        segment it ends (which SAC, bootstrapping nothing after a terminal step, would not see).
        """
        return self._centred(m, features, mask)[0]

    def _centred(self, m: int, features: torch.Tensor, mask: torch.Tensor):
        r = self.member(m, features).squeeze(-1)  # (N, L)
        ordinary = ordinary_steps(features, mask)
        centre = (r * ordinary).sum() / ordinary.sum().clamp(min=1.0)
        return ((r - centre) * mask.to(r.dtype)).sum(-1), r, ordinary, centre

    def centred_returns_with_outcome_prior(self, m: int, features: torch.Tensor, mask: torch.Tensor,
                                           margin: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`centred_member_returns` and the outcome-sign prior's penalty for member ``m``.

        The prior: an arrival is worth at least ``margin`` std of an ordinary step more than the average
        ordinary step, a collision at least that much less (both measured on this batch, held fixed). The
        penalty is the hinge of each violation in those std units; it moves only the outcome values. Labels
        that contain few terminal steps (an early round) leave the outcome values barely constrained, and a
        wrong sign then pays SAC for colliding (docs/reward_model.md, "Outcome prior").
        """
        returns, r, ordinary, centre = self._centred(m, features, mask)
        with torch.no_grad():
            picked = r[ordinary.bool()]
            spread = picked.std().clamp(min=1e-3) if picked.numel() > 1 else torch.ones((), dtype=r.dtype)
            centre_fixed = centre.detach()
        arrival, collision = self.outcome[m, 0], self.outcome[m, 1]
        penalty = (torch.relu(centre_fixed + margin * spread - arrival)
                   + torch.relu(collision - centre_fixed + margin * spread)) / spread
        return returns, penalty

    @torch.no_grad()
    def fit_statistics(self, features: torch.Tensor, mask: torch.Tensor) -> None:
        """Set ``baseline`` and ``scale`` from the ordinary steps of segments (N, L, F) / (N, L)."""
        ordinary = ordinary_steps(features, mask).bool()
        if not ordinary.any():
            return
        r = self(features[ordinary]).squeeze(-1)  # (M, K)
        self.baseline.copy_(r.mean(-1))
        centred = (r - self.baseline[:, None]).mean(0)
        self.scale.fill_(max(float(centred.std()) if centred.numel() > 1 else 1.0, 1e-4))

    @torch.no_grad()
    def project_outcomes(self, margin: float) -> None:
        """Move each member's outcome values just far enough to hold the outcome-sign prior on the statistics
        of :meth:`fit_statistics`: arrival >= baseline + margin x scale >= ... >= collision + 2 margin x scale."""
        bound = margin * self.scale
        self.outcome[:, 0].copy_(torch.maximum(self.outcome[:, 0], self.baseline + bound))
        self.outcome[:, 1].copy_(torch.minimum(self.outcome[:, 1], self.baseline - bound))

    def standardised(self, features: torch.Tensor) -> torch.Tensor:
        """(r̂ - mean baseline) / scale (..., 1): an average ordinary step is 0, their spread 1."""
        return (self.reward(features) - self.baseline.mean()) / self.scale

    def numpy_parameters(self) -> dict[str, np.ndarray]:
        return {k: v.detach().cpu().numpy().astype(np.float32) for k, v in self.state_dict().items()}

    def load_numpy_parameters(self, params: Mapping[str, np.ndarray]) -> None:
        own = self.state_dict()
        if set(params) != set(own) or any(tuple(params[k].shape) != tuple(own[k].shape) for k in own):
            raise ValueError("reward weights: parameter names or shapes differ from this ensemble's")
        self.load_state_dict({k: torch.as_tensor(np.array(v, dtype=np.float32)) for k, v in params.items()})


def preference_logits(returns0: torch.Tensor, returns1: torch.Tensor) -> torch.Tensor:
    """(..., 2) logits of [ε0 better, ε1 better] from segment returns (eq. 17 is their softmax)."""
    return torch.stack([returns0, returns1], -1)


def bradley_terry_loss(returns0: torch.Tensor, returns1: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Eq. 19: mean of ``-(ω0 log P[ε0 > ε1] + ω1 log P[ε1 > ε0])``; ``targets`` (..., 2) = ω."""
    log_p = torch.log_softmax(preference_logits(returns0, returns1), -1)
    return -(targets * log_p).sum(-1).mean()


def prob_right_better(returns0: torch.Tensor, returns1: torch.Tensor) -> torch.Tensor:
    """P[ε1 > ε0] (eq. 17)."""
    return torch.sigmoid(returns1 - returns0)


def label_targets(labels: Sequence[str]) -> torch.Tensor:
    """ω (N, 2) for labels ``left`` / ``right`` / ``equal``."""
    return torch.tensor([LABEL_TARGETS[x] for x in labels], dtype=torch.float32)


class LearnedReward:
    """A :class:`learner.rewards.RewardFunction` backed by a :class:`RewardEnsemble` and received weights.

    ``version`` is the version of the weights message last loaded (0 before any).
    Thread-safe: :meth:`load` may run on a subscriber thread while the learner calls it.
    """

    def __init__(self, num_agents: int, members: int = 3, hidden: Sequence[int] = (256, 256, 256),
                 step_cost: float | None = None, exploration=None, step_clip: float | None = None,
                 outcome_bound: float | None = None, sac_scale: float = 1.0, outcome_scaling: str = "clamp",
                 outcome_ratio_cap: float = 4.0) -> None:
        self.model = RewardEnsemble(feature_dim(num_agents), members, hidden).eval()
        # PEBBLE pre-training (networks.exploration): until the first weights, SAC gets this reward (a
        # StateEntropyReward) instead of zero.
        self.exploration = exploration
        self.version = 0
        self._lock = threading.Lock()
        # Episodes here end on arrival or collision, B-Pref's do not: SAC gets r̂ standardised with
        # the statistics the reward model shipped (an ordinary step 0 +- 1, the value the model was
        # trained to give a step after the end), minus step_cost; docs/reward_model.md, "What SAC gets".
        self.step_cost = step_cost
        # Outcome dominance (docs/reward_model.md): r̂ is defined by eq. 19 only up to a constant per step, and
        # that constant decides whether ending an episode pays. SAC gets ordinary steps clipped to
        # +-step_clip and outcomes beyond +-outcome_bound (> any discounted sum of clipped steps): a collision
        # is worse than any continuation, an arrival better. Then all of it times sac_scale (the scale the
        # presets' SAC settings were tuned on; standardised r̂ is in std units).
        if (step_clip is None) != (outcome_bound is None):
            raise ValueError("step_clip and outcome_bound go together")
        if outcome_scaling not in ("clamp", "ratio"):
            raise ValueError(f"outcome_scaling must be clamp or ratio, got {outcome_scaling!r}")
        self.step_clip, self.outcome_bound, self.sac_scale = step_clip, outcome_bound, sac_scale
        # clamp: each outcome at least the bound (the learned values, far inside it, both become +-bound);
        # ratio: both scaled by one factor until the smaller reaches the bound, keeping how much worse the
        # model found a collision than an arrival good (the larger capped at outcome_ratio_cap x the bound).
        self.outcome_scaling, self.outcome_ratio_cap = outcome_scaling, outcome_ratio_cap
        self._outcomes: tuple[float, float] | None = None  # (arrival, collision) SAC gets, per version

    @property
    def fingerprint(self) -> str:
        from protocol.messages import fingerprint

        return fingerprint({k: tuple(v.shape) for k, v in self.model.state_dict().items()})

    def load(self, message) -> bool:
        """Install a ``weights`` message (model ``reward``); returns False for an older version.

        Raises ValueError for weights of another architecture (fingerprint or shapes differ).
        """
        if message.meta["model"] != "reward":
            raise ValueError(f"expected reward weights, got model {message.meta['model']!r}")
        if message.meta["fingerprint"] != self.fingerprint:
            raise ValueError("reward weights: fingerprint differs from this reward network's")
        version = int(message.meta["version"])
        with self._lock:
            if version <= self.version:
                return False
            self.model.load_numpy_parameters(message.arrays)
            self.version = version
            self._outcomes = self._dominant_outcomes()
        return True

    def outcome_values(self) -> tuple[float, float] | None:
        """(arrival, collision) as SAC gets them from the current weights (before ``sac_scale``); None
        without outcome dominance or weights."""
        with self._lock:
            return self._outcomes

    @torch.no_grad()
    def _dominant_outcomes(self) -> tuple[float, float] | None:
        if self.outcome_bound is None:
            return None
        bound = self.outcome_bound
        model = self.model
        standardised = (model.outcome.mean(0) - model.baseline.mean()) / model.scale - (self.step_cost or 0.0)
        arrival, collision = standardised.tolist()
        if self.outcome_scaling == "clamp" or arrival <= 0.0 or collision >= 0.0:
            # (ratio with a sign error, which the outcome prior rules out after training: no ratio to keep)
            return max(arrival, bound), min(collision, -bound)
        factor = max(1.0, bound / min(arrival, -collision))
        cap = self.outcome_ratio_cap * bound
        return min(arrival * factor, max(cap, arrival)), max(collision * factor, min(-cap, collision))

    def __call__(self, batch) -> torch.Tensor:
        """r̂ (B, 1) of a learner batch; before the first weights (version 0) the exploration reward or zeros."""
        with self._lock, torch.no_grad():
            if self.version == 0:
                if self.exploration is not None:
                    return self.exploration(batch)
                return torch.zeros(*batch.batch_size, 1)
            features = batch_features(batch)
            if self.step_cost is None:
                return self.model.reward(features)
            r = self.model.standardised(features) - self.step_cost
            if self.outcome_bound is not None:
                terminal = features[..., -1:] > 0.5
                arrived = terminal & (features[..., -2:-1] < 1.0)
                arrival, collision = self._outcomes
                r = torch.where(terminal, torch.where(arrived, arrival, collision),
                                r.clamp(-self.step_clip, self.step_clip))
            return r * self.sac_scale

    def __repr__(self) -> str:
        return f"LearnedReward(version={self.version})"
