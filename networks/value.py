"""CrowdNav's value networks, the CADRL and SARL baselines of Table I, and the action choice they drive.

Both estimate V(s) of the joint state in CrowdNav's robot-centric frame rotated so that x points at the goal:
per robot ``dg, v_pref, theta, radius, vx, vy`` (theta = 0 for a holonomic robot) and per human
``px, py, vx, vy, radius, da, radius_sum`` (da = robot-human distance). CADRL (Chen et al. 2017) values each
robot-human pair with one MLP and takes the smallest over the humans; SARL (Chen et al. 2019) pools the pairs
with attention (a global state = the mean pair embedding) before a value MLP. Layer sizes are CrowdNav's
``policy.config``.

A policy acts by one-step lookahead (CrowdNav's ``predict``): among 81 holonomic velocities (stop, then 16
directions x 5 exponentially spaced speeds up to v_pref) the one maximising r(s, a) + gamma V(s'), where s'
moves the humans at their observed velocity for one step (CrowdNav's ``query_env = false``; with true it asks
the simulator, which a robot cannot) and r is the environment's handcrafted reward of that step
(:func:`lookahead_values`). docs/baselines.md lists where we differ from CrowdNav's training.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

from networks.config import VALUE_NETWORK_KINDS

SELF_FEATURES = 6
HUMAN_FEATURES = 7
# Stands in for the humans when none is observed (FOV < 360): static, this far behind the robot.
PHANTOM_DISTANCE_M = 10.0

VALUE_KINDS = VALUE_NETWORK_KINDS


def holonomic_actions(v_pref: float, speeds: int = 5, rotations: int = 16) -> torch.Tensor:
    """CrowdNav's holonomic action set (1 + rotations x speeds, 2): stop first, then per direction each speed."""
    values = [(math.exp((i + 1) / speeds) - 1) / (math.e - 1) * v_pref for i in range(speeds)]
    actions = [(0.0, 0.0)]
    for k in range(rotations):
        angle = 2 * math.pi * k / rotations
        actions += [(v * math.cos(angle), v * math.sin(angle)) for v in values]
    return torch.tensor(actions, dtype=torch.float32)


def joint_state(robot: torch.Tensor, humans: torch.Tensor, mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """CrowdNav's rotated joint state from an observation's newest step.

    ``robot`` (..., 8) is the observation's robot vector (goal relative to the robot, velocity, v_pref,
    radius, heading), ``humans`` (..., N, 5) the humans' [px, py, vx, vy, radius] relative to the robot,
    ``mask`` (..., N) which of them are observed. Returns self (..., 6), pairs (..., N, 7) and the mask; where
    no human is observed a phantom one (static, PHANTOM_DISTANCE_M behind) takes slot 0.
    """
    gx, gy, vx, vy, v_pref, radius = robot[..., :6].unbind(-1)
    angle = torch.atan2(gy, gx)
    cos, sin = torch.cos(angle), torch.sin(angle)
    none_seen = ~mask.any(-1)
    if bool(none_seen.any()):
        phantom = torch.zeros_like(humans[..., 0, :])
        phantom[..., 0], phantom[..., 1] = -PHANTOM_DISTANCE_M * cos, -PHANTOM_DISTANCE_M * sin
        phantom[..., 4] = radius
        humans = humans.clone()
        humans[..., 0, :] = torch.where(none_seen[..., None], phantom, humans[..., 0, :])
        mask = mask.clone()
        mask[..., 0] = mask[..., 0] | none_seen

    def rotate(x: torch.Tensor, y: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return c * x + s * y, -s * x + c * y

    rvx, rvy = rotate(vx, vy, cos, sin)
    self_state = torch.stack([torch.hypot(gx, gy), v_pref, torch.zeros_like(gx), radius, rvx, rvy], -1)
    c, s = cos[..., None], sin[..., None]
    px, py = rotate(humans[..., 0], humans[..., 1], c, s)
    hvx, hvy = rotate(humans[..., 2], humans[..., 3], c, s)
    h_radius = humans[..., 4]
    da = torch.hypot(humans[..., 0], humans[..., 1])
    pairs = torch.stack([px, py, hvx, hvy, h_radius, da, h_radius + radius[..., None]], -1)
    return self_state, pairs, mask


def _mlp(sizes: Sequence[int], last_relu: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class ValueNetwork(nn.Module):
    """V(s) (..., 1) of an observation: :meth:`forward` takes the observation's arrays, :meth:`joint` the state."""

    def forward(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        humans, mask = agents[..., -1, 1:, :], visible[..., -1, 1:] != 0  # the newest step; agent 0 is the robot
        return self.joint(*joint_state(robot, humans, mask))

    def joint(self, self_state: torch.Tensor, pairs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class CadrlValue(ValueNetwork):
    """CADRL: one MLP (150, 100, 100, 1) per robot-human pair; the state's value is the smallest."""

    def __init__(self, hidden: Sequence[int] = (150, 100, 100)) -> None:
        super().__init__()
        self.mlp = _mlp([SELF_FEATURES + HUMAN_FEATURES, *hidden, 1])

    def joint(self, self_state, pairs, mask):
        pair_input = torch.cat([self_state[..., None, :].expand(*pairs.shape[:-1], SELF_FEATURES), pairs], -1)
        values = self.mlp(pair_input).squeeze(-1).masked_fill(~mask, float("inf"))
        return values.min(-1, keepdim=True).values


class SarlValue(ValueNetwork):
    """SARL: pair embeddings (mlp1 150-100, mlp2 100-50), attention (100-100-1) with the mean embedding as
    global state, the weighted sum beside the robot's own state into the value MLP (150-100-100-1)."""

    def __init__(self, mlp1: Sequence[int] = (150, 100), mlp2: Sequence[int] = (100, 50),
                 attention: Sequence[int] = (100, 100), mlp3: Sequence[int] = (150, 100, 100)) -> None:
        super().__init__()
        self.mlp1 = _mlp([SELF_FEATURES + HUMAN_FEATURES, *mlp1], last_relu=True)
        self.mlp2 = _mlp([mlp1[-1], *mlp2])
        self.attention = _mlp([2 * mlp1[-1], *attention, 1])
        self.mlp3 = _mlp([SELF_FEATURES + mlp2[-1], *mlp3, 1])

    def joint(self, self_state, pairs, mask):
        pair_input = torch.cat([self_state[..., None, :].expand(*pairs.shape[:-1], SELF_FEATURES), pairs], -1)
        embedded = self.mlp1(pair_input)  # (..., N, 100)
        weight = mask.to(embedded.dtype)[..., None]
        global_state = (embedded * weight).sum(-2, keepdim=True) / weight.sum(-2, keepdim=True).clamp(min=1.0)
        scores = self.attention(torch.cat([embedded, global_state.expand_as(embedded)], -1)).squeeze(-1)
        attention = torch.softmax(scores.masked_fill(~mask, float("-inf")), -1)
        pooled = (attention[..., None] * self.mlp2(embedded)).sum(-2)
        return self.mlp3(torch.cat([self_state, pooled], -1))


def build_value_network(kind: str) -> ValueNetwork:
    if kind == "cadrl":
        return CadrlValue()
    if kind == "sarl":
        return SarlValue()
    raise ValueError(f"value network: kind must be one of {list(VALUE_KINDS)}, got {kind!r}")


def _closest_distance_to_origin(p0: torch.Tensor, p1: torch.Tensor) -> torch.Tensor:
    """Smallest |p| on the segments p0 -> p1 (..., 2): the robot-human approach over a step, as the env tests it."""
    d = p1 - p0
    t = (-(p0 * d).sum(-1) / (d * d).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    return torch.linalg.vector_norm(p0 + t[..., None] * d, dim=-1)


@torch.no_grad()
def lookahead_values(net: ValueNetwork, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor,
                     actions: torch.Tensor, reward, time_step: float, gamma: float) -> torch.Tensor:
    """r(s, a) + gamma V(s') (B, K) for each of ``actions`` (K, 2) (velocities in the observation frame).

    ``reward`` is the environment's :class:`crowd_env.config.RewardConfig`: success, collision, discomfort
    and progress terms of the propagated step, as ``CrowdSimBatch`` computes them (the timeout term is not
    foreseen); s' after a collision or an arrival is worth 0.
    """
    humans, mask = agents[:, -1, 1:, :], visible[:, -1, 1:] != 0  # (B, N, 5), (B, N)
    b, k = robot.shape[0], actions.shape[0]
    step = actions[None, :, :] * time_step  # (1, K, 2): the robot's displacement
    h0 = humans[:, None, :, :2]  # (B, 1, N, 2)
    h1 = h0 + humans[:, None, :, 2:4] * time_step
    rel1 = h1 - step[:, :, None, :]  # (B, K, N, 2) relative to the robot after the step
    radius = robot[:, 5]
    dist = _closest_distance_to_origin(h0.expand_as(rel1), rel1)
    separation = (dist - humans[:, None, :, 4] - radius[:, None, None]).masked_fill(~mask[:, None, :], float("inf"))
    separation = separation.min(-1).values  # (B, K)
    goal1 = robot[:, None, :2] - step  # (B, K, 2)
    goal_dist0 = torch.linalg.vector_norm(robot[:, :2], dim=-1)[:, None]
    goal_dist1 = torch.linalg.vector_norm(goal1, dim=-1)
    collision = separation < 0
    success = ~collision & (goal_dist1 < radius[:, None])
    uncomfortable = ~collision & (separation < reward.discomfort_dist)
    r = (success * reward.success + collision * reward.collision
         + uncomfortable * reward.discomfort_factor * (separation.clamp(max=reward.discomfort_dist)
                                                       - reward.discomfort_dist) * time_step
         + (~collision) * reward.progress * (goal_dist0 - goal_dist1))
    next_robot = torch.cat([goal1, actions[None].expand(b, k, 2), robot[:, None, 4:].expand(b, k, 4)], -1)
    next_humans = torch.cat([rel1, humans[:, None, :, 2:].expand(b, k, *humans.shape[1:2], 3)], -1)
    values = net.joint(*joint_state(next_robot, next_humans, mask[:, None, :].expand(b, k, -1))).squeeze(-1)
    return r + gamma * values * ~(collision | success)


class LookaheadPolicy:
    """Acts with a value network: the best lookahead action, or (exploring) a random one with probability eps."""

    def __init__(self, net: ValueNetwork, env_config, gamma: float, seed: int = 0) -> None:
        self.net, self.env_config, self.gamma = net, env_config, gamma
        self.actions = holonomic_actions(env_config.robot_v_pref)
        self.rng = torch.Generator().manual_seed(seed)

    def act(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor, epsilon: float = 0.0
            ) -> torch.Tensor:
        actions = self.actions.to(agents.device)  # a learner on a GPU evaluates there
        values = lookahead_values(self.net, agents, visible, robot, actions, self.env_config.reward,
                                  self.env_config.time_step, self.gamma)
        choice = values.argmax(-1)
        if epsilon > 0:
            explore = torch.rand(choice.shape, generator=self.rng) < epsilon
            random = torch.randint(len(actions), choice.shape, generator=self.rng)
            choice = torch.where(explore.to(choice.device), random.to(choice.device), choice)
        return actions[choice]
