"""Neural networks shared by learner, actors and evaluation: observation encoders (STAR, MLP)."""

from __future__ import annotations

from typing import Any

from networks.base import ObservationEncoder
from networks.config import PRESETS, EncoderConfig, build_encoder
from networks.mlp import MlpEncoder
from networks.star import StarEncoder

__all__ = [
    "PRESETS",
    "EncoderConfig",
    "MlpEncoder",
    "ObservationEncoder",
    "StarEncoder",
    "build_encoder",
    "plot_attention_maps",
]


def __getattr__(name: str) -> Any:
    # Lazy: importing networks (actors, learner) should not pull in matplotlib.
    if name == "plot_attention_maps":
        from networks.attention_plot import plot_attention_maps

        return plot_attention_maps
    raise AttributeError(f"module 'networks' has no attribute {name!r}")
