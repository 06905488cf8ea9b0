"""The ``cluster`` section of the run config: where and how the distributed roles run (navistar.runners.cluster).

Its own module so that the run config (navistar.training) can hold it without importing the launcher.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Literal

from runtime.config import Config, doc


@dataclasses.dataclass(frozen=True)
class ClusterConfig(Config):
    """Where and how the distributed roles run."""

    num_actors: int = field(
        default=2, metadata=doc("local actor processes (each steps num_envs environments); 0 = only remote actors")
    )
    send_every: int = field(default=4, metadata=doc("actor env steps per transitions message"))
    publish_every: int = field(default=50, metadata=doc("learner updates between policy weight publications"))
    prefetch: int = field(default=4, metadata=doc("sample batches the learner keeps in flight"))
    error_buffer_batches: float = field(
        default=100.0, metadata=doc("samples-per-insert slack, in learner batches (replay rate limiter)")
    )
    snapshot_interval_s: float = field(
        default=1.0,
        metadata=doc("replay state snapshot period (s): the transitions live in memory-mapped files, the snapshot "
                     "is their size/cursor (a few hundred bytes), so a killed cluster loses at most this much"),
    )
    checkpoint_every_updates: int = field(default=5_000, metadata=doc("learner checkpoint period (updates)"))
    checkpoint_every_s: float = field(
        default=60.0, metadata=doc("... and at least this often (s): a killed learner loses at most this much")
    )
    actor_torch_threads: int = field(default=1, metadata=doc("torch threads per actor process"))
    learner_torch_threads: int = field(
        default=1,
        metadata=doc("torch threads of the learner; 0 = torch's default (1: actors share the cores; more threads "
                     "then contend and run several times slower)"),
    )
    listen: str = field(
        default="tcp/127.0.0.1:0",
        metadata=doc("endpoint the supervisor's Zenoh router listens on (port 0 = pick a free one): tcp/ on "
                     "loopback; beyond it tls/HOST:PORT (encrypted, the router proves itself with a certificate "
                     "made in RUN_DIR/secrets/tls/; the local roles then use a loopback tcp/ endpoint)"),
    )
    restart_delay_s: float = field(default=1.0, metadata=doc("wait before restarting a dead actor (s)"))
    warm_spares: int = field(
        default=1,
        metadata=doc("processes kept ready with torch, TorchRL and the roles' code imported; a killed role is handed "
                     "to one and serves again in about a second instead of spending 4-8 s on imports (each waits "
                     "idle, using memory only); 0 = restart every role as a new process"),
    )
    max_restarts: int = field(default=20, metadata=doc("restarts allowed per actor before giving up"))
    security: Literal["on", "off"] = field(
        default="on",
        metadata=doc("on: the router admits only peers with this run's credentials (RUN_DIR/secrets/, Zenoh "
                     "user/password) and each may send only its role's messages (Zenoh ACL, protocol/access.py); "
                     "off: anyone who reaches the router can steer the run (loopback only)"),
    )
    count_refusals: Literal["auto", "on", "off"] = field(
        default="auto",
        metadata=doc("count the messages the router's access control denies and the peers its authentication "
                     "refuses (from Zenoh's log: a few microseconds per routed message), warn and report them; "
                     "auto: when it speaks TLS or listens beyond loopback (a tls/ run is one meant for other "
                     "machines: its refusals are worth reporting even while it is tried on 127.0.0.1)"),
    )
    remote_actors: int = field(
        default=4, metadata=doc("credentials made for actors on other machines: ids actor-remote-0 ...")
    )
    remote_sources: int = field(
        default=2, metadata=doc("credentials made for preference sources on other machines: ids human-0 ...")
    )
    learner_replicas: int = field(
        default=0,
        metadata=doc("data-parallel SAC replica processes started beside the learner (ids replica-1 ...): each "
                     "update's batch is split among the learner and the replicas that hold its state, and all "
                     "step with the average of their gradients (learner/replicas.py; a gain only where each has "
                     "its own cores: docs/learner.md); 0 = the learner alone"),
    )
    remote_replicas: int = field(
        default=0, metadata=doc("credentials made for data-parallel replicas on other machines: ids "
                                "replica-remote-0 ... (`navistar replica --id replica-remote-0`)")
    )
    replica_timeout_s: float = field(
        default=10.0, metadata=doc("the longest the learner waits for a replica's gradient before it steps "
                                   "without that share and leaves the replica out for a while (s)")
    )

    def validate(self) -> None:
        self._require(self.num_actors >= 0, "num_actors", "must be >= 0")
        for name in ("send_every", "publish_every", "prefetch", "checkpoint_every_updates"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        # Below one batch the limiter can hold actors (ahead > 0) and refuse the learner's batch at once.
        self._require(self.error_buffer_batches >= 1, "error_buffer_batches", "must be >= 1")
        self._require(self.snapshot_interval_s >= 0, "snapshot_interval_s", "must be >= 0")
        self._require(self.checkpoint_every_s > 0, "checkpoint_every_s", "must be > 0")
        self._require(self.actor_torch_threads >= 1, "actor_torch_threads", "must be >= 1")
        self._require(self.learner_torch_threads >= 0, "learner_torch_threads", "must be >= 0")
        proto, _, address = self.listen.partition("/")
        host, _, port = address.rpartition(":")
        self._require(proto in ("tcp", "tls") and host and port.isdigit(), "listen",
                      "must be a tcp/HOST:PORT or tls/HOST:PORT endpoint")
        loopback = host.strip("[]") in ("127.0.0.1", "localhost", "::1")
        self._require(proto == "tls" or loopback, "listen",
                      f"beyond loopback the router speaks TLS only (on tcp/ anyone on the way reads and alters "
                      f"the run's traffic): use tls/{address} (its certificates are made in RUN_DIR/secrets/tls/)")
        self._require(proto == "tcp" or self.security == "on", "security",
                      "a tls/ router needs security=on (its certificates and the peers' credentials go together)")
        self._require(self.restart_delay_s >= 0, "restart_delay_s", "must be >= 0")
        self._require(0 <= self.warm_spares <= 8, "warm_spares", "must be in [0, 8]")
        self._require(self.max_restarts >= 0, "max_restarts", "must be >= 0")
        self._require(self.remote_actors >= 0, "remote_actors", "must be >= 0")
        self._require(self.remote_sources >= 0, "remote_sources", "must be >= 0")
        self._require(0 <= self.learner_replicas <= 64, "learner_replicas", "must be in [0, 64]")
        self._require(0 <= self.remote_replicas <= 64, "remote_replicas", "must be in [0, 64]")
        self._require(self.replica_timeout_s > 0, "replica_timeout_s", "must be > 0")
        self._require(self.security == "on" or loopback, "security",
                      f"off would open the run to anyone who reaches {self.listen}; keep it on beyond loopback")
        self._require(self.count_refusals != "on" or self.security == "on", "count_refusals",
                      "on needs security=on (without access control and credentials nothing is refused)")

    @property
    def data_parallel(self) -> bool:
        """Whether the learner shares its updates with replicas (local or on other machines)."""
        return self.learner_replicas + self.remote_replicas > 0

    @property
    def counts_refusals(self) -> bool:
        """Whether the router's refusals are counted (count_refusals, auto: on TLS or beyond loopback)."""
        proto, _, address = self.listen.partition("/")
        beyond = address.rpartition(":")[0].strip("[]") not in ("127.0.0.1", "localhost", "::1")
        auto = beyond or proto == "tls"
        return self.security == "on" and (self.count_refusals == "on" or (self.count_refusals == "auto" and auto))
