"""PEBBLE's unsupervised phase, in one place: what SAC is paid while it lasts, when it ends, and the critic reset.

PEBBLE (Lee et al. 2021) lets the agent explore before the first preference
query, so the segments the reward model first queries are more varied than those
of an agent that never moved on purpose. The phase, as a run goes through it:

1. **Start.** With ``unsupervised_steps`` > 0 and a learned reward, a fresh learner
   (reward version 0) relabels its batches with :class:`StateEntropyReward` from its
   first update on, i.e. after the run's ``warmup_steps`` (the warm-up policy's
   steps): :meth:`Pretraining.intrinsic_reward`, which the learner's
   :class:`networks.reward.LearnedReward` pays until the first weights.
2. **What SAC is paid.** A particle estimate of the entropy of the state
   distribution: each state gets ``log(c + ||s - s_k||)``, with ``s_k`` its k-th
   nearest neighbour among a sample of states, so SAC is paid for visiting states
   unlike the others. Here the sample is the learner's batch (PEBBLE samples its
   replay buffer the same way) and the state is the observation reached, ``s'``,
   in the normalised O(1) coordinates the reward model sees (:func:`state_features`).
   The reward is divided by a running standard deviation, as in PEBBLE, so its
   scale is fixed whatever the crowd density, and centred on its running mean,
   because our episodes end on arrival: a reward positive everywhere would pay for
   not arriving.
3. **End.** At ``first_round_due`` env steps (:attr:`Pretraining.first_round_due`)
   the reward model's first feedback round is due; the learner then waits for the
   first learned reward (:func:`learner_waits_for_reward`), which also pauses the
   actors, so a slow teacher cannot stretch the phase.
4. **Critic reset.** When the first learned reward replaces the intrinsic one, the
   Q heads are re-initialised (:func:`critic_reset_due`; the agents'
   ``reset_critic``): their values are for another reward.

A learner resumed from a checkpoint already trained on a learned reward skips the
phase: it neither explores nor resets its critic again.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from networks.reward import CLIP, SCALE, _t, human_block


# ----------------------------------------------------------------- 1. when: the schedule
@dataclass(frozen=True)
class Pretraining:
    """One run's PEBBLE schedule (from :class:`reward_model.config.RewardModelConfig`'s fields of those names)."""

    unsupervised_steps: int = 0  # 0: no pre-training (a fresh learner gets a zero reward until the first weights)
    first_round_steps: int = 0  # the first feedback round is never before this, pre-training or not
    entropy_k: int = 5
    reset_critic: bool = True

    @property
    def first_round_due(self) -> int:
        """Env steps before the first feedback round: PEBBLE's exploration phase, at least ``first_round_steps``."""
        return max(self.first_round_steps, self.unsupervised_steps)

    def intrinsic_reward(self, resumed_version: int = 0) -> StateEntropyReward | None:
        """What a learner is paid before the first learned reward: the state entropy, unless there is no
        pre-training or the learner resumes a checkpoint already trained on reward version ``resumed_version``."""
        explore = self.unsupervised_steps > 0 and resumed_version == 0
        return StateEntropyReward(self.entropy_k) if explore else None

    @property
    def resets_critic(self) -> bool:
        """Whether the phase ends with a critic reset (without pre-training there is nothing to forget)."""
        return self.unsupervised_steps > 0 and self.reset_critic

    def resets_critic_on(self, previous_version: int, version: int) -> bool:
        """Whether the learner re-initialises its Q heads when the reward goes from one version to the next."""
        return critic_reset_due(self.resets_critic, previous_version, version)


# ------------------------------------------------------ 2. what SAC is paid: the state entropy
def state_features(agents, visible, robot) -> torch.Tensor:
    """State vector (..., 4 + 5 (A - 1)) of an observation: goal vector, robot velocity, humans nearest first."""
    robot = _t(robot)
    humans, _ = human_block(agents, visible, robot)
    return torch.cat([(robot[..., :4] / SCALE).clamp(-CLIP, CLIP), humans.flatten(-2)], -1)


def knn_log_distance(states: torch.Tensor, k: int, c: float = 1.0) -> torch.Tensor:
    """``log(c + distance to the k-th nearest other state)`` (B,) within a sample ``states`` (B, D)."""
    if states.ndim != 2 or states.shape[0] <= k:
        raise ValueError(f"knn_log_distance: need a (B, D) sample with B > k = {k}, got {tuple(states.shape)}")
    dist = torch.cdist(states, states)
    # The 0th smallest is the state itself (distance 0); duplicates of it count as neighbours.
    kth = dist.kthvalue(k + 1, dim=1).values
    return torch.log(c + kth)


class StateEntropyReward:
    """A :class:`learner.rewards.RewardFunction`: the normalised k-NN state-entropy reward of a batch."""

    version: int = 0

    def __init__(self, k: int = 5, momentum: float = 0.01) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k, self.momentum = k, momentum
        self.mean: float | None = None
        self.std: float | None = None

    def __call__(self, batch) -> torch.Tensor:
        nxt = batch.get("next")
        states = state_features(nxt.get("agents"), nxt.get("visible"), nxt.get("robot"))
        states = states.reshape(-1, states.shape[-1])
        if len(states) < 3:  # no meaningful neighbour statistics
            return torch.zeros(*batch.batch_size, 1)
        reward = knn_log_distance(states, min(self.k, len(states) - 1))
        mean, std = float(reward.mean()), float(reward.std())
        if std > 0:  # a degenerate batch (all states alike) must not set the scale
            self.std = std if self.std is None else self.std + self.momentum * (std - self.std)
        self.mean = mean if self.mean is None else self.mean + self.momentum * (mean - self.mean)
        # Centred: PEBBLE's episodes have a fixed length, ours end on arrival or collision, and a
        # reward >= 0 everywhere would pay the robot for staying out of the goal.
        return ((reward - self.mean) / (self.std or 1.0)).reshape(*batch.batch_size, 1)

    def __repr__(self) -> str:
        return f"StateEntropyReward(k={self.k})"


# ------------------------------------------------------- 3. the end: waiting for r̂, the critic reset
def learner_waits_for_reward(reward_version: int, resumed_version: int, env_steps: int, first_round_due: int) -> bool:
    """Whether a learner on a learned reward waits (no updates) for the first learned reward.

    A resumed learner (``resumed_version`` > 0) waits for the (restarting) reward model rather than learn a zero
    reward; a fresh one explores only until the first feedback round is due, then waits for r̂, which also pauses
    the actors (the replay's ratio): a slow teacher must not stretch the exploration phase or let the run end
    before the method's reward was ever used."""
    return reward_version == 0 and bool(resumed_version or env_steps >= first_round_due)


def critic_reset_due(resets_critic: bool, previous_version: int, version: int) -> bool:
    """Whether going from reward ``previous_version`` to ``version`` ends the phase with a critic reset: the first
    learned reward (0 -> > 0) replaces the intrinsic one, whose Q values are for another reward."""
    return resets_critic and previous_version == 0 and version > 0
