"""Distributed training: the cluster section of the run config, role processes and the local launcher.

``navistar train`` (the default, distributed mode) writes the run config to
``RUN_DIR/config.json`` and starts, under a supervisor that hosts the Zenoh
router: one replay service, one learner and ``cluster.num_actors`` actors, each
``python -m navistar.cli <role> --connect ENDPOINT --run-dir RUN_DIR``. Each
role can be started the same way by hand on another machine.

Every knob exists once: actors take ``num_envs`` and ``warmup_policy`` from
the run config, the replay service its capacity from ``learner.replay_capacity``,
its minimum size from ``warmup_steps`` and its samples-per-insert limit from
``updates_per_step * learner.batch_size``.
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from runtime.config import Config, ConfigError, doc

if TYPE_CHECKING:
    from actors.worker import ActorConfig
    from deploy.supervisor import RoleProcess
    from learner.config import LearnerLoopConfig
    from learner.main import RewardPlan
    from navistar.training import TrainConfig
    from protocol import Keys
    from replay.store import ReplayConfig
    from runtime.session import ZenohConfig

log = logging.getLogger("navistar.cluster")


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
        self._require(self.security == "on" or loopback, "security",
                      f"off would open the run to anyone who reaches {self.listen}; keep it on beyond loopback")
        self._require(self.count_refusals != "on" or self.security == "on", "count_refusals",
                      "on needs security=on (without access control and credentials nothing is refused)")

    @property
    def counts_refusals(self) -> bool:
        """Whether the router's refusals are counted (count_refusals, auto: on TLS or beyond loopback)."""
        proto, _, address = self.listen.partition("/")
        beyond = address.rpartition(":")[0].strip("[]") not in ("127.0.0.1", "localhost", "::1")
        auto = beyond or proto == "tls"
        return self.security == "on" and (self.count_refusals == "on" or (self.count_refusals == "auto" and auto))


def learner_loop_config(cfg: TrainConfig) -> LearnerLoopConfig:
    from learner.config import LearnerLoopConfig

    return LearnerLoopConfig(seed=cfg.seed, total_env_steps=cfg.total_env_steps, total_episodes=cfg.total_episodes,
                             time_budget_s=cfg.time_budget_s,
                             publish_every=cfg.cluster.publish_every,
                             checkpoint_every_updates=cfg.cluster.checkpoint_every_updates,
                             checkpoint_every_s=cfg.cluster.checkpoint_every_s)


def reward_plan(cfg: TrainConfig) -> RewardPlan | None:
    """The learner's learned reward (None: the environment's handcrafted one)."""
    from learner.main import RewardPlan

    if cfg.reward.kind != "learned":
        return None
    num_agents, horizon = cfg.env.num_humans + 1, cfg.discounted_horizon
    return RewardPlan(make=lambda resumed: cfg.reward.learned_reward(num_agents, resumed, horizon),
                      first_round_due=cfg.reward.first_round_due,
                      reset_critic=cfg.reward.resets_critic_on(0, 1))


def actor_config(cfg: TrainConfig) -> ActorConfig:
    from actors.worker import ActorConfig

    return ActorConfig(num_envs=cfg.num_envs, send_every=cfg.cluster.send_every, warmup_policy=cfg.warmup_policy,
                       torch_threads=cfg.cluster.actor_torch_threads)


def replay_config(cfg: TrainConfig) -> ReplayConfig:
    from replay.store import ReplayConfig

    batch = cfg.learner.batch_size
    if cfg.learner.algorithm == "ppo":
        # On-policy: what the learner reads counts as consumed (ReplayStore.recent), and the actors may run two
        # messages each past it, so that they pause soon while it trains on a rollout (what they would collect
        # then is of the old version, dropped).
        return ReplayConfig(
            capacity=cfg.learner.replay_capacity, min_size_to_sample=1, samples_per_insert=1.0,
            error_buffer=2.0 * cfg.num_envs * cfg.cluster.send_every * max(cfg.cluster.num_actors, 1),
            snapshot_interval_s=cfg.cluster.snapshot_interval_s,
        )
    return ReplayConfig(
        capacity=cfg.learner.replay_capacity,
        min_size_to_sample=min(max(batch, cfg.warmup_steps), cfg.learner.replay_capacity),
        samples_per_insert=cfg.updates_per_step * batch,
        error_buffer=cfg.cluster.error_buffer_batches * batch,
        snapshot_interval_s=cfg.cluster.snapshot_interval_s,
    )


def resolve_listen(endpoint: str) -> str:
    """Replace port 0 by a free port (the endpoint is handed to children, so it must be concrete)."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if port != "0":
        return endpoint
    with socket.socket() as s:
        s.bind((host.strip("[]"), 0))
        return f"{proto}/{host}:{s.getsockname()[1]}"


def check_listen(endpoint: str) -> None:
    """A :class:`ConfigError` now, before the run folder is written, if the router could not listen on ``endpoint``
    (its port in use, an address that is not this machine's); port 0 always works (a free one is picked)."""
    host, _, port = endpoint.partition("/")[2].rpartition(":")
    if port == "0":
        return
    try:
        infos = socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
        family, kind, number, _, where = infos[0]
        with socket.socket(family, kind, number) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the router binds: TIME_WAIT is fine
            probe.bind(where)
    except OSError as err:
        raise ConfigError(f"cluster.listen: the router cannot listen on {endpoint} "
                          f"({err.strerror or err}): pick a free port on one of this machine's addresses "
                          "(port 0 picks a free one)") from None


def run_members(cfg: TrainConfig) -> list[tuple[str, str]]:
    """Every (protocol role, id) that may join the run: the local roles ``launch`` starts, then the slots for
    remote actors and preference sources (each gets a credentials file in a secured run)."""
    members = [("replay", "replay-0"), ("learner", "learner-0")]
    members += [("actor", f"actor-{i}") for i in range(cfg.cluster.num_actors)]
    if cfg.reward.kind == "learned":
        members.append(("reward", "reward-0"))
        if cfg.reward.scripted_teacher:
            members.append(("source", "teacher-0"))
    members += [("actor", f"actor-remote-{i}") for i in range(cfg.cluster.remote_actors)]
    members += [("source", f"human-{i}") for i in range(cfg.cluster.remote_sources)]
    return members


def provision_run(cfg: TrainConfig, run_dir: Path, tls: bool) -> tuple[Path, tuple[Path, Path] | None]:
    """Make (or reuse) the run's credentials in ``RUN_DIR/secrets/`` and, with ``tls``, its certificates;
    returns the router's user dictionary and (certificate, key) when TLS."""
    from deploy.credentials import provision, router_certificates

    if tls:
        certificate, key, root_ca = router_certificates(run_dir)
        return provision(run_dir, run_members(cfg), root_ca), (certificate, key)
    return provision(run_dir, run_members(cfg)), None


def prepare(cfg: TrainConfig, run_dir: Path) -> list[Path]:
    """Write a run folder without starting it: ``config.json`` and, when secured, the credentials (and with a
    tls/ listen endpoint the certificates) that ``navistar train --config RUN_DIR/config.json`` will use and
    that an orchestrator hands to the machines beforehand (deploy/k8s/). Returns the files written."""
    if (run_dir / "config.json").exists():
        raise ConfigError(f"--run-dir: {str(run_dir)!r} already holds a run (config.json); prepare a new folder")
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg.save(run_dir / "config.json")
    if cfg.cluster.security != "on":
        return [run_dir / "config.json"]
    provision_run(cfg, run_dir, tls=cfg.cluster.listen.startswith("tls/"))
    return [run_dir / "config.json", *sorted(p for p in (run_dir / "secrets").rglob("*") if p.is_file())]


def secure_router(router: ZenohConfig, cfg: TrainConfig, run_dir: Path, keys: Keys,
                  processes: list[RoleProcess]) -> ZenohConfig:
    """Provision credentials for the local roles and the remote slots; pass each local role its file; return
    the router's config with the user dictionary and the run's ACL (protocol/access.py)."""
    import json

    from deploy.credentials import credentials_path
    from protocol.access import access_control

    members = run_members(cfg)
    strangers = [(proc.role, proc.id) for proc in processes if (proc.role, proc.id) not in members]
    if strangers:  # a role launched without credentials would be refused by its own router
        raise RuntimeError(f"run_members lacks the local roles {strangers}")
    users, tls = provision_run(cfg, run_dir, tls=any(e.startswith("tls/") for e in router.listen))
    if tls is not None:
        router = router.replace(tls_certificate=str(tls[0]), tls_private_key=str(tls[1]))
    for proc in processes:
        credentials = ["--credentials", str(credentials_path(run_dir, proc.role, proc.id))]
        proc.argv = [*proc.argv, *credentials]
        if proc.restart_argv is not None:
            proc.restart_argv = [*proc.restart_argv, *credentials]
    return router.replace(users_file=str(users), access_control=json.dumps(access_control(keys, members)))


def launch(cfg: TrainConfig, run_dir: Path, run_id: str, resume: bool = False, progress: bool = True,
           started: Callable[[], None] | None = None) -> tuple[int, dict[str, float]]:
    """Start the local cluster for ``cfg`` and supervise it to the end.

    Returns the learner's exit code and the supervisor's last summary of the cluster. ``started`` is called once
    the router is up, just before the roles start (an error before it means nothing ran).
    """
    import zenoh

    from deploy.supervisor import RoleProcess, SparePool, Supervisor, role_argv
    from protocol import Keys
    from runtime.session import ZenohConfig

    check_listen(cfg.cluster.listen)
    cfg.save(run_dir / "config.json")  # makes the folder
    endpoint = resolve_listen(cfg.cluster.listen)
    # A tls/ router is for the other machines; the roles on this one join it on a loopback tcp/ endpoint.
    local = resolve_listen("tcp/127.0.0.1:0") if endpoint.startswith("tls/") else endpoint
    # The router is up before its roles start: a role that cannot join within 5 s is refused (e.g. a wrong
    # credentials file) and exits, so the supervisor's crash-loop check sees it.
    common = ["--connect", local, "--run-dir", str(run_dir), "--run-id", run_id, "--connect-timeout", "5"]
    logs = run_dir / "logs"
    processes = [
        RoleProcess("replay", "replay-0", role_argv("replay", *common), restart=True, log_path=logs / "replay.log"),
        RoleProcess("learner", "learner-0", role_argv("learner", *common, *(["--resume"] if resume else [])),
                    restart=False, log_path=logs / "learner.log",
                    restart_argv=role_argv("learner", *common, "--resume")),  # after a kill: from its checkpoint
    ]
    for i in range(cfg.cluster.num_actors):
        processes.append(RoleProcess("actor", f"actor-{i}", role_argv("actor", *common, "--id", f"actor-{i}"),
                                     restart=True, log_path=logs / f"actor-{i}.log"))
    if cfg.reward.kind == "learned":  # the reward model and (unless humans label) the scripted teacher
        processes.append(RoleProcess("reward", "reward-0", role_argv("reward-model", *common), restart=True,
                                     log_path=logs / "reward-model.log"))
        if cfg.reward.scripted_teacher:
            processes.append(RoleProcess("source", "teacher-0", role_argv("teacher", *common), restart=True,
                                         log_path=logs / "teacher.log"))
    keys = Keys(run_id)
    router = ZenohConfig(mode="router", listen=tuple(dict.fromkeys((endpoint, local))))
    if cfg.cluster.security == "on":
        router = secure_router(router, cfg, run_dir, keys, processes)
    spares = SparePool(role_argv("spare", "--run-dir", str(run_dir)), cfg.cluster.warm_spares,
                       logs / "spare.log") if cfg.cluster.warm_spares else None
    refusals = None
    if cfg.cluster.counts_refusals:
        from runtime.refusals import RouterRefusals

        try:
            refusals = RouterRefusals.install()  # before the router's session opens
        except OSError as err:  # e.g. this process has no stdout to pass Zenoh's log through
            print(f"cluster {run_id}: warning: the router's refusals are not counted ({err})", file=sys.stderr)
    try:
        supervisor = Supervisor(keys, endpoint, processes, restart_delay_s=cfg.cluster.restart_delay_s,
                                max_restarts=cfg.cluster.max_restarts, progress=progress,
                                curve_path=run_dir / "cluster_curve.csv", tb_dir=run_dir / "tb" / "cluster",
                                router_config=router, spares=spares, pids_path=logs / "pids.json",
                                refusals=refusals, resumed=resume)
    except zenoh.ZError as err:  # taken since check_listen, or refused by Zenoh itself: nothing has started
        reason = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise ConfigError(f"cluster.listen: the router cannot listen on {endpoint} ({reason})") from None
    if started is not None:
        started()  # from here on the run folder is the run's: a failure no longer undoes what was written
    started = time.monotonic()
    where = f"{endpoint} (TLS, for other machines) and {local} (this machine's roles)" if local != endpoint \
        else endpoint
    print(f"cluster {run_id}: router on {where}; logs in {logs}", flush=True)
    if cfg.cluster.security == "on":
        tls = " and the run's TLS authority" if local != endpoint else ""
        print(f"cluster {run_id}: secured (Zenoh user/password + ACL{' + TLS' if tls else ''}); a peer on another "
              f"machine needs its credentials file from {run_dir / 'secrets'} (e.g. actor.actor-remote-0.json, "
              f"source.human-0.json: its user, password{tls})", flush=True)
    code = supervisor.run(done_role="learner")
    if supervisor.failure:
        print(f"cluster {run_id}: stopped because {supervisor.failure}", file=sys.stderr, flush=True)
    summary = supervisor.monitor.summary()
    summary["restarts"] = float(sum(p.restarts for p in processes))
    summary["interrupted"] = float(supervisor.interrupted)
    if refusals is not None:
        denied, refused = supervisor.refused()
        summary["refused_messages"] = float(sum(denied.values()))
        summary["refused_connections"] = float(sum(refused.values()))
    print(f"cluster {run_id}: finished in {time.monotonic() - started:.0f} s with exit code {code}; "
          f"{int(summary['updates'])} updates, {int(summary['env_steps'])} env steps, "
          f"{int(summary['restarts'])} restarts", flush=True)
    if summary["replay_missed_transitions"] or summary["actors_sent_while_replay_silent"]:
        print(f"cluster {run_id}: about {int(summary['replay_missed_transitions'])} transitions never reached the "
              f"replay (counted by it from the actors' message numbers: sent while it was down, or stored after its "
              f"last snapshot); the actors sent {int(summary['actors_sent_while_replay_silent'])} after its last "
              "status before it fell silent", flush=True)
    if cfg.reward.kind == "learned" and code == 0 and summary["learner_reward_version"] == 0:
        print(f"cluster {run_id}: warning: the learner never received a learned reward (no labels came in time); "
              "this policy was trained on the exploration reward only", file=sys.stderr, flush=True)
    return code, summary
