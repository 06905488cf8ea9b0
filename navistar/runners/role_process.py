"""One role of a distributed run in its own process: ``navistar replay|learner|actor|reward-model|teacher``.

Each role gets its slice of the run config (:mod:`navistar.runners.roles`; roles never see the whole of it) and
what the run's method builder makes for it (:mod:`navistar.builders`), and joins the run's Zenoh network as a
client of its router. The cluster launcher starts these processes (:mod:`navistar.runners.cluster`); a person can
start one by hand on another machine. An error ends the process at once, in one line.
"""

from __future__ import annotations

import logging
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.config import ConfigError
from runtime.files import WriteError

if TYPE_CHECKING:
    from navistar.builders import MethodBuilder
    from navistar.training import TrainConfig
    from protocol import Keys
    from runtime.session import ZenohConfig

# The protocol role (protocol/access.py) and the fixed id of each role command.
CLI_ROLES = {"replay": "replay", "learner": "learner", "actor": "actor", "reward-model": "reward", "teacher": "source",
             "replica": "replica"}
ROLE_IDS = {"replay": "replay-0", "learner": "learner-0", "reward-model": "reward-0"}


@dataclass(frozen=True)
class RoleStart:
    """What the command line says of a role process."""

    command: str  # the role's command: replay, learner, actor, reward-model, teacher or replica
    run_dir: Path
    connect: Sequence[str] = ()  # the router's endpoints
    config: str | None = None  # the run config, if not RUN_DIR/config.json
    run_id: str | None = None  # the run's Zenoh id (default: the run folder's name)
    connect_timeout: float = 60.0
    credentials: str | None = None  # default: RUN_DIR/secrets/<role>.<id>.json when it exists
    node_id: str | None = None  # --id of an actor, a teacher or a replica (the others have a fixed one: ROLE_IDS)
    resume: bool = False  # the learner's --resume


def client_session(connect: Sequence[str], connect_timeout: float, credentials: str | Path | None) -> ZenohConfig:
    """The session of a member that joins a run from outside its router: a client of ``connect`` that keeps trying
    ``connect_timeout`` seconds, logged in with ``credentials`` (None: none)."""
    from runtime.session import client_config

    zcfg = client_config(connect)
    if zcfg.mode == "client":
        zcfg = zcfg.replace(connect_timeout_s=connect_timeout)
    if credentials is not None:
        zcfg = zcfg.with_credentials(credentials)
    return zcfg


def run_role_process(start: RoleStart) -> int:
    """Run the role until it ends; returns its exit code. An error ends the process here and now (``os._exit``):
    one line for a refusal (exit 2; 1 for a write that failed), a traceback for anything else (exit 1)."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return _run_role(start)
    except KeyboardInterrupt:
        raise
    except (ConfigError, FileNotFoundError, WriteError) as err:  # one line, as main() would print it, then leave
        print(f"navistar {start.command}: error: {err}", file=sys.stderr, flush=True)
        logging.shutdown()
        os._exit(1 if isinstance(err, WriteError) else 2)
    except Exception as err:
        # An unexpected error must end the process: a Zenoh session left open would keep its threads, and the
        # role, alive (half-alive: no work, no exit). Print it, then leave without waiting for them.
        traceback.print_exc()
        print(f"navistar {start.command}: fatal: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        logging.shutdown()
        sys.stdout.flush()
        os._exit(1)


def _role_common(start: RoleStart) -> tuple[TrainConfig, Keys, ZenohConfig]:
    """The run config, the run's keys and this role's session."""
    from navistar.training import TrainConfig
    from protocol import Keys

    cfg = TrainConfig.load(start.config or start.run_dir / "config.json")
    credentials: str | Path | None = start.credentials
    if credentials is None:  # a role started beside its run folder finds its own file there
        from deploy.credentials import credentials_path

        default = credentials_path(start.run_dir, CLI_ROLES[start.command], start.node_id or ROLE_IDS[start.command])
        credentials = default if default.exists() else None
    zcfg = client_session(start.connect, start.connect_timeout, credentials)
    try:
        keys = Keys(start.run_id or start.run_dir.name)
    except ValueError as err:
        raise ConfigError(f"--run-id: {err}") from None
    return cfg, keys, zcfg


def _run_role(start: RoleStart) -> int:
    from navistar.builders import run_builder

    cfg, keys, zcfg = _role_common(start)
    return _ROLE_MAINS[start.command](start, cfg, run_builder(cfg), keys, zcfg)


def _replay(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from navistar.runners import roles
    from replay.main import run_replay

    return run_replay(roles.replay_config(cfg), start.run_dir / "replay",
                      (cfg.env.history_length, cfg.env.num_humans + 1), keys, zcfg)


def _learner(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from learner.main import run_learner
    from navistar.runners import roles
    from navistar.runners.hooks import Validation

    validation = Validation(cfg, start.run_dir)  # val/* go to the learner's TensorBoard writer, closed with it
    agent = method.make_agent(cfg.env, cfg.encoder, cfg.learner, cfg.seed)
    return run_learner(agent, lambda agent, node: method.make_cluster_worker(agent, node, cfg),
                       roles.learner_loop_config(cfg), start.run_dir, keys, zcfg, resume=start.resume,
                       reward=roles.reward_plan(cfg), torch_threads=cfg.cluster.learner_torch_threads,
                       hooks=(validation,),
                       replica_timeout_s=cfg.cluster.replica_timeout_s if cfg.cluster.data_parallel else None)


def _replica(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from learner.replicas import run_replica

    if not cfg.cluster.data_parallel:
        raise ConfigError("navistar replica: this run shares no updates (cluster.learner_replicas and "
                          "cluster.remote_replicas are 0 in its config), so its learner would never use a replica")
    agent = method.make_agent(cfg.env, cfg.encoder, cfg.learner, cfg.seed)  # its weights come from the learner
    return run_replica(agent, keys, zcfg, str(start.node_id), timeout_s=cfg.cluster.replica_timeout_s,
                       torch_threads=cfg.cluster.learner_torch_threads)


def _reward_model(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from reward_model.main import run_reward_model

    return run_reward_model(cfg.reward, start.run_dir / "reward_model", cfg.env.num_humans + 1, cfg.env.time_step,
                            keys, zcfg)


def _teacher(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from reward_model.main import run_teacher

    return run_teacher(cfg.reward.teacher, keys, zcfg, source_id=start.node_id)


def _actor(start: RoleStart, cfg: TrainConfig, method: MethodBuilder, keys: Keys, zcfg: ZenohConfig) -> int:
    from actors.main import actor_seed, run_actor
    from navistar.runners import roles

    actor_id = str(start.node_id)
    index = int(actor_id.rsplit("-", 1)[-1]) if actor_id.rsplit("-", 1)[-1].isdigit() else 0
    seed = actor_seed(cfg.seed, index, int(os.environ.get("NAVISTAR_RESTARTS", "0")))
    policy = method.make_policy(cfg.env, cfg.encoder, cfg.learner, seed=seed)
    return run_actor(cfg.env, policy, roles.actor_config(cfg), keys, zcfg, actor_id, seed,
                     wait_for=roles.actor_waits_for(cfg))


_ROLE_MAINS: dict[str, Callable[[RoleStart, TrainConfig, MethodBuilder, Keys, ZenohConfig], int]] = {
    "replay": _replay, "learner": _learner, "reward-model": _reward_model, "teacher": _teacher, "actor": _actor,
    "replica": _replica}
