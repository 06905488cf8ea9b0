"""The reward model's trainer: the ensemble, its dataset, eq. 19's training round and the published reward version.

A round trains every member on all labels but the held-out ones (a split by query id,
stable across restarts), each on its own permutation, for up to ``train_epochs`` epochs
(early stop on the batches' accuracy, once the outcome prior holds), then fits the
statistics SAC's standardised r̂ uses on all labelled steps and measures the held-out
accuracy. Each round is a new reward version, a ``weights`` message.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np
import torch

from networks.reward import LABEL_TARGETS, RewardEnsemble, bradley_terry_loss, feature_dim
from protocol.codec import Message
from protocol.messages import weights_message
from reward_model.config import RewardModelConfig
from reward_model.persistence import PublishedFigures
from reward_model.store import Label

Dataset = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # segment features, step masks, label targets ω


def is_holdout(query_id: str, fraction: float) -> bool:
    """Deterministic held-out split by query id (stable across restarts)."""
    return fraction > 0 and (zlib.crc32(query_id.encode()) % 10_000) < fraction * 10_000


def dataset(labels: Sequence[Label], holdout: bool) -> Dataset | None:
    """The (held-out or training) labels but skips as tensors; None if there are none."""
    rows = [lab for lab in labels if lab.label != "skip" and lab.holdout == holdout]
    if not rows:
        return None
    f = torch.from_numpy(np.stack([np.stack([r.features0, r.features1]) for r in rows]).astype(np.float32))
    v = torch.from_numpy(np.stack([np.stack([r.valid0, r.valid1]) for r in rows]).astype(np.float32))
    w = torch.tensor([LABEL_TARGETS[r.label] for r in rows], dtype=torch.float32)
    return f, v, w


class RewardTrainer:
    """The ensemble, its optimiser and figures, and the newest version it published (see the module docstring).

    ``rng`` is the service's generator, shared with query selection: the two draw from it in turn."""

    def __init__(self, cfg: RewardModelConfig, num_agents: int, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        torch.manual_seed(cfg.seed)
        self.model = RewardEnsemble(feature_dim(num_agents), cfg.members, cfg.hidden, cfg.output_scale)
        outcome = [self.model.outcome]
        mlps = [p for name, p in self.model.named_parameters() if name != "outcome"]
        self.optim = torch.optim.Adam([{"params": mlps}, {"params": outcome, "lr": cfg.outcome_lr}], lr=cfg.lr)
        self.version = 0
        self.latest_weights: Message | None = None
        self.labels_at_train = 0  # labels there were when the newest round started
        self.holdout_accuracy = float("nan")
        self.train_accuracy = float("nan")
        self.last_loss = float("nan")
        self.arrival_value = self.collision_value = float("nan")

    @torch.no_grad()
    def accuracy(self, f: torch.Tensor, v: torch.Tensor, w: torch.Tensor) -> float:
        """Share of non-equal labels whose preferred segment the ensemble-mean reward also prefers."""
        n = len(f)
        ret = self.model.segment_returns(f.flatten(0, 1), v.flatten(0, 1)).mean(0).reshape(n, 2)
        decided = w[:, 0] != w[:, 1]
        if not decided.any():
            return float("nan")
        agree = (ret[:, 1] > ret[:, 0]) == (w[:, 1] > w[:, 0])
        return float(agree[decided].float().mean())

    def fit(self, train: Dataset, held: Dataset | None) -> None:
        """One training round (eq. 19) on ``train``, then the step statistics and the held-out accuracy."""
        cfg = self.cfg
        f, v, w = train
        n = len(f)
        self.model.train()
        decided = w[:, 0] != w[:, 1]
        for _ in range(cfg.train_epochs):
            perms = [torch.from_numpy(self.rng.permutation(n)) for _ in range(self.model.num_members)]
            losses, correct, counted, prior_penalty = [], 0.0, 0, 0.0
            for start in range(0, n, cfg.reward_batch):
                loss = 0.0
                for m in range(self.model.num_members):
                    idx = perms[m][start:start + cfg.reward_batch]
                    if cfg.outcome_prior:
                        r, prior = self.model.centred_returns_with_outcome_prior(
                            m, f[idx].flatten(0, 1), v[idx].flatten(0, 1), cfg.outcome_prior_margin)
                        loss = loss + prior
                        prior_penalty += float(prior.detach())
                    else:
                        r = self.model.centred_member_returns(m, f[idx].flatten(0, 1), v[idx].flatten(0, 1))
                    r = r.reshape(-1, 2)
                    loss = loss + bradley_terry_loss(r[:, 0], r[:, 1], w[idx])
                    with torch.no_grad():  # B-Pref: training accuracy from the batches themselves
                        d = decided[idx]
                        correct += float(((r[:, 1] > r[:, 0]) == (w[idx, 1] > w[idx, 0]))[d].sum())
                        counted += int(d.sum())
                self.optim.zero_grad(set_to_none=True)
                loss.backward()
                self.optim.step()
                losses.append(loss.item() / self.model.num_members)
            self.last_loss = float(np.mean(losses))
            self.train_accuracy = correct / counted if counted else float("nan")
            if self.train_accuracy > cfg.early_stop_accuracy and prior_penalty == 0.0:
                break
        self.model.eval()
        segments = [f] if held is None else [f, held[0]]
        masks = [v] if held is None else [v, held[1]]
        self.model.fit_statistics(torch.cat(segments).flatten(0, 1), torch.cat(masks).flatten(0, 1))
        if cfg.outcome_prior:  # the guarantee, on all labelled steps (the hinge above saw batches)
            self.model.project_outcomes(cfg.outcome_prior_margin)
        self.holdout_accuracy = self.accuracy(*held) if held is not None else float("nan")
        with torch.no_grad():  # what SAC will get for an arrival / a collision, in std of an ordinary step
            values = (self.model.outcome.mean(0) - self.model.baseline.mean()) / self.model.scale
        self.arrival_value, self.collision_value = (float(v) for v in values)

    def publish(self) -> Message:
        """The fitted ensemble as the next reward version's ``weights`` message."""
        self.version += 1
        self.latest_weights = weights_message("reward", self.version, self.model.numpy_parameters())
        return self.latest_weights

    def figures(self) -> PublishedFigures:
        return PublishedFigures(self.labels_at_train, self.holdout_accuracy, self.arrival_value, self.collision_value)

    def resume(self, version: int, message: Message, figures: PublishedFigures) -> None:
        """Serve a stored version again (its parameters are already in :attr:`model`)."""
        self.latest_weights, self.version = message, version
        self.labels_at_train = figures.labels
        self.holdout_accuracy = figures.holdout_accuracy
        self.arrival_value, self.collision_value = figures.arrival_value, figures.collision_value
