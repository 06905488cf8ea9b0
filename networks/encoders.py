"""The encoder registry: ``encoder.kind`` -> the function that builds that observation encoder.

Every role builds its encoder with :func:`build_encoder` (the learner's agents, the actors' policies, evaluation),
so an encoder registered here with :func:`register_encoder` trains under SAC and PPO and acts with no other
change (docs/extending.md, "Encoders"). STAR, DSRNN's structural RNN and the MLP baseline are registered below.
CADRL and SARL are not encoders but value networks (networks/value.py): their kinds are known to the config and
refused here.
"""

from __future__ import annotations

from collections.abc import Callable

from networks.base import ObservationEncoder
from networks.config import ENCODER_KINDS, EncoderConfig, known_kinds
from networks.mlp import MlpEncoder
from networks.srnn import SrnnEncoder
from networks.star import StarEncoder
from runtime.config import ConfigError

EncoderBuilder = Callable[[EncoderConfig, int, int], ObservationEncoder]
"""``(config, history_length T, num_agents N+1) -> encoder``."""

_BUILDERS: dict[str, EncoderBuilder] = {}


def register_encoder(kind: str, build: EncoderBuilder) -> None:
    """Make ``encoder.kind=<kind>`` build its encoder with ``build``; the kind becomes valid in every config."""
    if not kind.isidentifier():
        raise ValueError(f"encoder kind {kind!r}: must be a Python identifier")
    _BUILDERS[kind] = build
    if kind not in ENCODER_KINDS:
        ENCODER_KINDS.append(kind)


def unregister_encoder(kind: str) -> None:
    """Remove a kind :func:`register_encoder` added (a test's toy encoder)."""
    del _BUILDERS[kind]
    ENCODER_KINDS.remove(kind)


def build_encoder(cfg: EncoderConfig, history_length: int, num_agents: int) -> ObservationEncoder:
    """The encoder ``cfg`` describes, for T = ``history_length`` and N+1 = ``num_agents``."""
    if history_length < 1:
        raise ValueError(f"history_length must be >= 1, got {history_length}")
    if num_agents < 1:
        raise ValueError(f"num_agents must be >= 1 (robot + humans), got {num_agents}")
    if cfg.is_value_network:
        raise ConfigError(f"kind: {cfg.kind!r} is a value network, not an encoder (networks.value)")
    build = _BUILDERS.get(cfg.kind)
    if build is None:
        raise ConfigError(f"kind: must be one of {known_kinds()}, got {cfg.kind!r}")
    return build(cfg, history_length, num_agents)


register_encoder("star", lambda cfg, history, agents: StarEncoder(cfg.star, history, agents))
register_encoder("srnn", lambda cfg, history, agents: SrnnEncoder(cfg.srnn, history))
register_encoder("mlp", lambda cfg, history, agents: MlpEncoder(history, width=cfg.mlp.width))
