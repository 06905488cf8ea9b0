"""Zenoh session configuration, in one place for every role."""

from __future__ import annotations

import base64
import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import Literal

from runtime.config import Config, ConfigError, doc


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
    connect_timeout_s: float = field(
        default=0.0, metadata=doc("client: keep retrying to reach the router this long (s); 0 = one try")
    )
    user: str = field(default="", metadata=doc("usrpwd authentication: this peer's user name (secured runs)"))
    password: str = field(default="", repr=False, metadata=doc("usrpwd authentication: this peer's password"))
    users_file: str = field(
        default="", metadata=doc("router only: file of 'user:password' lines; peers must authenticate as one")
    )
    access_control: str = field(
        default="", repr=False, metadata=doc("router only: Zenoh access_control section as JSON (protocol.access)")
    )
    tls_certificate: str = field(
        default="", metadata=doc("router only: PEM file of its TLS certificate (for tls/ listen endpoints)")
    )
    tls_private_key: str = field(
        default="", metadata=doc("router only: PEM file of the certificate's private key")
    )
    tls_root_ca: str = field(
        default="", repr=False,
        metadata=doc("client: PEM text of the run's certificate authority; a tls/ router must present a "
                     "certificate it signed (the credentials file of a secured run carries it)"),
    )

    def validate(self) -> None:
        for name in ("connect", "listen"):
            for endpoint in getattr(self, name):
                proto, sep, address = endpoint.partition("/")
                if not sep or proto not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws") or not address:
                    raise ValueError(f"{name}: {endpoint!r} is not an endpoint like tcp/127.0.0.1:7447")
        if self.mode == "client" and not self.connect:
            raise ValueError("connect: client mode needs at least one router endpoint to connect to")
        self._require(self.connect_timeout_s >= 0, "connect_timeout_s", "must be >= 0 (seconds)")
        if bool(self.user) != bool(self.password):
            raise ValueError("user/password: give both (usrpwd authentication) or neither")
        if (self.users_file or self.access_control) and self.mode != "router":
            raise ValueError("users_file/access_control: only a router checks credentials and access rules")

    def with_credentials(self, path: str | Path) -> ZenohConfig:
        """This config authenticating as the user in ``path`` (JSON ``{"user": ..., "password": ...}``)."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            user, password = data["user"], data["password"]
            if not (isinstance(user, str) and isinstance(password, str) and user and password):
                raise ValueError("user and password must be non-empty strings")
            root_ca = data.get("tls_root_ca", "")
            if not isinstance(root_ca, str) or (root_ca and "BEGIN CERTIFICATE" not in root_ca):
                raise ValueError("tls_root_ca must be a PEM certificate")
        except FileNotFoundError:
            raise ConfigError(f"credentials file {path} does not exist") from None
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as err:
            raise ConfigError(f"credentials file {path} is not a JSON object with a user and a password "
                              f"({type(err).__name__}: {err})") from None
        return self.replace(user=user, password=password, tls_root_ca=root_ca or self.tls_root_ca)

    def to_zenoh(self):
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.user:
            conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": self.user, "password": self.password}))
        if self.users_file:
            conf.insert_json5("transport/auth/usrpwd", json.dumps({"dictionary_file": self.users_file}))
        if self.access_control:
            conf.insert_json5("access_control", self.access_control)
        if self.tls_certificate:
            conf.insert_json5("transport/link/tls/listen_certificate", json.dumps(self.tls_certificate))
            conf.insert_json5("transport/link/tls/listen_private_key", json.dumps(self.tls_private_key))
        if self.tls_root_ca:
            conf.insert_json5("transport/link/tls/root_ca_certificate_base64",
                              json.dumps(base64.b64encode(self.tls_root_ca.encode()).decode()))
            # The run's own authority signs only its router's certificate, so the certificate chain is the
            # check; the host name a remote peer dials (an IP, a NAT address) need not be in it.
            conf.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        return conf


class ConnectError(ConfigError):
    """This process could not join the run's Zenoh router (unreachable, or it refused our credentials)."""


def open_session(cfg: ZenohConfig, say: Callable[[str], None] | None = None):
    """A Zenoh session for ``cfg``. A client that cannot reach its router retries for ``connect_timeout_s``
    (saying so through ``say`` every 10 s: a worker may start before its router), then raises ConnectError."""
    import zenoh

    # Checked here, not in the config: a config is made from the endpoints first, its certificates added after.
    if any(e.startswith("tls/") for e in cfg.listen) and not (cfg.tls_certificate and cfg.tls_private_key):
        raise ConfigError("listen: a tls/ endpoint needs tls_certificate and tls_private_key")
    if any(e.startswith("tls/") for e in cfg.connect) and not cfg.tls_root_ca:
        raise ConfigError("connect: a tls/ router is trusted only with the run's certificate authority; the run's "
                          "credentials files (RUN_DIR/secrets/<role>.<id>.json) carry it: pass --credentials FILE")
    deadline = time.monotonic() + cfg.connect_timeout_s
    said = 0.0
    while True:
        try:
            return zenoh.open(cfg.to_zenoh())
        except zenoh.ZError as err:
            if cfg.mode != "client" or "Unable to connect" not in str(err):
                raise
        refused = why_refused(cfg)  # a router that answers and refuses will not change its mind: say why now
        if refused:
            raise ConnectError(f"cannot join the Zenoh router at {', '.join(cfg.connect)}: {refused}")
        now = time.monotonic()
        if now >= deadline:
            break
        if say is not None and now - said >= 10.0:
            say(f"waiting for the Zenoh router at {', '.join(cfg.connect)} (retrying for another "
                f"{deadline - now:.0f} s)")
            said = now
        time.sleep(min(1.0, max(deadline - now, 0.0)))
    who = f"as user {cfg.user!r}" if cfg.user else "without credentials"
    waited = f" for {cfg.connect_timeout_s:g} s" if cfg.connect_timeout_s else ""
    raise ConnectError(
        f"cannot join the Zenoh router at {', '.join(cfg.connect)} ({who}){waited}: it is not reachable there, or "
        "it refused this peer; a secured run (cluster.security=on) accepts only the credentials in its "
        "RUN_DIR/secrets/ (pass --credentials FILE)")


def _host_port(endpoint: str) -> tuple[str, int] | None:
    proto, _, address = endpoint.partition("/")
    host, _, port = address.partition("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def why_refused(cfg: ZenohConfig, timeout_s: float = 2.0) -> str:
    """Why a router that Zenoh could not join refused this peer, in one sentence; "" if none of its endpoints
    answers at all (not up yet, or not there: the caller retries). Zenoh's own error says only "Unable to
    connect", so this asks the endpoint itself: does a TCP connection open, does its TLS certificate chain to the
    authority this peer trusts (credentials of another run carry another one); if both, the router refused the
    user and password in its Zenoh handshake."""
    import socket
    import ssl

    for endpoint in cfg.connect:
        target = _host_port(endpoint)
        if target is None:
            continue
        try:
            raw = socket.create_connection(target, timeout=timeout_s)
        except OSError:
            continue  # nothing listens there (yet)
        with raw:
            if endpoint.startswith("tls/") and cfg.tls_root_ca:
                context = ssl.create_default_context(cadata=cfg.tls_root_ca)
                context.check_hostname = False  # as Zenoh here: the run's own authority is the check
                try:
                    with context.wrap_socket(raw, server_hostname=target[0]):
                        pass
                except ssl.SSLCertVerificationError:
                    return ("wrong authority: the router's TLS certificate is not signed by the authority in "
                            "your credentials (credentials of another run, or of a run whose certificates were "
                            "made anew?)")
                except (ssl.SSLError, OSError) as err:
                    return f"the TLS handshake with {endpoint} failed ({err}); is it a tls/ endpoint?"
        if not cfg.user:
            return ("the router requires credentials: a secured run (cluster.security=on) admits only the users in "
                    "its RUN_DIR/secrets/ (pass --credentials FILE)")
        return (f"wrong password: the router refused user {cfg.user!r} (a user it does not know, or a password it "
                "does not accept: credentials of another run, or made anew? Use RUN_DIR/secrets/<role>.<id>.json of "
                "this run)")
    return ""


def client_config(connect: list[str] | tuple[str, ...]) -> ZenohConfig:
    """A role's session: a client of the router(s) at ``connect``; with none, a standalone peer."""
    return ZenohConfig(mode="client", connect=tuple(connect)) if connect else ZenohConfig()
