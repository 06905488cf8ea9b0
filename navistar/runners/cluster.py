"""The cluster placement: every role of a run in its own process, over Zenoh, under a supervisor.

``train(config, run_dir)`` (``navistar train``) writes the run config to ``RUN_DIR/config.json`` and starts,
under a supervisor that hosts the Zenoh router, the roles :func:`navistar.runners.roles.local_roles` lists (the
replay, the learner, ``cluster.num_actors`` actors and, with a learned reward, the reward model and its scripted
teacher), each ``python -m navistar.cli <role> --connect ENDPOINT --run-dir RUN_DIR``; each role can be started
the same way by hand on another machine. At the end it runs the final test, as the serial placement
(navistar.runners.serial) does, and returns the same summary. :func:`launch` is the launcher alone (no test).
"""

from __future__ import annotations

import logging
import socket
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from navistar.builders import run_builder
from navistar.runners.hooks import check_run_dir, final_test_summary, run_summary
from navistar.runners.roles import local_roles
from runtime.config import ConfigError

if TYPE_CHECKING:
    from deploy.supervisor import RoleProcess
    from navistar.training import TrainConfig
    from protocol import Keys
    from runtime.session import ZenohConfig

log = logging.getLogger("navistar.cluster")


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
    members = local_roles(cfg)
    members += [("actor", f"actor-remote-{i}") for i in range(cfg.cluster.remote_actors)]
    members += [("source", f"human-{i}") for i in range(cfg.cluster.remote_sources)]
    members += [("replica", f"replica-remote-{i}") for i in range(cfg.cluster.remote_replicas)]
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


def _role_process(role: str, node_id: str, common: list[str], resume: bool, logs: Path) -> RoleProcess:
    """The supervised process of one local role (``navistar <command>``; the learner restarts from its
    checkpoint, the others as they started)."""
    from deploy.supervisor import RoleProcess, role_argv

    if role == "learner":
        return RoleProcess(role, node_id, role_argv("learner", *common, *(["--resume"] if resume else [])),
                           restart=False, log_path=logs / "learner.log",
                           restart_argv=role_argv("learner", *common, "--resume"))  # after a kill: from its checkpoint
    if role in ("actor", "replica"):  # a replica restarted comes back with the learner's state
        return RoleProcess(role, node_id, role_argv(role, *common, "--id", node_id), restart=True,
                           log_path=logs / f"{node_id}.log")
    command = ROLE_COMMANDS[role]
    return RoleProcess(role, node_id, role_argv(command, *common), restart=True, log_path=logs / f"{command}.log")


# The ``navistar`` command of each protocol role (the actors' and the learner's: their own).
ROLE_COMMANDS = {"replay": "replay", "learner": "learner", "actor": "actor", "reward": "reward-model",
                 "source": "teacher", "replica": "replica"}


def launch(cfg: TrainConfig, run_dir: Path, run_id: str, resume: bool = False, progress: bool = True,
           started: Callable[[], None] | None = None) -> tuple[int, dict[str, float]]:
    """Start the local cluster for ``cfg`` and supervise it to the end.

    Returns the learner's exit code and the supervisor's last summary of the cluster. ``started`` is called once
    the router is up, just before the roles start (an error before it means nothing ran).
    """
    import zenoh

    from deploy.supervisor import SparePool, Supervisor, role_argv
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
    processes = [_role_process(role, node_id, common, resume, logs) for role, node_id in local_roles(cfg)]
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
    if run_builder(cfg).uses_reward_model(cfg) and code == 0 and summary["learner_reward_version"] == 0:
        print(f"cluster {run_id}: warning: the learner never received a learned reward (no labels came in time); "
              "this policy was trained on the exploration reward only", file=sys.stderr, flush=True)
    return code, summary


def train(config: TrainConfig, run_dir: str | Path | None = None, resume: bool = False, progress: bool = True,
          started: Callable[[], None] | None = None, run_id: str | None = None) -> dict[str, Any]:
    """Train as a local cluster as ``config`` says, then test; returns the run's summary
    (navistar.runners.hooks.run_summary: the serial placement's keys).

    ``run_id``: the run's Zenoh id (default: the folder's name). ``started`` is called once the router is up (an
    error before it leaves nothing running). Ctrl-C / SIGTERM stops the cluster (the learner checkpoints) and
    raises ``KeyboardInterrupt``. A run that failed (``exit_code``) or trained nothing is not tested; its
    summary's ``failure`` says why."""
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / time.strftime("navistar-%Y%m%d-%H%M%S")
    check_run_dir(config, run_dir, resume)
    code, status = launch(config, run_dir, run_id=run_id or run_dir.name.replace(" ", "-")[:64], resume=resume,
                          progress=progress, started=started)
    last = run_dir / "checkpoints" / "last.pt"
    if status["interrupted"]:
        raise KeyboardInterrupt(
            f"final checkpoint {last}; continue with `navistar train --resume --run-dir {run_dir}`, or evaluate it "
            f"with `navistar evaluate {last}`" if last.is_file() else
            f"before the learner wrote a checkpoint; nothing to resume in {run_dir}")  # never name a missing file
    summary = run_summary(config, run_dir, status, exit_code=code)
    if code != 0:
        summary["failure"] = f"the run failed (exit code {code}); see {run_dir / 'logs'}"
    elif status["updates"] <= 0 and not resume:
        summary["exit_code"] = 1
        summary["failure"] = (f"error: the run trained nothing (0 updates, {int(status['env_steps'])} env steps): "
                              f"no actor delivered experience; see {run_dir / 'logs'}")
    else:
        summary.update(final_test_summary(config, run_dir, progress))
    return summary
