"""Neural networks shared by learner, actors and evaluation: observation encoders (STAR, SRNN, MLP)."""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "PRESETS",
    "EncoderConfig",
    "MlpConfig",
    "MlpEncoder",
    "ObservationEncoder",
    "SrnnConfig",
    "SrnnEncoder",
    "StarConfig",
    "StarEncoder",
    "ValueNetworkConfig",
    "build_encoder",
    "plot_attention_maps",
    "register_encoder",
]


# Lazy: a config module (networks.config, read by every role's CLI) must not pull in torch, nor anything
# matplotlib; what a name needs is imported on first use.
_HOMES = {"PRESETS": "networks.config", "EncoderConfig": "networks.config", "StarConfig": "networks.config",
          "SrnnConfig": "networks.config", "MlpConfig": "networks.config", "ValueNetworkConfig": "networks.config",
          "build_encoder": "networks.encoders",
          "register_encoder": "networks.encoders",
          "ObservationEncoder": "networks.base", "MlpEncoder": "networks.mlp", "StarEncoder": "networks.star",
          "SrnnEncoder": "networks.srnn",
          "plot_attention_maps": "networks.attention_plot"}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'networks' has no attribute {name!r}")
