"""Neural networks shared by learner, actors and evaluation: observation encoders (STAR, MLP)."""

from networks.attention_plot import plot_attention_maps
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
