"""navistar: distributed actor-learner RL for socially aware robot navigation."""

__version__ = "0.1.0"
