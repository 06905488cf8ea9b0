"""Query selection (B-Pref ``feed_type``): uniform, ensemble disagreement, entropy.

* uniform: ``n`` random pairs of distinct segments;
* disagreement: among ``large_batch x n`` random candidate pairs, the ``n`` with the largest standard
  deviation across ensemble members of ``P[ε1 > ε0]``;
* entropy: among the same candidates, the ``n`` with the largest mean (over members) binary entropy of
  ``P[ε1 > ε0]`` (the pairs the model finds closest to a coin flip).
"""

from __future__ import annotations

import numpy as np
import torch

from networks.reward import RewardEnsemble, prob_right_better

MODES = ("uniform", "disagreement", "entropy")


def random_pairs(num_segments: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 2) indices of distinct segments."""
    if num_segments < 2:
        return np.zeros((0, 2), np.int64)
    a = rng.integers(0, num_segments, n)
    b = (a + rng.integers(1, num_segments, n)) % num_segments
    return np.stack([a, b], 1)


@torch.no_grad()
def member_probabilities(model: RewardEnsemble, features: torch.Tensor, valid: torch.Tensor,
                         pairs: np.ndarray) -> torch.Tensor:
    """(M, P) ensemble members' ``P[ε1 > ε0]`` for ``pairs`` of segments (features (N, L, F), valid (N, L))."""
    returns = model.segment_returns(features, valid)  # (M, N)
    idx = torch.as_tensor(pairs)
    return prob_right_better(returns[:, idx[:, 0]], returns[:, idx[:, 1]])


def score_pairs(mode: str, probs: torch.Tensor) -> torch.Tensor:
    """Selection score per candidate pair from members' probabilities (M, P); higher = ask first."""
    if mode == "disagreement":
        return probs.std(0, unbiased=False)
    if mode == "entropy":
        p = probs.clamp(1e-6, 1 - 1e-6)
        return (-(p * p.log() + (1 - p) * (1 - p).log())).mean(0)
    raise ValueError(f"selection: unknown scored mode {mode!r}")


def select_pairs(mode: str, n: int, model: RewardEnsemble | None, features: torch.Tensor, valid: torch.Tensor,
                 rng: np.random.Generator, large_batch: int = 10) -> np.ndarray:
    """(k <= n, 2) segment index pairs to query, chosen by ``mode``."""
    if mode not in MODES:
        raise ValueError(f"selection: mode must be one of {MODES}, got {mode!r}")
    num = len(features)
    if mode == "uniform" or model is None:
        return random_pairs(num, n, rng)
    candidates = random_pairs(num, n * large_batch, rng)
    if len(candidates) == 0:
        return candidates
    scores = score_pairs(mode, member_probabilities(model, features, valid, candidates))
    top = torch.argsort(scores, descending=True)[:n].numpy()
    return candidates[top]
