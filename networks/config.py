"""Observation-encoder configuration and the named presets (the encoders are built by networks.encoders).

Presets (see docs/star_encoder.md for the reasoning):

Each built-in kind's settings are a section of :class:`EncoderConfig`: ``encoder.star``,
``encoder.srnn``, ``encoder.mlp``, ``encoder.value_network`` (cadrl / sarl).

``small`` (the default)
    STAR d_model 64, 4 heads, feed-forward 128, one layer per stage, no dropout.
    Fast enough on a CPU for actors and for learner updates at batch 256.
``paper``
    d_model 128, 8 heads, feed-forward 1024, three layers per stage, dropout
    0.1: the sizes of the official NaviSTAR code. Meant for a GPU learner.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import ClassVar, Literal

from runtime.config import Config, ConfigError, doc

# The encoder kinds a config may name: the built-in ones, and any networks.encoders.register_encoder adds.
ENCODER_KINDS: list[str] = ["star", "srnn", "mlp"]
# CrowdNav's value networks (networks/value.py): not encoders, but chosen by the same field.
VALUE_NETWORK_KINDS = ("cadrl", "sarl")


def known_kinds() -> list[str]:
    """Every valid ``encoder.kind``: the encoders (built-in and registered), then the value networks."""
    return [*ENCODER_KINDS, *VALUE_NETWORK_KINDS]


@dataclasses.dataclass(frozen=True)
class StarConfig(Config):
    """The STAR transformer's sizes (paper §III-C; docs/star_encoder.md)."""

    d_model: int = field(default=64, metadata=doc("token width d (also the output feature size)"))
    num_heads: int = field(default=4, metadata=doc("attention heads per attention layer"))
    ff_dim: int = field(default=128, metadata=doc("hidden width of every feed-forward block"))
    spatial_layers: int = field(default=1, metadata=doc("spatial transformer layers"))
    temporal_layers: int = field(default=1, metadata=doc("temporal transformer layers"))
    cross_layers: int = field(default=1, metadata=doc("cross-modal layers per modality"))
    self_layers: int = field(default=1, metadata=doc("self-attention layers over the crossed sequences"))
    cheb_order: int = field(default=2, metadata=doc("Chebyshev order K of the graph conv (terms T_0..T_K)"))
    kernel_sigma: float = field(default=2.0, metadata=doc("Gaussian-kernel bandwidth (m): A_ij = exp(-d²/(2σ²))"))
    cheb_lambda_max: Literal["fixed", "exact"] = field(
        default="fixed", metadata=doc("λ_max of the scaled Laplacian: 'fixed' (= 2) or 'exact' (eigenvalue)"),
    )
    dropout: float = field(default=0.0, metadata=doc("dropout on every residual branch"))

    def validate(self) -> None:
        self._require(self.d_model > 0, "d_model", "must be > 0")
        self._require(self.num_heads > 0, "num_heads", "must be > 0")
        self._require(self.d_model % self.num_heads == 0, "num_heads", f"must divide d_model ({self.d_model})")
        self._require(self.ff_dim > 0, "ff_dim", "must be > 0")
        for name in ("spatial_layers", "temporal_layers", "cross_layers", "self_layers"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(1 <= self.cheb_order <= 16, "cheb_order", "must be in [1, 16]")
        self._require(math.isfinite(self.kernel_sigma) and self.kernel_sigma > 0, "kernel_sigma", "must be > 0")
        self._require(0.0 <= self.dropout < 1.0, "dropout", "must be in [0, 1)")


@dataclasses.dataclass(frozen=True)
class SrnnConfig(Config):
    """DSRNN's structural RNN (the SRNN and NaviSRNN baselines; networks/srnn.py)."""

    node_rnn: int = field(default=128, metadata=doc("hidden size of the robot node's GRU (DSRNN: 128)"))
    edge_rnn: int = field(default=256, metadata=doc("hidden size of the temporal and spatial edge GRUs (DSRNN: 256)"))
    embedding: int = field(default=64, metadata=doc("width of the node and edge embeddings (DSRNN: 64)"))
    attention: int = field(default=64, metadata=doc("width of the edge attention's embeddings (DSRNN: 64)"))
    output: int = field(default=256, metadata=doc("output feature size (DSRNN's node output: 256)"))

    def validate(self) -> None:
        for name in ("node_rnn", "edge_rnn", "embedding", "attention", "output"):
            self._require(getattr(self, name) > 0, name, "must be > 0")


@dataclasses.dataclass(frozen=True)
class MlpConfig(Config):
    """The MLP baseline over the flattened observation (networks/mlp.py)."""

    width: int = field(default=128, metadata=doc("hidden width"))

    def validate(self) -> None:
        self._require(self.width > 0, "width", "must be > 0")


@dataclasses.dataclass(frozen=True)
class ValueNetworkConfig(Config):
    """CrowdNav's value networks, CADRL and SARL: the actors' epsilon-greedy exploration (networks/value.py)."""

    epsilon_start: float = field(default=0.5, metadata=doc("exploration rate at policy version 0 (CrowdNav)"))
    epsilon_end: float = field(default=0.1, metadata=doc("... after epsilon_decay_updates (CrowdNav)"))
    epsilon_decay_updates: int = field(
        default=20_000, metadata=doc("learner updates over which epsilon falls linearly (CrowdNav: 4,000 episodes "
                                     "of 100 updates)")
    )

    def validate(self) -> None:
        for name in ("epsilon_start", "epsilon_end"):
            self._require(0.0 <= getattr(self, name) <= 1.0, name, "must be in [0, 1]")
        self._require(self.epsilon_decay_updates >= 1, "epsilon_decay_updates", "must be >= 1")

    def epsilon(self, policy_version: int) -> float:
        """The exploration rate of actors holding ``policy_version``."""
        done = min(policy_version / self.epsilon_decay_updates, 1.0)
        return self.epsilon_start + (self.epsilon_end - self.epsilon_start) * done


@dataclasses.dataclass(frozen=True)
class EncoderConfig(Config):
    """The observation encoder: which kind, and each built-in kind's own section (only ``kind``'s is read)."""

    kind: str = field(
        default="star",
        metadata=doc("encoder: 'star' (spatio-temporal transformer), 'srnn' (DSRNN's structural RNN: the SRNN "
                     "and NaviSRNN baselines) or 'mlp' baseline, all under SAC; 'cadrl' / 'sarl': CrowdNav's "
                     "value networks, trained by value learning and acting by one-step lookahead instead "
                     "(the CADRL and SARL baselines; networks/value.py, docs/baselines.md); or a kind registered "
                     "with networks.encoders.register_encoder"),
    )
    star: StarConfig = field(default_factory=StarConfig, metadata=doc("kind star: the transformer's sizes"))
    srnn: SrnnConfig = field(default_factory=SrnnConfig, metadata=doc("kind srnn: DSRNN's sizes"))
    mlp: MlpConfig = field(default_factory=MlpConfig, metadata=doc("kind mlp: the MLP baseline's width"))
    value_network: ValueNetworkConfig = field(
        default_factory=ValueNetworkConfig, metadata=doc("kinds cadrl and sarl: the actors' exploration"))

    # The sections' fields were flat here before (encoder.d_model, encoder.srnn_output, encoder.mlp_width, ...):
    # older configs, checkpoints and --set overrides still mean them.
    MOVED_FIELDS: ClassVar[dict[str, str]] = {
        **{name: f"star.{name}" for name in ("d_model", "num_heads", "ff_dim", "spatial_layers", "temporal_layers",
                                             "cross_layers", "self_layers", "cheb_order", "kernel_sigma",
                                             "cheb_lambda_max", "dropout")},
        **{f"srnn_{name}": f"srnn.{name}" for name in ("node_rnn", "edge_rnn", "embedding", "attention", "output")},
        "mlp_width": "mlp.width",
        **{name: f"value_network.{name}" for name in ("epsilon_start", "epsilon_end", "epsilon_decay_updates")},
    }

    def validate(self) -> None:
        self._require(self.kind in ENCODER_KINDS or self.kind in VALUE_NETWORK_KINDS, "kind",
                      f"must be one of {known_kinds()}")

    @property
    def is_value_network(self) -> bool:
        """CADRL / SARL: a value network acting by lookahead (not an encoder under SAC's actor and critics)."""
        return self.kind in VALUE_NETWORK_KINDS

    def epsilon(self, policy_version: int) -> float:
        """cadrl/sarl: the exploration rate of actors holding ``policy_version``."""
        return self.value_network.epsilon(policy_version)

    # -- presets ---------------------------------------------------------------
    @classmethod
    def small(cls, **changes: object) -> EncoderConfig:
        """The default: CPU-friendly widths, one layer per stage (``changes``: fields by name, old names too)."""
        return cls.from_dict(dict(changes))

    @classmethod
    def paper(cls, **changes: object) -> EncoderConfig:
        """The official NaviSTAR sizes: width 128, ff 1024, 8 heads, 3 layers, dropout 0.1."""
        star = {"d_model": 128, "num_heads": 8, "ff_dim": 1024, "spatial_layers": 3, "temporal_layers": 3,
                "cross_layers": 3, "self_layers": 3, "dropout": 0.1}
        return cls.from_dict({"star": star, **changes})

    @classmethod
    def preset(cls, name: str, **changes: object) -> EncoderConfig:
        """A named preset (``small`` or ``paper``) with optional field changes."""
        if name not in PRESETS:
            raise ConfigError(f"preset: must be one of {sorted(PRESETS)}, got {name!r}")
        return cls.from_dict({**PRESETS[name].to_dict(), **changes})


PRESETS: dict[str, EncoderConfig] = {"small": EncoderConfig.small(), "paper": EncoderConfig.paper()}

