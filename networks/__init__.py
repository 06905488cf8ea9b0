"""Neural networks shared by learner, actors and evaluation: observation encoders (STAR, MLP)."""

from networks.base import ObservationEncoder
from networks.mlp import MlpEncoder

__all__ = ["MlpEncoder", "ObservationEncoder"]
