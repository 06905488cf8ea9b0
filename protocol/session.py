"""Zenoh session configuration, in one place for every role."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import field
from typing import Literal

from navistar.config import Config, doc


@dataclasses.dataclass(frozen=True)
class ZenohConfig(Config):
    """How a process joins the Zenoh network. Scouting is off: peers are named explicitly."""

    mode: Literal["peer", "client", "router"] = field(
        default="peer", metadata=doc("zenoh mode: peer, client (needs a router in connect) or router")
    )
    connect: tuple[str, ...] = field(default=(), metadata=doc("endpoints to connect to, e.g. tcp/127.0.0.1:7447"))
    listen: tuple[str, ...] = field(default=(), metadata=doc("endpoints to listen on, e.g. tcp/127.0.0.1:0"))
    multicast_scouting: bool = field(default=False, metadata=doc("enable UDP multicast discovery (off: explicit)"))
    gossip_scouting: bool = field(default=False, metadata=doc("enable gossip discovery through peers"))
    shared_memory: bool = field(default=True, metadata=doc("use shared memory for large local payloads"))

    def validate(self) -> None:
        for name in ("connect", "listen"):
            for endpoint in getattr(self, name):
                proto, sep, address = endpoint.partition("/")
                if not sep or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws") or not address:
                    raise ValueError(f"{name}: {endpoint!r} is not an endpoint like tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("connect: client mode needs at least one router endpoint to connect to")

    def to_zenoh(self):
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        return conf


def open_session(cfg: ZenohConfig):
    import zenoh

    return zenoh.open(cfg.to_zenoh())
