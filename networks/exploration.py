"""PEBBLE-style unsupervised pre-training: a state-entropy intrinsic reward for the steps before any feedback.

PEBBLE (Lee et al. 2021) lets the agent explore before the first preference
query by maximising a particle estimate of the entropy of its state
distribution: each state gets ``log(c + ||s - s_k||)``, with ``s_k`` its k-th
nearest neighbour among a sample of states, so SAC is paid for visiting
states unlike the others. The segments the reward model then queries are more
varied than those of an agent that never moved on purpose.

Here the sample is the learner's batch (PEBBLE samples its replay buffer the
same way) and the state is the observation reached, ``s'``, in the normalised
O(1) coordinates the reward model sees (:func:`state_features`). The reward is
divided by a running standard deviation, as in PEBBLE, so its scale is fixed
whatever the crowd density, and centred on its running mean, because our
episodes end on arrival: a reward positive everywhere would pay for not arriving.
"""

from __future__ import annotations

import torch

from networks.reward import CLIP, SCALE, _t, human_block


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
