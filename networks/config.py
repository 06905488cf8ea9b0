"""Observation-encoder configuration and the named presets (the encoders are built by networks.encoders).

Presets (see docs/star_encoder.md for the reasoning):

``small`` (the default)
    d_model 64, 4 heads, feed-forward 128, one layer per stage, no dropout.
    Fast enough on a CPU for actors and for learner updates at batch 256.
``paper``
    d_model 128, 8 heads, feed-forward 1024, three layers per stage, dropout
    0.1: the sizes of the official NaviSTAR code. Meant for a GPU learner.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import Literal

from runtime.config import Config, ConfigError, doc

# The encoder kinds a config may name: the built-in ones, and any networks.encoders.register_encoder adds.
ENCODER_KINDS: list[str] = ["star", "srnn", "mlp"]
# CrowdNav's value networks (networks/value.py): not encoders, but chosen by the same field.
VALUE_NETWORK_KINDS = ("cadrl", "sarl")


def known_kinds() -> list[str]:
    """Every valid ``encoder.kind``: the encoders (built-in and registered), then the value networks."""
    return [*ENCODER_KINDS, *VALUE_NETWORK_KINDS]


@dataclasses.dataclass(frozen=True)
class EncoderConfig(Config):
    """Observation encoder: the STAR transformer (paper §III-C), DSRNN's structural RNN or the MLP baseline."""

    kind: str = field(
        default="star",
        metadata=doc("encoder: 'star' (spatio-temporal transformer), 'srnn' (DSRNN's structural RNN: the SRNN "
                     "and NaviSRNN baselines) or 'mlp' baseline, all under SAC; 'cadrl' / 'sarl': CrowdNav's "
                     "value networks, trained by value learning and acting by one-step lookahead instead "
                     "(the CADRL and SARL baselines; networks/value.py, docs/baselines.md); or a kind registered "
                     "with networks.encoders.register_encoder"),
    )
    d_model: int = field(default=64, metadata=doc("star: token width d (also the output feature size)"))
    num_heads: int = field(default=4, metadata=doc("star: attention heads per attention layer"))
    ff_dim: int = field(default=128, metadata=doc("star: hidden width of every feed-forward block"))
    spatial_layers: int = field(default=1, metadata=doc("star: spatial transformer layers"))
    temporal_layers: int = field(default=1, metadata=doc("star: temporal transformer layers"))
    cross_layers: int = field(default=1, metadata=doc("star: cross-modal layers per modality"))
    self_layers: int = field(
        default=1, metadata=doc("star: self-attention layers over the crossed sequences")
    )
    cheb_order: int = field(
        default=2, metadata=doc("star: Chebyshev order K of the graph conv (terms T_0..T_K)")
    )
    kernel_sigma: float = field(
        default=2.0, metadata=doc("star: Gaussian-kernel bandwidth (m): A_ij = exp(-d²/(2σ²))")
    )
    cheb_lambda_max: Literal["fixed", "exact"] = field(
        default="fixed",
        metadata=doc("star: λ_max of the scaled Laplacian: 'fixed' (= 2) or 'exact' (eigenvalue)"),
    )
    dropout: float = field(default=0.0, metadata=doc("star: dropout on every residual branch"))
    mlp_width: int = field(default=128, metadata=doc("mlp: hidden width of the MLP baseline"))
    srnn_node_rnn: int = field(default=128, metadata=doc("srnn: hidden size of the robot node's GRU (DSRNN: 128)"))
    srnn_edge_rnn: int = field(
        default=256, metadata=doc("srnn: hidden size of the temporal and spatial edge GRUs (DSRNN: 256)")
    )
    srnn_embedding: int = field(default=64, metadata=doc("srnn: width of the node and edge embeddings (DSRNN: 64)"))
    srnn_attention: int = field(default=64, metadata=doc("srnn: width of the edge attention's embeddings (DSRNN: 64)"))
    srnn_output: int = field(default=256, metadata=doc("srnn: output feature size (DSRNN's node output: 256)"))
    epsilon_start: float = field(
        default=0.5, metadata=doc("cadrl/sarl: the actors' epsilon-greedy exploration at policy version 0 (CrowdNav)")
    )
    epsilon_end: float = field(default=0.1, metadata=doc("cadrl/sarl: ... after epsilon_decay_updates (CrowdNav)"))
    epsilon_decay_updates: int = field(
        default=20_000, metadata=doc("cadrl/sarl: learner updates over which epsilon falls linearly (CrowdNav: "
                                     "4,000 episodes of 100 updates)")
    )
    def validate(self) -> None:
        self._require(self.kind in ENCODER_KINDS or self.kind in VALUE_NETWORK_KINDS, "kind",
                      f"must be one of {known_kinds()}")
        self._require(self.d_model > 0, "d_model", "must be > 0")
        self._require(self.num_heads > 0, "num_heads", "must be > 0")
        self._require(
            self.d_model % self.num_heads == 0,
            "num_heads",
            f"must divide d_model ({self.d_model})",
        )
        self._require(self.ff_dim > 0, "ff_dim", "must be > 0")
        for name in ("spatial_layers", "temporal_layers", "cross_layers", "self_layers"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(1 <= self.cheb_order <= 16, "cheb_order", "must be in [1, 16]")
        self._require(
            math.isfinite(self.kernel_sigma) and self.kernel_sigma > 0, "kernel_sigma", "must be > 0"
        )
        self._require(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")
        self._require(self.mlp_width > 0, "mlp_width", "must be > 0")
        for name in ("srnn_node_rnn", "srnn_edge_rnn", "srnn_embedding", "srnn_attention", "srnn_output"):
            self._require(getattr(self, name) > 0, name, "must be > 0")
        for name in ("epsilon_start", "epsilon_end"):
            self._require(0.0 <= getattr(self, name) <= 1.0, name, "must be in [0, 1]")
        self._require(self.epsilon_decay_updates >= 1, "epsilon_decay_updates", "must be >= 1")

    @property
    def is_value_network(self) -> bool:
        """CADRL / SARL: a value network acting by lookahead (not an encoder under SAC's actor and critics)."""
        return self.kind in VALUE_NETWORK_KINDS

    def epsilon(self, policy_version: int) -> float:
        """cadrl/sarl: the exploration rate of actors holding ``policy_version``."""
        done = min(policy_version / self.epsilon_decay_updates, 1.0)
        return self.epsilon_start + (self.epsilon_end - self.epsilon_start) * done

    # -- presets ---------------------------------------------------------------
    @classmethod
    def small(cls, **changes: object) -> EncoderConfig:
        """The default: CPU-friendly widths, one layer per stage."""
        return cls(**changes)  # type: ignore[arg-type]

    @classmethod
    def paper(cls, **changes: object) -> EncoderConfig:
        """The official NaviSTAR sizes: width 128, ff 1024, 8 heads, 3 layers, dropout 0.1."""
        base = {
            "d_model": 128,
            "num_heads": 8,
            "ff_dim": 1024,
            "spatial_layers": 3,
            "temporal_layers": 3,
            "cross_layers": 3,
            "self_layers": 3,
            "dropout": 0.1,
        }
        base.update(changes)
        return cls(**base)  # type: ignore[arg-type]

    @classmethod
    def preset(cls, name: str, **changes: object) -> EncoderConfig:
        """A named preset (``small`` or ``paper``) with optional field changes."""
        if name not in PRESETS:
            raise ConfigError(f"preset: must be one of {sorted(PRESETS)}, got {name!r}")
        return PRESETS[name].replace(**changes)


PRESETS: dict[str, EncoderConfig] = {"small": EncoderConfig.small(), "paper": EncoderConfig.paper()}

