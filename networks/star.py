"""STAR encoder: the spatio-temporal graph transformer of NaviSTAR (paper §III-C).

Shapes (B batch, T history steps, M = N+1 agents with agent 0 the robot,
d = ``d_model``, H heads, L = T*M tokens per modality):

1. Spatial transformer, per time step over the M agents (sequences: B*T):
   embedding Linear(5, d) + agent-type embedding (robot / human); then per
   layer a masked multi-head self-attention branch (h^SR, h^SA, eqs. 5-6), a
   Chebyshev graph convolution h^G on the Gaussian-kernel graph of the visible
   agents (eq. 2), and the sigmoid gate h^ST = d*h^SA + (1-d)*h^G (eqs. 7-8).
   Output H^S: (B, T, M, d).
2. Temporal transformer, per agent over the T steps (sequences: B*M):
   embedding Linear(5, d) + agent-type embedding + sinusoidal step encoding;
   per layer masked multi-head self-attention over time and a feed-forward
   block (eqs. 9-10). Output H^T: (B, M, T, d).
3. Multi-modal transformer: both sets become token sequences of length L
   (token index t*M + i), each gets a sinusoidal step encoding, the agent-type
   embedding and a modality embedding: X_S, X_T (B, L, d). X_F = [X_S; X_T]
   (B, 2L, d). Each modality's cross-modal stack attends with its queries to
   keys/values of X_F (eqs. 11-14) -> Y_S, Y_T; a self-attention stack over
   [Y_S; Y_T] gives Z_F (B, 2L, d) (eq. 15).
4. Pooling: the two robot tokens of the newest step (spatial and temporal),
   the masked mean of Z_F over valid tokens, and the raw robot state (8) are
   concatenated and mapped by Linear + ReLU to ``feature_dim`` = d.

Masking: a token (t, i) is valid iff ``visible[b, t, i]``. Invalid tokens are
zeroed after every block, are never keys of any attention, carry no edges in
the graph, and are left out of the pooling, so masked humans cannot change the
output. Attention rows of invalid queries, and rows without any valid key, are
all zero (never NaN).

Residual blocks are pre-norm (LayerNorm on each branch input; the residual
stream itself follows eqs. 5-6 / 9-10), which keeps deep stacks stable and is
per-token, hence mask-safe.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.functional import scaled_dot_product_attention

from networks.base import ObservationEncoder
from networks.config import StarConfig


# --------------------------------------------------------------------------- helpers
def sinusoidal_encoding(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Transformer sine/cosine encoding of (float) ``positions`` -> (..., dim)."""
    half = (dim + 1) // 2
    freq = torch.exp(
        -math.log(10000.0) * torch.arange(half, device=positions.device, dtype=torch.float32) / half
    )
    angles = positions.to(torch.float32)[..., None] * freq
    enc = torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)[..., :dim]
    return enc


def step_encoding(T: int, dim: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(T, dim) encoding of each slot by its age (slot T-1, the newest, has age 0)."""
    ages = torch.arange(T - 1, -1, -1, device=device)
    return sinusoidal_encoding(ages, dim).to(dtype)


def gaussian_adjacency(positions: torch.Tensor, mask: torch.Tensor, sigma: float) -> torch.Tensor:
    """Kernel adjacency A_ij = exp(-|p_i - p_j|² / (2σ²)) between valid nodes, else 0.

    ``positions`` (..., M, 2), ``mask`` (..., M) bool -> (..., M, M). The
    diagonal is exp(0) = 1 for valid nodes (self-loops), so every valid node
    has degree >= 1.
    """
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    adj = torch.exp(-(diff * diff).sum(-1) / (2.0 * sigma * sigma))
    pair = mask[..., :, None] & mask[..., None, :]
    return adj * pair.to(adj.dtype)


def scaled_laplacian(
    positions: torch.Tensor, mask: torch.Tensor, sigma: float, lambda_max: str = "fixed"
) -> torch.Tensor:
    """Scaled Laplacian L^ = 2 L / λ_max - I over the valid nodes (paper eq. 2).

    L = I - D^{-1/2} A D^{-1/2} is the symmetric normalised Laplacian of the
    Gaussian-kernel adjacency (with self-loops) of the valid nodes. Rows and
    columns of invalid nodes are zero in L^ (so they are isolated and take no
    part in the recurrence). ``lambda_max`` is ``"fixed"`` (λ_max = 2, the
    upper bound of the normalised spectrum; L^ = L - I) or ``"exact"`` (the
    largest eigenvalue of L per graph, floored at 1e-6; with a single valid
    node L = 0 and L^ = -I either way).
    """
    adj = gaussian_adjacency(positions, mask, sigma)
    maskf = mask.to(adj.dtype)
    deg = adj.sum(-1)
    inv_sqrt = torch.where(deg > 0, deg.clamp_min(1e-12).rsqrt(), torch.zeros_like(deg))
    eye = torch.diag_embed(maskf)  # identity restricted to valid nodes
    lap = eye - inv_sqrt[..., :, None] * adj * inv_sqrt[..., None, :]
    if lambda_max == "exact":
        with torch.no_grad():
            lam = torch.linalg.eigvalsh(lap)[..., -1].clamp_min(1e-6)
        return 2.0 * lap / lam[..., None, None] - eye
    if lambda_max == "fixed":
        return lap - eye
    raise ValueError(f"lambda_max must be 'fixed' or 'exact', got {lambda_max!r}")


def chebyshev_terms(x: torch.Tensor, lap_hat: torch.Tensor, order: int) -> list[torch.Tensor]:
    """[T_0(L^) x, ..., T_K(L^) x] by the recurrence T_k = 2 L^ T_{k-1} - T_{k-2}.

    ``x`` (S, M, d), ``lap_hat`` (S, M, M); K = ``order`` >= 0.
    """
    terms = [x]
    if order >= 1:
        terms.append(lap_hat @ x)
    for _ in range(2, order + 1):
        terms.append(2.0 * (lap_hat @ terms[-1]) - terms[-2])
    return terms


def masked_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    key_mask: torch.Tensor,
    query_mask: torch.Tensor,
    need_weights: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Scaled dot-product attention with key padding and query masks, NaN-free.

    ``q`` (S, H, Lq, dh), ``k``/``v`` (S, H, Lk, dh), ``key_mask`` (S, Lk) and
    ``query_mask`` (S, Lq) bool. Returns (out (S, H, Lq, dh), weights
    (S, H, Lq, Lk) or None). Weights are exactly 0 on masked keys; rows of
    invalid queries and rows with no valid key are all 0, and so is their
    output. Without ``need_weights`` the fused
    ``scaled_dot_product_attention`` kernel computes the same output
    (several times faster on CPU); a sequence without any valid key is then
    given all keys (finite values) and its output is zeroed by the query mask.
    """
    qm = query_mask[:, None, :, None].to(q.dtype)
    if not need_weights:
        has_key = key_mask.any(-1, keepdim=True)
        attn_mask = (key_mask | ~has_key)[:, None, None, :]
        out = scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return out * qm, None
    scores = (q @ k.transpose(-1, -2)) * (q.shape[-1] ** -0.5)
    km = key_mask[:, None, None, :]
    scores = scores.masked_fill(~km, torch.finfo(scores.dtype).min)
    weights = torch.softmax(scores, dim=-1) * (km.to(q.dtype) * qm)
    return weights @ v, weights


# Additive bias of a masked key. exp(-1e9 - max) underflows to exactly 0 in a float32 or bfloat16 softmax
# (float16 would overflow it to -inf: not used), and unlike -inf a row whose keys are all masked stays finite
# (such a row is always an invalid query, zeroed by its block).
_MASKED_KEY_BIAS = -1e9


class AttentionMask:
    """The key and query masks of one attention stage, prepared once per batch for all its layers.

    ``key`` (S, Lk) and ``query`` (S, Lq) bool. ``fast`` selects the explicit
    attention path (:func:`attend`), whose additive key bias (S, 1, 1, Lk) is
    built here once instead of per layer and head; ``fast=False`` keeps the
    reference path (:func:`masked_attention`, fused ``scaled_dot_product_attention``).
    Measured forward + backward on a CPU (1 thread): the explicit path is 1.9-2.2x
    faster than the fused kernel with 6-12 keys and 0.87-0.91x with 48-88, so it
    is used below 32 keys; on an accelerator the fused kernel is always used.
    """

    __slots__ = ("fast", "key", "key_bias", "query")

    def __init__(self, key: torch.Tensor, query: torch.Tensor, dtype: torch.dtype, fast: bool = True) -> None:
        self.key, self.query, self.fast = key, query, fast
        self.key_bias = None
        if fast:
            bias = torch.zeros(key.shape, dtype=dtype, device=key.device).masked_fill_(~key, _MASKED_KEY_BIAS)
            self.key_bias = bias[:, None, None, :]

    def attend(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, need_weights: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if need_weights or not self.fast or (k.shape[-2] >= _EXPLICIT_MAX_KEYS and q.device.type == "cpu"):
            return masked_attention(q, k, v, self.key, self.query, need_weights)
        if q.device.type != "cpu":  # the fused kernels (flash / memory-efficient) win on an accelerator
            return scaled_dot_product_attention(q, k, v, attn_mask=self.key_bias.to(q.dtype)), None  # bf16 autocast
        return attend(q, k, v, self.key_bias), None


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_bias: torch.Tensor) -> torch.Tensor:
    """softmax(q kᵀ/√dh + key_bias) v: the explicit attention path, without weights or query mask.

    Same output as :func:`masked_attention` on every *valid* query (masked
    keys get weight exactly 0). Invalid queries are not zeroed here: every
    block that calls this zeroes its invalid tokens afterwards, so their values
    never reach the output or the gradient, and one multiply per layer is saved.

    Layout, chosen by measurement (1 CPU thread): torch's softmax over a last
    dimension shorter than 16 is ~10x slower per element than over a longer
    one, so with fewer than 16 keys the scores are built transposed (keys ×
    queries) and normalised over dim -2. With a single key (the temporal stage
    at T = 1) the softmax is exactly 1 for every valid query: the output is v.
    """
    num_keys = k.shape[-2]
    if num_keys == 1:
        return v.expand(*v.shape[:-2], q.shape[-2], v.shape[-1])
    q = q * (q.shape[-1] ** -0.5)
    if num_keys >= _SOFTMAX_FAST_LENGTH:
        scores = torch.matmul(q, k.transpose(-1, -2)) + key_bias
        return torch.matmul(torch.softmax(scores, dim=-1), v)
    scores_t = torch.matmul(k, q.transpose(-1, -2)) + key_bias.transpose(-1, -2)  # (S, H, Lk, Lq)
    return torch.matmul(torch.softmax(scores_t, dim=-2).transpose(-1, -2), v)


# From this many keys on, the fused CPU kernel beats the explicit path (measured fwd+bwd, 1 thread:
# 6 keys 1.9x faster explicit, 12 keys 2.2x, 48 keys 0.87x, 88 keys 0.91x).
_EXPLICIT_MAX_KEYS = 32
# Shortest last dimension for which torch's CPU softmax kernel is vectorised (measured: 15 -> 16 keys is 9x).
_SOFTMAX_FAST_LENGTH = 16


# --------------------------------------------------------------------------- blocks
class MultiHeadAttention(nn.Module):
    """Multi-head attention (eqs. 3-4) with masks; returns per-head weights.

    The key projection has no bias: a key bias adds the same q·b to every score
    of a query, which softmax cancels, so it could never receive a gradient.
    """

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q = nn.Linear(d_model, d_model)
        self.k = nn.Linear(d_model, d_model, bias=False)
        self.v = nn.Linear(d_model, d_model)
        self.out = nn.Linear(d_model, d_model)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        S, L, d = x.shape
        return x.view(S, L, self.num_heads, d // self.num_heads).transpose(1, 2)

    def _project(self, x_q: torch.Tensor, x_kv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q, k, v (split into heads) with one matmul per input: [W_q; W_k; W_v] for self-attention,
        [W_k; W_v] for cross-attention. Same parameters and maths as three Linears, fewer kernels
        (measured ~5 % of a STAR forward + backward at d_model 32)."""
        if x_q is x_kv:
            weight = torch.cat([self.q.weight, self.k.weight, self.v.weight])
            bias = torch.cat([self.q.bias, torch.zeros_like(self.q.bias), self.v.bias])
            q, k, v = nn.functional.linear(x_q, weight, bias).chunk(3, dim=-1)
        else:
            q = self.q(x_q)
            bias = torch.cat([torch.zeros_like(self.v.bias), self.v.bias])
            k, v = nn.functional.linear(x_kv, torch.cat([self.k.weight, self.v.weight]), bias).chunk(2, dim=-1)
        return self._split(q), self._split(k), self._split(v)

    def forward(
        self, x_q: torch.Tensor, x_kv: torch.Tensor, mask: AttentionMask, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not mask.fast or need_weights:  # the reference path (and the attention maps)
            q, k, v = self._split(self.q(x_q)), self._split(self.k(x_kv)), self._split(self.v(x_kv))
            out, weights = mask.attend(q, k, v, need_weights)
        elif x_kv.shape[1] == 1:  # one key: softmax = 1, so the output is v and q, k are unused
            out, weights = self._split(self.v(x_kv)).expand(-1, -1, x_q.shape[1], -1), None
        else:
            q, k, v = self._project(x_q, x_kv)
            out, weights = mask.attend(q, k, v, False)
        S, H, L, dh = out.shape
        return self.out(out.transpose(1, 2).reshape(S, L, H * dh)), weights


class FeedForward(nn.Module):
    """ReLU(ReLU(x W1) W2) W3 (eqs. 6 and 10): d -> ff -> d -> d."""

    def __init__(self, d_model: int, ff_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(d_model, ff_dim),
            nn.ReLU(),
            nn.Linear(ff_dim, d_model),
            nn.ReLU(),
            nn.Linear(d_model, d_model),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class ChebGraphConv(nn.Module):
    """h^G = Σ_{k=0..K} T_k(L^) x θ_k (eq. 2) with θ_k (d_in, d_out) and one bias."""

    def __init__(self, d_in: int, d_out: int, order: int):
        super().__init__()
        self.order = order
        self.theta = nn.Linear(d_in * (order + 1), d_out)

    def forward(self, x: torch.Tensor, lap_hat: torch.Tensor) -> torch.Tensor:
        return self.theta(torch.cat(chebyshev_terms(x, lap_hat, self.order), dim=-1))


class SelfAttentionLayer(nn.Module):
    """Pre-norm transformer layer: x + MHA(LN x); then + FF(LN x); invalid tokens zeroed."""

    def __init__(self, d_model: int, num_heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.norm_attn = nn.LayerNorm(d_model)
        self.attn = MultiHeadAttention(d_model, num_heads)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, ff_dim)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, mask: AttentionMask, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        h = self.norm_attn(x)
        a, weights = self.attn(h, h, mask, need_weights)
        x = x + self.drop(a)  # h^SR / h^TR
        x = x + self.drop(self.ff(self.norm_ff(x)))  # h^SA / h^TT
        return x * mask.query[..., None].to(x.dtype), weights


class SpatialLayer(nn.Module):
    """One spatial-transformer layer: attention branch, Chebyshev GCN branch, sigmoid gate."""

    def __init__(self, d_model: int, num_heads: int, ff_dim: int, order: int, dropout: float):
        super().__init__()
        self.attn_block = SelfAttentionLayer(d_model, num_heads, ff_dim, dropout)
        self.norm_graph = nn.LayerNorm(d_model)
        self.graph = ChebGraphConv(d_model, d_model, order)
        self.gate_attn = nn.Linear(d_model, d_model)
        self.gate_graph = nn.Linear(d_model, d_model, bias=False)  # one bias suffices
        self.drop = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, mask: AttentionMask, lap_hat: torch.Tensor, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        h_sa, weights = self.attn_block(x, mask, need_weights)
        h_g = self.drop(self.graph(self.norm_graph(x), lap_hat))
        gate = torch.sigmoid(self.gate_attn(h_sa) + self.gate_graph(h_g))
        h_st = gate * h_sa + (1.0 - gate) * h_g
        return h_st * mask.query[..., None].to(h_st.dtype), weights


class CrossModalLayer(nn.Module):
    """Cross-modal layer: y + MHA(LN y, LN x_F) (eqs. 12-14), then + FF(LN y)."""

    def __init__(self, d_model: int, num_heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(d_model)
        self.norm_kv = nn.LayerNorm(d_model)
        self.attn = MultiHeadAttention(d_model, num_heads)
        self.norm_ff = nn.LayerNorm(d_model)
        self.ff = FeedForward(d_model, ff_dim)
        self.drop = nn.Dropout(dropout)

    def forward(
        self, y: torch.Tensor, x_f: torch.Tensor, mask: AttentionMask, need_weights: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``mask``: queries = the modality's tokens (L), keys = the fused tokens (2L)."""
        a, weights = self.attn(self.norm_q(y), self.norm_kv(x_f), mask, need_weights)
        y = y + self.drop(a)
        y = y + self.drop(self.ff(self.norm_ff(y)))
        return y * mask.query[..., None].to(y.dtype), weights


# --------------------------------------------------------------------------- encoder
class StarEncoder(ObservationEncoder):
    """NaviSTAR spatio-temporal graph transformer encoder; ``cfg``: the ``encoder.star`` section,
    ``feature_dim`` = ``cfg.d_model``.

    Works for any batch size, history length and agent count (the type and
    step encodings do not depend on them); ``history_length`` / ``num_agents``
    are recorded for checks and the docs.
    """

    def __init__(
        self,
        cfg: StarConfig,
        history_length: int,
        num_agents: int,
        agent_features: int = 5,
        robot_features: int = 8,
        reference: bool = False,
    ):
        super().__init__()
        d = cfg.d_model
        # reference=True: today's code path before the speed work (fused SDPA kernel, masks per layer);
        # kept for the equivalence tests and bench/learner_speed.py. Same parameters, same maths.
        self.reference = reference
        self.cfg = cfg
        self.history_length = history_length
        self.num_agents = num_agents
        self.agent_features = agent_features
        self.robot_features = robot_features
        self.feature_dim = d

        self.spatial_embed = nn.Linear(agent_features, d)
        self.temporal_embed = nn.Linear(agent_features, d)
        # Row 0: robot, row 1: human. Separate tables per stage.
        self.spatial_type = nn.Embedding(2, d)
        self.temporal_type = nn.Embedding(2, d)
        self.fusion_type = nn.Embedding(2, d)
        self.modality = nn.Embedding(2, d)  # row 0: spatial tokens, row 1: temporal tokens

        self.spatial = nn.ModuleList(
            SpatialLayer(d, cfg.num_heads, cfg.ff_dim, cfg.cheb_order, cfg.dropout)
            for _ in range(cfg.spatial_layers)
        )
        self.temporal = nn.ModuleList(
            SelfAttentionLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout)
            for _ in range(cfg.temporal_layers)
        )
        self.cross_spatial = nn.ModuleList(
            CrossModalLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout) for _ in range(cfg.cross_layers)
        )
        self.cross_temporal = nn.ModuleList(
            CrossModalLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout) for _ in range(cfg.cross_layers)
        )
        self.self_attn = nn.ModuleList(
            SelfAttentionLayer(d, cfg.num_heads, cfg.ff_dim, cfg.dropout) for _ in range(cfg.self_layers)
        )
        self.final_norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(3 * d + robot_features, d), nn.ReLU())

    def _type_ids(self, M: int, device: torch.device) -> torch.Tensor:
        ids = torch.ones(M, dtype=torch.long, device=device)
        ids[0] = 0
        return ids

    def forward(  # type: ignore[override]
        self,
        agents: torch.Tensor,
        visible: torch.Tensor,
        robot: torch.Tensor,
        return_attention: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if agents.dim() != 4 or agents.shape[-1] != self.agent_features:
            raise ValueError(f"agents must be (B, T, N+1, {self.agent_features}), got {tuple(agents.shape)}")
        B, T, M, _ = agents.shape
        if tuple(visible.shape) != (B, T, M):
            raise ValueError(f"visible must be {(B, T, M)}, got {tuple(visible.shape)}")
        if tuple(robot.shape) != (B, self.robot_features):
            raise ValueError(f"robot must be {(B, self.robot_features)}, got {tuple(robot.shape)}")
        dtype = self.spatial_embed.weight.dtype
        d = self.feature_dim
        mask = visible != 0  # (B, T, M)
        maskf = mask.to(dtype)[..., None]
        # Masked entries contribute nothing, whatever they hold (NaN/inf included).
        x_in = torch.where(mask[..., None], agents.to(dtype), torch.zeros((), dtype=dtype))
        types = self._type_ids(M, agents.device)

        def want(stack: nn.ModuleList, i: int) -> bool:  # weights of the last layer only
            return return_attention and i == len(stack) - 1

        # ---- spatial transformer: sequences (B*T) of M agents
        fast = not self.reference
        s_mask = mask.reshape(B * T, M)
        s_attn = AttentionMask(s_mask, s_mask, dtype, fast)
        lap_hat = scaled_laplacian(
            x_in[..., :2].reshape(B * T, M, 2), s_mask, self.cfg.kernel_sigma, self.cfg.cheb_lambda_max
        )
        hs = (self.spatial_embed(x_in) + self.spatial_type(types)) * maskf
        hs = hs.reshape(B * T, M, d)
        for i, layer in enumerate(self.spatial):
            hs, w_spatial = layer(hs, s_attn, lap_hat, want(self.spatial, i))
        h_spatial = hs.view(B, T, M, d)

        # ---- temporal transformer: sequences (B*M) of T steps
        steps = step_encoding(T, d, agents.device, dtype)  # (T, d)
        ht = self.temporal_embed(x_in) + self.temporal_type(types) + steps[:, None, :]
        ht = (ht * maskf).transpose(1, 2).reshape(B * M, T, d)
        t_mask = mask.transpose(1, 2).reshape(B * M, T)
        t_attn = AttentionMask(t_mask, t_mask, dtype, fast)
        for i, layer in enumerate(self.temporal):
            ht, w_temporal = layer(ht, t_attn, want(self.temporal, i))
        h_temporal = ht.view(B, M, T, d).transpose(1, 2)  # (B, T, M, d)

        # ---- multi-modal transformer: token (t, i) -> index t*M + i
        L = T * M
        pos = steps[:, None, :] + self.fusion_type(types)  # (T, M, d)
        tok_mask = mask.reshape(B, L)
        tok_maskf = tok_mask.to(dtype)[..., None]
        x_s = (h_spatial + pos + self.modality.weight[0]).reshape(B, L, d) * tok_maskf
        x_t = (h_temporal + pos + self.modality.weight[1]).reshape(B, L, d) * tok_maskf
        x_f = torch.cat([x_s, x_t], dim=1)  # (B, 2L, d)
        f_mask = torch.cat([tok_mask, tok_mask], dim=1)
        cross_attn = AttentionMask(f_mask, tok_mask, dtype, fast)  # both modalities: L queries, 2L keys
        y_s, y_t = x_s, x_t
        for i, layer in enumerate(self.cross_spatial):
            y_s, w_cross_s = layer(y_s, x_f, cross_attn, want(self.cross_spatial, i))
        for i, layer in enumerate(self.cross_temporal):
            y_t, w_cross_t = layer(y_t, x_f, cross_attn, want(self.cross_temporal, i))
        z = torch.cat([y_s, y_t], dim=1)
        self_attn = AttentionMask(f_mask, f_mask, dtype, fast)
        for i, layer in enumerate(self.self_attn):
            z, w_self = layer(z, self_attn, want(self.self_attn, i))
        f_maskf = f_mask.to(dtype)[..., None]
        z = self.final_norm(z) * f_maskf

        # ---- pooling: newest-step robot tokens of both modalities + masked mean + robot state
        robot_idx = (T - 1) * M
        robot_s, robot_t = z[:, robot_idx], z[:, L + robot_idx]
        mean = z.sum(1) / f_maskf.sum(1).clamp_min(1.0)
        features = self.head(torch.cat([robot_s, robot_t, mean, robot.to(dtype)], dim=-1))
        if not return_attention:
            return features
        H = self.cfg.num_heads
        assert w_spatial is not None and w_temporal is not None and w_self is not None
        assert w_cross_s is not None and w_cross_t is not None
        maps = {
            "spatial": w_spatial.view(B, T, H, M, M),
            "temporal": w_temporal.view(B, M, H, T, T),
            "cross_spatial": w_cross_s,
            "cross_temporal": w_cross_t,
            "self": w_self,
        }
        return features, maps


__all__ = [
    "ChebGraphConv",
    "MultiHeadAttention",
    "StarEncoder",
    "chebyshev_terms",
    "gaussian_adjacency",
    "masked_attention",
    "scaled_laplacian",
    "sinusoidal_encoding",
]
