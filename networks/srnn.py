"""DSRNN's structural-RNN encoder (Liu et al., ICRA 2021): the SRNN and NaviSRNN baselines of Table I.

The robot is the one node of a spatio-temporal graph (DSRNN's "incomplete graph"):

* a **temporal edge** (the robot's own velocity) and one **spatial edge** per human (the human's
  position relative to the robot) each run through an edge GRU; the spatial edges share one GRU;
* an **edge attention** scores every spatial edge's hidden state against the temporal edge's
  (dot product of two linear embeddings, scaled by N / sqrt(attention size) as DSRNN does, N the
  humans seen in the window) and takes the softmax-weighted sum over the humans;
* the **node GRU** reads the embedded robot state beside the embedded [temporal, attended] edge
  states; its last output, through a linear layer, is the feature vector.

Sizes default to DSRNN's (node GRU 128, edge GRUs 256, embeddings 64, attention 64, output 256).

One deviation, because the learner is off-policy: DSRNN carries the GRU states through an episode
and trains on 30-step PPO rollouts; here the GRUs start from zero on every observation and run over
its T-step window (``env.history_length``), so a sampled transition needs no stored hidden state. With
T = 1 each GRU is one step from zero: the graph's attention and gating remain, its memory does not.

Invisible humans: their inputs are zeroed, a visibility flag is a third edge feature, and a human not
visible at any step of the window is left out of the attention (no visible human: the attended
state is zero).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from networks.base import ObservationEncoder
from networks.config import SrnnConfig

EDGE_FEATURES = 3  # relative px, py (or the robot's vx, vy) and a visibility flag
NODE_FEATURES = 6  # goal relative to the robot at that step (2), v_pref, radius, cos / sin heading


class SrnnEncoder(ObservationEncoder):
    """Robot node, temporal and spatial edge GRUs, edge attention (see the module docstring)."""

    def __init__(self, cfg: SrnnConfig, history_length: int) -> None:
        super().__init__()
        self.history_length = history_length
        emb, edge, node = cfg.embedding, cfg.edge_rnn, cfg.node_rnn
        self.temporal_embed = nn.Sequential(nn.Linear(EDGE_FEATURES, emb), nn.ReLU())
        self.spatial_embed = nn.Sequential(nn.Linear(EDGE_FEATURES, emb), nn.ReLU())
        self.temporal_rnn = nn.GRU(emb, edge, batch_first=True)
        self.spatial_rnn = nn.GRU(emb, edge, batch_first=True)
        self.attn_temporal = nn.Linear(edge, cfg.attention)
        self.attn_spatial = nn.Linear(edge, cfg.attention)
        self.attention_size = cfg.attention
        self.node_embed = nn.Sequential(nn.Linear(NODE_FEATURES, emb), nn.ReLU())
        self.edges_embed = nn.Sequential(nn.Linear(2 * edge, emb), nn.ReLU())
        self.node_rnn = nn.GRU(2 * emb, node, batch_first=True)
        self.output = nn.Linear(node, cfg.output)
        self.feature_dim = cfg.output
        for rnn in (self.temporal_rnn, self.spatial_rnn, self.node_rnn):  # DSRNN's GRU initialisation
            for name, param in rnn.named_parameters():
                if "weight" in name:
                    nn.init.orthogonal_(param)
                else:
                    nn.init.zeros_(param)
        self.last_attention: torch.Tensor | None = None  # (B, N) weights of the newest forward, for plots

    def forward(self, agents: torch.Tensor, visible: torch.Tensor, robot: torch.Tensor) -> torch.Tensor:
        B, T, n_agents, _ = agents.shape
        N = n_agents - 1
        mask = visible.bool()  # (B, T, N+1); the robot's steps before the episode began are 0 too
        agents = torch.where(mask.unsqueeze(-1), agents, torch.zeros((), dtype=agents.dtype))  # unseen: no input
        seen = mask.to(agents.dtype)
        robot_pos = agents[:, :, 0, :2]  # (B, T, 2): where the robot was, in the current frame

        # temporal edge: the robot's velocity at each step
        temporal_in = torch.cat([agents[:, :, 0, 2:4], seen[:, :, :1]], dim=-1)
        h_temporal, _ = self.temporal_rnn(self.temporal_embed(temporal_in))  # (B, T, E)

        # spatial edges: each human relative to the robot at the same step; zero (flag 0) when unseen
        human_seen = seen[:, :, 1:].unsqueeze(-1)  # (B, T, N, 1)
        relative = (agents[:, :, 1:, :2] - robot_pos.unsqueeze(2)) * human_seen
        spatial_in = torch.cat([relative, human_seen], dim=-1).transpose(1, 2).reshape(B * N, T, EDGE_FEATURES)
        h_spatial, _ = self.spatial_rnn(self.spatial_embed(spatial_in))
        h_spatial = h_spatial.reshape(B, N, T, -1).transpose(1, 2)  # (B, T, N, E)

        # edge attention at every step, over the humans seen somewhere in the window
        in_window = mask[:, :, 1:].any(dim=1)  # (B, N)
        n_seen = in_window.sum(dim=1, keepdim=True).to(agents.dtype)  # DSRNN's N: the humans that are there
        scores = (self.attn_temporal(h_temporal).unsqueeze(2) * self.attn_spatial(h_spatial)).sum(-1)
        scores = scores * (n_seen / math.sqrt(self.attention_size)).unsqueeze(1)  # DSRNN's scaling
        in_window = in_window.unsqueeze(1).expand(B, T, N)
        weights = torch.softmax(scores.masked_fill(~in_window, float("-inf")), dim=-1)
        weights = torch.nan_to_num(weights, nan=0.0)  # nobody seen: every weight 0
        attended = (weights.unsqueeze(-1) * h_spatial).sum(dim=2)  # (B, T, E)
        self.last_attention = weights[:, -1].detach()

        # robot node: its state at each step (the goal moves in the frame as the robot did)
        goal_then = robot[:, None, :2] - robot_pos
        node_in = torch.cat([goal_then, robot[:, None, 4:8].expand(B, T, 4)], dim=-1)
        node_x = torch.cat([self.node_embed(node_in), self.edges_embed(torch.cat([h_temporal, attended], -1))], -1)
        h_node, _ = self.node_rnn(node_x)
        return self.output(h_node[:, -1])
