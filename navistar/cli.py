"""The ``navistar`` command line."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from runtime.config import ConfigError, describe
from runtime.files import WriteError, check_writable

DESCRIPTION = """\
navistar: socially aware robot navigation with a spatio-temporal graph transformer,
SAC and preference learning, on an ORCA crowd simulator.

Commands:
  train      train SAC over the STAR encoder: a local cluster of actor processes, a
             replay service and a learner talking over Zenoh (or --serial: one process)
  evaluate   run a policy (ORCA baseline or a checkpoint) on the 500 test cases and
             print success/collision/timeout rates, navigation time, discomfort and
             the paper's social score F_SC
  render     write GIFs of a policy playing chosen test cases
  attention  draw the STAR encoder's attention maps at one step of an episode
  benchmark  the paper's Table I: methods x settings on the same test cases
  curves     learning curves (validation success and return vs env steps) of runs,
             the mean over seeds of a method with their range as a band
  config     list every configuration field with its default and meaning
  add-digest give a trusted checkpoint from before digests its sha256 digest
  replay, learner, actor, reward-model, teacher
             run one role of a distributed training run by hand (e.g. actors on
             another machine): navistar actor --connect tls/HOST:PORT --run-dir DIR
             --credentials FILE (the run's RUN_DIR/secrets/actor.<id>.json)
  label      label preference queries yourself: shows both segments (PNG [+ GIF] + text)
             and reads l/r/e/s: navistar label --connect tls/HOST:PORT --run-id RUN
             --credentials FILE

Run `navistar COMMAND --help` for a command's options.
"""


def _env_arguments(parser: argparse.ArgumentParser) -> None:
    from crowd_env.config import PRESETS

    group = parser.add_argument_group("scenario")
    group.add_argument("--preset", default="crowdnav", choices=sorted(PRESETS),
                       help="named scenario: crowdnav (5 humans, circle radius 4) or the paper's "
                            "open space (paper, paper-10h/15h/20h, paper-fov90/180/360); default crowdnav")
    group.add_argument("--scenario", choices=["circle_crossing", "square_crossing"], help="human placement")
    group.add_argument("--humans", type=int, help="number of humans")
    group.add_argument("--fov", type=float, help="robot field of view in degrees, in (0, 360]")
    group.add_argument("--env-config", metavar="FILE", help="environment config JSON (see `navistar config`)")
    group.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                       help="override an environment field, e.g. --set robot_visible=true (repeatable)")


def env_config_from_args(args: argparse.Namespace):
    from crowd_env.config import EnvConfig, preset

    cfg = EnvConfig.load(args.env_config) if args.env_config else preset(args.preset)
    changes = {}
    if args.scenario is not None:
        changes["scenario"] = args.scenario
    if args.humans is not None:
        changes["num_humans"] = args.humans
    if args.fov is not None:
        changes["fov_deg"] = args.fov
    if changes:
        cfg = type(cfg).from_dict({**cfg.to_dict(), **changes})
    return cfg.with_overrides(args.overrides)


def _policy_from_args(args: argparse.Namespace, env_cfg) -> tuple[Callable, str]:
    if getattr(args, "checkpoint", None):
        from learner.checkpoint import load_checkpoint
        from navistar.builders import load_policy

        policy, _ = load_policy(args.checkpoint)
        learner = load_checkpoint(args.checkpoint)["learner_config"]
        return policy, f"{learner.get('algorithm', 'sac').upper()} ({Path(args.checkpoint).name})"
    if args.policy == "orca":
        from crowd_env.orca_policy import OrcaPolicy

        return OrcaPolicy(env_cfg), "ORCA"
    if args.policy == "still":
        from crowd_env.orca_policy import StandStillPolicy

        return StandStillPolicy(env_cfg), "Stand still"
    raise ConfigError(f"--policy: unknown policy {args.policy!r} (available: orca, still, or give a CHECKPOINT)")


def _checkpoint_env(args: argparse.Namespace):
    """The checkpoint's environment, with the scenario flags the user gave applied on top."""
    from crowd_env.config import EnvConfig
    from learner.checkpoint import load_checkpoint

    path = Path(args.checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    cfg = EnvConfig.from_dict(load_checkpoint(path)["env_config"])
    changes = {k: v for k, v in (("scenario", args.scenario), ("num_humans", args.humans), ("fov_deg", args.fov))
               if v is not None}
    if changes:
        cfg = EnvConfig.from_dict({**cfg.to_dict(), **changes})
    return cfg.with_overrides(args.overrides)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from navistar.evaluation import evaluate_policy

    if args.json:  # before the work, not after it: a path that cannot hold the figures is refused now (exit 2)
        try:
            check_writable(args.json)
        except WriteError as err:
            raise ConfigError(f"--json: {err}") from None
    env_cfg = _checkpoint_env(args) if args.checkpoint else env_config_from_args(args)
    policy, name = _policy_from_args(args, env_cfg)
    result = evaluate_policy(policy, env_cfg, episodes=args.episodes, stream=args.stream,
                             num_envs=args.num_envs, progress=not args.no_progress, name=name,
                             fsc_reading=args.fsc_reading)
    print(result.table())
    if args.json:
        result.save_json(args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from crowd_env.cases import Case
    from navistar.evaluation import render_episodes

    env_cfg = _checkpoint_env(args) if args.checkpoint else env_config_from_args(args)
    policy, _ = _policy_from_args(args, env_cfg)
    cases = [Case(args.stream, i) for i in args.cases]
    for path in render_episodes(policy, env_cfg, cases, args.out):
        print(path)
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from navistar.training import TrainConfig

    train = TrainConfig.preset(args.preset) if args.preset else TrainConfig()
    config = train if args.section == "train" else train.env
    if args.json:
        print(config.to_json())
        return 0
    if args.section == "train":
        print("# training run (TrainConfig); override with navistar train --set KEY=VALUE or --config FILE")
    else:
        print("# environment (EnvConfig); override with --set KEY=VALUE or --env-config FILE")
    print(f"# the {args.preset} preset's values" if args.preset else
          "# every field's default (navistar train starts from the quick preset: navistar config --preset quick)")
    print("\n".join(describe(config)))
    return 0


def train_config_from_args(args: argparse.Namespace):
    from navistar.training import TrainConfig

    cfg = TrainConfig.load(args.config) if args.config else TrainConfig.preset(args.preset)
    if args.actors is not None:
        cfg = cfg.with_overrides([f"cluster.num_actors={args.actors}"])
    if args.minutes is not None:
        cfg = cfg.replace(time_budget_s=60.0 * args.minutes)
    return cfg.with_overrides(args.overrides)


def cmd_train(args: argparse.Namespace) -> int:
    import time

    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / time.strftime("navistar-%Y%m%d-%H%M%S")
    before = _FolderState(run_dir)
    started = False

    def now_started() -> None:
        nonlocal started
        started = True

    try:
        return _train(args, run_dir, now_started)
    except (ConfigError, WriteError, OSError) as err:
        if started:
            raise
        before.restore()  # nothing ran: the folder is left as it was (a new one is removed again)
        if isinstance(err, WriteError):  # refused at start, like any bad input: one line, exit 2
            raise ConfigError(str(err)) from None
        if not isinstance(err, (ConfigError, FileNotFoundError)):  # e.g. a folder that cannot be made
            raise ConfigError(f"--run-dir: cannot start a run in {str(run_dir)!r}: {err.strerror or err}") from None
        raise


class _FolderState:
    """What a run folder held before a command that may fail before anything ran: its entries, and config.json's
    bytes (a --resume may rewrite it). :meth:`restore` removes what was added and puts config.json back."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.existed = folder.exists()
        try:
            self.entries: set[str] | None = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
            config = folder / "config.json"
            self.config = config.read_bytes() if config.is_file() else None
        except OSError:  # a folder this process cannot read: it will not touch it either
            self.entries, self.config = None, None

    def restore(self) -> None:
        import contextlib
        import shutil

        if self.entries is None or (self.existed and not self.folder.is_dir()):
            return
        with contextlib.suppress(OSError):  # best effort: on a read-only disk nothing was written anyway
            if not self.existed:
                if self.folder.is_dir():
                    shutil.rmtree(self.folder)
                return
            for entry in self.folder.iterdir():
                if entry.name not in self.entries:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
            config = self.folder / "config.json"
            if self.config is not None and config.read_bytes() != self.config:
                from runtime.files import atomic_write

                atomic_write(config, lambda fh: fh.write(self.config))


def cmd_prepare(args: argparse.Namespace) -> int:
    from navistar.runners.cluster import prepare

    run_dir = Path(args.run_dir)
    cfg = train_config_from_args(args)
    if args.kubernetes and not (cfg.cluster.listen.startswith("tls/") and cfg.cluster.remote_actors > 0):
        raise ConfigError("--kubernetes: the actors' pods reach the head over the network, so the run needs "
                          "--set cluster.listen=tls/0.0.0.0:PORT and cluster.remote_actors > 0 "
                          f"(got listen={cfg.cluster.listen}, remote_actors={cfg.cluster.remote_actors})")
    if args.kubernetes and not cfg.cluster.listen.endswith(":7447"):
        print(f"navistar prepare: warning: deploy/k8s/navistar.yaml's Service and the actors' ROUTER use port 7447, "
              f"this run listens on {cfg.cluster.listen}: change the port there too", file=sys.stderr)
    written = prepare(cfg, run_dir)
    print(f"prepared {run_dir}: " + ", ".join(str(p.relative_to(run_dir)) for p in written))
    if len(written) > 1:
        print("the secrets/ files are passwords (mode 0600): give each machine only its own file")
    if args.kubernetes:
        from deploy.kubernetes import write_run_objects

        path = write_run_objects(run_dir, Path(args.kubernetes))
        print(f"Kubernetes: `kubectl apply -f {path}` (ConfigMap navistar-config, Secrets navistar-head and "
              f"navistar-actors), then `kubectl apply -f deploy/k8s/navistar.yaml` with the actors Job's "
              f"completions and parallelism set to {cfg.cluster.remote_actors}")
    return 0


def _resume_changes(cfg, args: argparse.Namespace, run_dir: Path):
    """--minutes / --actors given with --resume: honoured (said so, and saved in the run's config.json)."""
    changed = cfg
    if args.minutes is not None:
        changed = changed.replace(time_budget_s=60.0 * args.minutes)
        print(f"--resume: the run's total budget is now {args.minutes:g} min (wall time summed over resumes; "
              f"it was {'none' if cfg.time_budget_s is None else f'{cfg.time_budget_s / 60:g} min'})")
    if args.actors is not None:
        changed = changed.with_overrides([f"cluster.num_actors={args.actors}"])
        print(f"--resume: {args.actors} local actor processes (was {cfg.cluster.num_actors})")
    if changed != cfg:
        changed.save(run_dir / "config.json")  # every role of the resumed run reads it there
    return changed


def _run_id(args: argparse.Namespace, run_dir: Path) -> str:
    """The run's Zenoh id (--run-id, or the folder's name), checked before anything is written."""
    from protocol.keys import check_id

    run_id = args.run_id or run_dir.name.replace(" ", "-")[:64]
    try:
        return check_id("--run-id" if args.run_id else "--run-id (the run folder's name)", run_id)
    except ValueError as err:
        raise ConfigError(f"{err}{'' if args.run_id else '; pass --run-id'}") from None


def _train(args: argparse.Namespace, run_dir: Path, started: Callable[[], None]) -> int:
    """``navistar train``; ``started`` is called once the run's work begins (an error before it ran nothing)."""
    from navistar.training import TrainConfig

    last = run_dir / "checkpoints" / "last.pt"
    if args.resume:
        if not (run_dir / "config.json").is_file():
            raise ConfigError(f"--resume: {str(run_dir)!r} holds no run (no config.json); drop --resume to start one")
        if not last.is_file():
            raise ConfigError(f"--resume: {str(run_dir)!r} has no checkpoint yet (checkpoints/last.pt), so there is "
                              "nothing to continue; start a new run in another --run-dir")
        cfg = TrainConfig.load(run_dir / "config.json")
        if args.overrides or args.config:
            raise ConfigError("--resume: the run's saved config.json is used; --set/--config are not allowed")
    else:
        cfg = train_config_from_args(args)
        if (run_dir / "config.json").exists():
            raise ConfigError(f"--run-dir: {str(run_dir)!r} already holds a run; use --resume or a new folder")
    # Everything that can be refused is refused here, before a file is written or a process started.
    run_id = None if args.serial else _run_id(args, run_dir)
    if not args.serial:
        from navistar.runners.cluster import check_listen

        check_listen(cfg.cluster.listen)
    if args.resume:  # a damaged checkpoint, or another run's (a STAR one in an MLP run), continues nothing
        from navistar.runners.hooks import check_run_dir

        check_run_dir(cfg, run_dir, resume=True)
        cfg = _resume_changes(cfg, args, run_dir)
    if args.serial:
        import logging

        from navistar.runners.serial import train

        # One process: show our own milestones (reward-model versions, the PEBBLE switch), not libraries' chatter.
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
        logging.getLogger("navistar").setLevel(logging.INFO)
    else:
        from navistar.runners.cluster import train
    summary = train(cfg, run_dir, resume=args.resume, progress=not args.no_progress, started=started, run_id=run_id)
    if summary["failure"] is not None:
        print(f"navistar train: {summary['failure']}", file=sys.stderr)
        return summary["exit_code"]
    print(f"run folder: {summary['run_dir']}  checkpoint: {summary['checkpoint']}")
    return 0


# The protocol role (protocol/access.py) and the fixed id of each role command.
CLI_ROLES = {"replay": "replay", "learner": "learner", "actor": "actor", "reward-model": "reward", "teacher": "source"}
ROLE_IDS = {"replay": "replay-0", "learner": "learner-0", "reward-model": "reward-0"}


def _role_common(args: argparse.Namespace):
    from navistar.training import TrainConfig
    from protocol import Keys
    from runtime.session import client_config

    run_dir = Path(args.run_dir)
    cfg = TrainConfig.load(args.config or run_dir / "config.json")
    zcfg = client_config(args.connect)
    if zcfg.mode == "client":
        zcfg = zcfg.replace(connect_timeout_s=args.connect_timeout)
    credentials = args.credentials
    if credentials is None:  # a role started beside its run folder finds its own file there
        from deploy.credentials import credentials_path

        node_id = getattr(args, "id", None) or ROLE_IDS[args.command]
        default = credentials_path(run_dir, CLI_ROLES[args.command], node_id)
        credentials = default if default.exists() else None
    if credentials is not None:
        zcfg = zcfg.with_credentials(credentials)
    try:
        keys = Keys(args.run_id or run_dir.name)
    except ValueError as err:
        raise ConfigError(f"--run-id: {err}") from None
    return cfg, run_dir, keys, zcfg


def cmd_role(args: argparse.Namespace) -> int:
    import logging
    import os
    import traceback

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return _run_role(args)
    except KeyboardInterrupt:
        raise
    except (ConfigError, FileNotFoundError, WriteError) as err:  # one line, as main() would print it, then leave
        print(f"navistar {args.command}: error: {err}", file=sys.stderr, flush=True)
        logging.shutdown()
        os._exit(1 if isinstance(err, WriteError) else 2)
    except Exception as err:
        # An unexpected error must end the process: a Zenoh session left open would keep its threads, and the
        # role, alive (half-alive: no work, no exit). Print it, then leave without waiting for them.
        traceback.print_exc()
        print(f"navistar {args.command}: fatal: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        logging.shutdown()
        sys.stdout.flush()
        os._exit(1)


def _run_role(args: argparse.Namespace) -> int:
    """Hand each role its slice of the run config (roles never see the whole of it) and what the run's method
    builder makes for it (navistar.builders)."""
    from navistar.builders import run_builder
    from navistar.runners import roles

    cfg, run_dir, keys, zcfg = _role_common(args)
    method = run_builder(cfg)
    if args.command == "replay":
        from replay.main import run_replay

        return run_replay(roles.replay_config(cfg), run_dir / "replay",
                          (cfg.env.history_length, cfg.env.num_humans + 1), keys, zcfg)
    if args.command == "learner":
        from learner.main import run_learner
        from navistar.runners.hooks import Validation

        validation = Validation(cfg, run_dir)  # val/* go to the learner's TensorBoard writer, closed with it
        agent = method.make_agent(cfg.env, cfg.encoder, cfg.learner, cfg.seed)
        return run_learner(agent, lambda agent, node: method.make_cluster_worker(agent, node, cfg),
                           roles.learner_loop_config(cfg), run_dir, keys, zcfg, resume=args.resume,
                           reward=roles.reward_plan(cfg), torch_threads=cfg.cluster.learner_torch_threads,
                           hooks=(validation,))
    if args.command == "reward-model":
        from reward_model.main import run_reward_model

        return run_reward_model(cfg.reward, run_dir / "reward_model", cfg.env.num_humans + 1, cfg.env.time_step,
                                keys, zcfg)
    if args.command == "teacher":
        from reward_model.main import run_teacher

        return run_teacher(cfg.reward.teacher, keys, zcfg, source_id=args.id)
    from actors.main import actor_seed, run_actor

    index = int(args.id.rsplit("-", 1)[-1]) if args.id.rsplit("-", 1)[-1].isdigit() else 0
    seed = actor_seed(cfg.seed, index, int(os.environ.get("NAVISTAR_RESTARTS", "0")))
    policy = method.make_policy(cfg.env, cfg.encoder, cfg.learner, seed=seed)
    return run_actor(cfg.env, policy, roles.actor_config(cfg), keys, zcfg, args.id, seed,
                     wait_for=roles.actor_waits_for(cfg))


def cmd_label(args: argparse.Namespace) -> int:
    from protocol import Keys
    from reward_model.labeller import run_labeller
    from runtime.session import client_config

    zcfg = client_config(args.connect)
    if zcfg.mode == "client":
        zcfg = zcfg.replace(connect_timeout_s=args.connect_timeout)
    if args.credentials:
        zcfg = zcfg.with_credentials(args.credentials)
    if args.web:
        return _label_on_the_web(args, Keys(args.run_id), zcfg)
    accepted = run_labeller(Keys(args.run_id), zcfg, args.id, args.out, gif=args.gif,
                            find_run_s=args.connect_timeout)
    print(f"{accepted} labels stored")
    return 0


def _label_on_the_web(args: argparse.Namespace, keys, zcfg) -> int:
    """``navistar label --web``: serve the labelling page to the people of --labellers (reward_model/web.py)."""
    from reward_model.web import load_accounts, serve_web_labeller
    from runtime.node import Node

    host, _, port = args.web.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--web: {args.web!r} must be HOST:PORT, e.g. 127.0.0.1:8765")
    host = host.strip("[]")
    loopback = host in ("127.0.0.1", "localhost", "::1")
    if bool(args.tls_cert) != bool(args.tls_key):
        raise ConfigError("--tls-cert/--tls-key: give both (the page's certificate and its key) or neither")
    tls = (args.tls_cert, args.tls_key) if args.tls_cert else None
    if tls is None and not loopback:  # tokens and labels must not cross a network in clear text
        from deploy.credentials import web_certificate

        tls = tuple(str(p) for p in web_certificate(Path(args.out) / "tls", host))
        print(f"HTTPS with a self-signed certificate made in {Path(args.out) / 'tls'} (give your own with "
              "--tls-cert/--tls-key); browsers ask once to trust it")
    accounts_path = Path(args.accounts) if args.accounts else Path(args.out) / "labellers.json"
    try:
        accounts = load_accounts(accounts_path, args.labellers)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    if not 0 <= args.share <= 1:
        raise ConfigError(f"--share: must be in [0, 1], got {args.share}")
    env_cfg = None
    if args.run_config:
        from navistar.training import TrainConfig

        env_cfg = TrainConfig.load(args.run_config).env
    node = Node("source", args.id, keys, zcfg)
    scheme = "https" if tls else "http"
    shown = f"[{host}]" if ":" in host else host
    for name, token in accounts.items():
        print(f"{name}: {scheme}://{shown}:{port}/login?token={token}")
    print(f"accounts (tokens) in {accounts_path}; Ctrl-C stops", flush=True)
    try:
        accepted = serve_web_labeller(node, args.id, accounts, host, int(port), env_cfg, tls, args.share,
                                      find_run_s=args.connect_timeout)
    finally:
        node.close()
    print(f"{accepted} labels stored")
    return 0


def cmd_add_digest(args: argparse.Namespace) -> int:
    from learner.checkpoint import add_digest

    print(f"added a sha256 digest to {add_digest(args.checkpoint)}")
    return 0


def cmd_attention(args: argparse.Namespace) -> int:
    from navistar.attention import render_attention

    path = render_attention(args.checkpoint, case_index=args.case, step=args.step, out=args.out,
                            stream=args.stream)
    print(path)
    return 0


def _integer_at_least(minimum: int, message: str) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum`` (a bad value is argparse's one-line usage error, exit 2)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(message.format(value))
        return value
    return parse


_positive_int = _integer_at_least(1, "must be >= 1, got {}")
_case_index = _integer_at_least(0, "a case index is >= 0, got {}")


def _positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and value != float("inf")):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """The run config's arguments, shared by train and prepare."""
    parser.add_argument("--preset", default="quick",
                        help="training preset: quick (default; STAR encoder at CPU sizes, CrowdNav scenario, ~30 min "
                             "on 2 CPU cores; SAC on the learned reward: NaviSTAR), quick-mlp (the same with the MLP "
                             "encoder: the paper's ablation), quick-sarl / quick-cadrl (CrowdNav's value-network "
                             "baselines, handcrafted reward), quick-ppo (STAR+PPO; with --set encoder.kind=srnn "
                             "DSRNN's SRNN), paper-cpu (NaviSTAR on the paper's open space at quick's sizes, a "
                             "4-step history, the human-like teacher, 40k env steps), navistar (the paper: STAR at "
                             "official sizes, learned reward, paper scenario; wants a GPU learner) or default "
                             "(every field's default)")
    parser.add_argument("--config", metavar="FILE", help="training config JSON (e.g. a run's config.json)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field, e.g. --set env.num_humans=10 --set encoder.kind=star")
    parser.add_argument("--actors", type=int,
                        help="actors (cluster.num_actors): processes, or with --serial actors in this process")
    parser.add_argument("--minutes", type=float, help="wall-clock budget (time_budget_s = 60 x minutes)")


def build_parser() -> argparse.ArgumentParser:
    from navistar.metrics import DEFAULT_FSC_READING, FSC_READINGS
    from navistar.training import TRAIN_PRESETS

    parser = argparse.ArgumentParser(prog="navistar", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    tr = sub.add_parser(
        "train", help="train NaviSTAR (SAC + STAR encoder) on a local cluster or in one process",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train SAC over the observation encoder (STAR in every preset but quick-mlp).\n"
                    "By default this starts a local cluster: a Zenoh router in this process, one replay\n"
                    "service, one learner and --actors actor processes; Ctrl-C stops it cleanly with a\n"
                    "final checkpoint. --serial steps the same roles in this one process (same\n"
                    "config, same run folder). The run folder receives config.json,\n"
                    "checkpoints/, tb/ (TensorBoard), logs/ and test.json (final test evaluation).\n"
                    "The reward: the learned one by default (NaviSTAR: a preference reward model trained on\n"
                    "a scripted teacher's labels, two more processes); --set reward.kind=handcrafted trains\n"
                    "on the environment's reward (the ablation). See all fields: navistar config --preset quick.")
    tr.add_argument("--serial", action="store_true",
                    help="one process: the same roles over the in-process transport (no Zenoh, no child processes)")
    _add_config_arguments(tr)
    tr.add_argument("--run-dir", help="run folder (default runs/navistar-DATE-TIME)")
    tr.add_argument("--run-id", help="Zenoh run id (default: the run folder's name)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
    tr.add_argument("--no-progress", action="store_true", help="hide progress bars")
    tr.set_defaults(func=cmd_train)

    pp = sub.add_parser(
        "prepare", help="write a run folder's config.json and credentials without starting it (Kubernetes, Slurm)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Write RUN_DIR/config.json and, in a secured run (the default), RUN_DIR/secrets/: one\n"
                    "credentials file per member (the local roles, cluster.remote_actors remote actors\n"
                    "actor-remote-0..., cluster.remote_sources preference sources human-0...) and, when\n"
                    "cluster.listen is tls/HOST:PORT, the run's certificates. Nothing starts. An orchestrator\n"
                    "hands these files to its machines before they start (deploy/k8s/README.md); the head\n"
                    "then runs `navistar train --config RUN_DIR/config.json` and reuses the credentials.")
    _add_config_arguments(pp)
    pp.add_argument("--run-dir", required=True, help="the run folder to write (must not hold a run yet)")
    pp.add_argument("--kubernetes", metavar="FILE",
                    help="also write the run's ConfigMap and Secrets for deploy/k8s/navistar.yaml to FILE (JSON, "
                         "for kubectl apply -f; needs a tls/ cluster.listen and cluster.remote_actors > 0)")
    pp.set_defaults(func=cmd_prepare)

    for role, text in (("replay", "the replay service (stores transitions, serves sample batches)"),
                       ("learner", "the SAC learner (samples from replay, publishes policy weights)"),
                       ("actor", "an actor (steps environments, streams transitions)"),
                       ("reward-model", "the reward model (segments, preference queries, labels, reward weights)"),
                       ("teacher", "the scripted teacher (a preference source labelling by social ground truth)")):
        rp = sub.add_parser(role, help=f"run {text} of a distributed run",
                            description=f"Run {text}. It reads RUN_DIR/config.json (written by navistar train) "
                                        "and joins the run's Zenoh network at --connect.")
        rp.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh router endpoint: tls/10.0.0.5:7447 from another machine, tcp/127.0.0.1:PORT "
                             "on the router's own (repeatable)")
        rp.add_argument("--run-dir", required=True, help="the run folder (shared or copied config.json)")
        rp.add_argument("--config", help="config JSON if not RUN_DIR/config.json")
        rp.add_argument("--run-id", help="Zenoh run id (default: the run folder's name)")
        rp.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                        help="keep retrying to reach the router this long before giving up (default 60 s: a "
                             "worker may start before its router)")
        rp.add_argument("--credentials", metavar="FILE",
                        help="this role's credentials file from the run's secrets/ folder (user, password and "
                             "the run's TLS authority; secured runs, the default); default: "
                             "RUN_DIR/secrets/<role>.<id>.json when it exists")
        if role == "actor":
            rp.add_argument("--id", default="actor-0", help="actor id, unique within the run (default actor-0)")
        if role == "teacher":
            rp.add_argument("--id", default="teacher-0", help="source id recorded with its labels (default teacher-0)")
        if role == "learner":
            rp.add_argument("--resume", action="store_true", help="start from RUN_DIR/checkpoints/last.pt")
        rp.set_defaults(func=cmd_role)

    lb = sub.add_parser("label", help="label preference queries of a running reward model in the terminal",
                        description="Be a preference source: for each query, write both segments side by side "
                                    "to OUT/<query>.png, print its path and a summary, and read l (left better), "
                                    "r (right), e (equal), s (skip) or q (quit).")
    lb.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh router endpoint of the run, e.g. tls/10.0.0.5:7447 (repeatable)")
    lb.add_argument("--run-id", required=True, help="the run's Zenoh id (its run folder's name)")
    lb.add_argument("--id", default="human-0", help="source id recorded with your labels (default human-0)")
    lb.add_argument("--connect-timeout", type=float, default=60.0, metavar="S",
                    help="keep retrying to reach the run's router, and then to find its reward model, this long "
                         "(default 60 s)")
    lb.add_argument("--credentials", metavar="FILE",
                    help="your credentials file, RUN_DIR/secrets/source.<id>.json of the run (user, password, "
                         "the run's TLS authority)")
    lb.add_argument("--out", default="labels", help="folder for the pair images (default labels/)")
    lb.add_argument("--gif", action="store_true",
                    help="also write an animated GIF of each pair, both sides stepping in sync (~1 s per query)")
    lb.add_argument("--web", metavar="HOST:PORT",
                    help="serve a labelling page there instead (several people at once, each with a token; HTTPS "
                         "beyond loopback): navistar label --web 127.0.0.1:8765 --labellers alice bob ...")
    lb.add_argument("--labellers", nargs="*", default=[], metavar="NAME",
                    help="--web: people who may log in; a token is made for each new name")
    lb.add_argument("--accounts", metavar="FILE",
                    help="--web: the people's tokens, JSON name -> token (default OUT/labellers.json, mode 0600)")
    lb.add_argument("--tls-cert", metavar="PEM", help="--web: the page's HTTPS certificate (with --tls-key)")
    lb.add_argument("--tls-key", metavar="PEM", help="--web: its private key")
    lb.add_argument("--run-config", metavar="FILE",
                    help="--web: the run's config.json, for the robot's field of view and size in the clips")
    lb.add_argument("--share", type=float, default=0.2,
                    help="--web: share of the labelled queries shown to one more person, whose label is kept as "
                         "a second opinion (agreement between people; default 0.2)")
    lb.set_defaults(func=cmd_label)

    ev = sub.add_parser("evaluate", help="evaluate a policy on test cases and print the metrics table",
                        description="Run a policy on held-out cases (test cases by default, the same 500 "
                                    "for every run) and print the paper's metrics.")
    ev.add_argument("checkpoint", nargs="?", help="a training checkpoint (.pt) to evaluate instead of --policy")
    ev.add_argument("--policy", default="orca",
                    help="policy to evaluate: orca (the ORCA baseline) or still (a robot that never moves)")
    ev.add_argument("--fsc-reading", default=DEFAULT_FSC_READING, choices=FSC_READINGS,
                    help=f"reading of the paper's F_SC formula for social_score (default {DEFAULT_FSC_READING}: "
                         "the one that reproduces the paper's ORCA row; every reading is also reported as "
                         "social_score_<reading>; docs/metrics.md)")
    ev.add_argument("--episodes", type=_positive_int, default=500, help="number of cases (default 500)")
    ev.add_argument("--stream", default="test", choices=["test", "val"], help="case stream (default test)")
    ev.add_argument("--num-envs", type=_positive_int, default=16, help="environments stepped together (default 16)")
    ev.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    ev.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _env_arguments(ev)
    ev.set_defaults(func=cmd_evaluate)

    rd = sub.add_parser("render", help="write GIFs of a policy playing test cases",
                        description="Play chosen cases with a policy and save one GIF per case.")
    rd.add_argument("--policy", default="orca", help="policy: orca or still")
    rd.add_argument("--checkpoint", help="render a trained policy from this checkpoint instead")
    rd.add_argument("--cases", type=_case_index, nargs="+", default=[0], help="case indices (default 0)")
    rd.add_argument("--stream", default="test", choices=["test", "val", "train"], help="case stream")
    rd.add_argument("--out", default="renders", help="output folder (default renders/)")
    _env_arguments(rd)
    rd.set_defaults(func=cmd_render)

    at = sub.add_parser("attention", help="draw the STAR encoder's attention maps at one step of an episode",
                        description="Play a case with a trained STAR policy up to --step and save a PNG of the "
                                    "spatial, temporal, cross-modal and self-attention maps there.")
    at.add_argument("checkpoint", help="a training checkpoint whose encoder is STAR")
    at.add_argument("--case", type=int, default=0, help="case index (default 0)")
    at.add_argument("--stream", default="test", choices=["test", "val", "train"], help="case stream")
    at.add_argument("--step", type=int, default=10, help="episode step to inspect (default 10)")
    at.add_argument("--out", default="attention.png", help="output PNG (default attention.png)")
    at.set_defaults(func=cmd_attention)

    from navistar.table1 import BASELINES, SETTING_NAMES, TRAINABLE

    bm = sub.add_parser("benchmark", help="the paper's Table I: methods x settings on the test cases, beside the "
                                          "paper's values",
                        description="Evaluate ORCA and every trained run found under --runs (or trained here with "
                                    "--train) in the six settings of the paper's Table I (open space: FOV 90/180/360 "
                                    "with 10 humans; 10/15/20 humans at FOV 360) on the same test cases; write "
                                    "OUT/table1.csv, table1.md and table1.png with the paper's values beside ours. "
                                    "Resumable: cells already in table1.csv are kept. NaviSRNN is DSRNN's structural "
                                    "RNN under SAC and the learned reward; SRNN (DSRNN) and STAR+PPO are those "
                                    "encoders under PPO and the handcrafted reward; CADRL and SARL are CrowdNav's "
                                    "value networks (docs/baselines.md); the paper's RGL row is shown with the "
                                    "paper's values only (not implemented here).")
    bm.add_argument("--out", default="runs/benchmark", help="output folder (default runs/benchmark)")
    bm.add_argument("--settings", nargs="+", default=list(SETTING_NAMES), choices=SETTING_NAMES, metavar="SETTING",
                    help=f"which columns (default all: {' '.join(SETTING_NAMES)})")
    bm.add_argument("--runs", help="folder searched for trained runs (config.json + checkpoints/) in a setting")
    bm.add_argument("--baselines", nargs="*", default=["orca"], choices=list(BASELINES), metavar="METHOD",
                    help="methods evaluated in every chosen setting without training: orca (ORCA), still (the robot "
                         "that never moves: Table I's floor) (default orca; none: only the trained rows)")
    bm.add_argument("--train", nargs="+", default=[], choices=list(TRAINABLE), metavar="METHOD",
                    help=f"train these methods in every chosen setting and seed (a cell each, trained once: "
                         f"OUT/cells/METHOD-SETTING-seedS/run) ({', '.join(TRAINABLE)})")
    bm.add_argument("--minutes", type=_positive_float, default=30.0,
                    help="training budget per run, minutes (--train; default 30)")
    bm.add_argument("--preset", default="quick", help="training preset for --train (its env gets the setting's)")
    bm.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="training config override for --train (repeatable)")
    bm.add_argument("--seeds", nargs="+", type=_seed, default=[0], metavar="SEED",
                    help="training seeds (--train): one run per method, setting and seed; with two or more the "
                         "table gives the mean and a 95%% interval (default 0)")
    bm.add_argument("--serial", action="store_true",
                    help="train each run in one process (navistar train --serial) instead of a local cluster")
    bm.add_argument("--episodes", type=_positive_int, default=500, help="test cases per cell (default 500)")
    bm.add_argument("--num-envs", type=_positive_int, default=16, help="environments stepped together")
    bm.add_argument("--no-progress", action="store_true", help="no progress bars")
    where = bm.add_argument_group(
        "where the cells run",
        "A cell is a --baselines method (ORCA, the stand-still robot) in a setting, a --train method in a "
        "setting with one seed, or a --runs run; each has its folder OUT/cells/NAME (log, run folder, "
        "result). Cells with a result are never run again; failed, killed and new ones run on the next "
        "invocation. Every way of running merges into the same table.")
    where.add_argument("--workers", type=_integer_at_least(0, "must be >= 0, got {}"), default=1, metavar="N",
                       help="run N cells at a time on this machine, each in its own process (default 1; 0: one "
                            "after another in this process)")
    where.add_argument("--plan", action="store_true",
                       help="only write OUT/sweep.json and OUT/cells.txt (line i+1: cell i) for a Slurm array "
                            "(deploy/slurm/benchmark.sbatch) or a Kubernetes Indexed Job (deploy/k8s/benchmark.yaml)")
    where.add_argument("--kubernetes", metavar="FILE",
                       help="with --plan: also write the sweep's ConfigMap for deploy/k8s/benchmark.yaml to FILE")
    where.add_argument("--cell-index", type=_integer_at_least(0, "must be >= 0, got {}"), metavar="I",
                       help="run cell I of OUT's sweep (a Slurm array task, a Kubernetes completion index), then "
                            "merge the table; the other options come from the sweep")
    where.add_argument("--spec", metavar="FILE",
                       help="with --cell-index: the sweep spec to read instead of OUT/sweep.json (copied there if "
                            "OUT has none)")
    where.add_argument("--cell", metavar="NAME",
                       help="run the cell OUT/cells/NAME (what --workers starts in each worker process)")
    where.add_argument("--merge", action="store_true",
                       help="run no cell: merge the finished ones of OUT's sweep into the table and name the rest")
    bm.set_defaults(func=cmd_benchmark)

    cv = sub.add_parser("curves", help="learning curves of training runs: validation success (and return) against "
                                       "env steps, a line per method and setting (mean over seeds, range as a band)",
                        description="Read each run's curve.csv (validation every eval_interval env steps) and draw "
                                    "validation success and return against env steps. Runs that differ only in their "
                                    "seeds make one line: their mean, with their range as a band. A folder that is not "
                                    "a run is searched for runs (e.g. a benchmark's OUT/cells).")
    cv.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run folders (holding curve.csv), or folders of them")
    cv.add_argument("--out", default="curves.png", help="output PNG (default curves.png)")
    cv.add_argument("--title", default="", help="the figure's title (default: what the band is)")
    cv.set_defaults(func=cmd_curves)

    sp = sub.add_parser("spare", help="(started by the supervisor) a warm process that becomes a restarted role",
                        description="Import torch, TorchRL and the roles' code, then wait on stdin for the role "
                                    "to become: the supervisor keeps one ready (cluster.warm_spares) so that a "
                                    "killed role serves again in about a second instead of spending its imports.")
    sp.add_argument("--run-dir", required=True, help="the run folder (names the spare's run in ps)")
    sp.set_defaults(func=cmd_spare)

    ad = sub.add_parser("add-digest", help="give a trusted checkpoint written without a sha256 digest its digest",
                        description="Checkpoints carry a sha256 digest of their values and are refused without it "
                                    "(a damaged tensor would otherwise load silently). One written before digests "
                                    "existed, that you trust, gets its digest here, in place.")
    ad.add_argument("checkpoint", help="the checkpoint (.pt)")
    ad.set_defaults(func=cmd_add_digest)

    cf = sub.add_parser("config", help="list configuration fields, defaults and docs")
    cf.add_argument("--section", choices=["env", "train"], default="train",
                    help="train (the whole training run, default) or env (the environment alone)")
    cf.add_argument("--preset", choices=sorted(TRAIN_PRESETS),
                    help="the values of this training preset (navistar train's default is quick) instead of "
                         "every field's default")
    cf.add_argument("--json", action="store_true", help="print the values as JSON instead")
    cf.set_defaults(func=cmd_config)
    return parser


def _seed(text: str) -> int:
    return _integer_at_least(0, "a seed is >= 0, got {}")(text)


def cmd_benchmark(args: argparse.Namespace) -> int:
    from navistar import sweep
    from navistar.benchmark import run_benchmark

    out = Path(args.out)
    single = [name for name, given in (("--cell-index", args.cell_index is not None), ("--cell", args.cell),
                                       ("--merge", args.merge), ("--plan", args.plan)) if given]
    if len(single) > 1:
        raise ConfigError(f"{single[0]} and {single[1]}: choose one")
    if args.spec and args.cell_index is None:
        raise ConfigError("--spec: only with --cell-index")
    if args.kubernetes and not args.plan:
        raise ConfigError("--kubernetes: only with --plan")
    if args.cell_index is not None or args.cell:
        spec = sweep.load_spec(out, Path(args.spec) if args.spec else None)
        if args.cell:
            cell, label = sweep.cell_by_name(out, args.cell), "cell"
        else:
            cell, label = sweep.cell_by_index(spec, args.cell_index), f"cell {args.cell_index}"
        code = sweep.work_cell_logged(out, spec, cell, label)
        if args.cell_index is not None:  # an array's task: the table is whole when its last cell ends
            sweep.merge(out, spec, sweep.sweep_cells(spec), progress=False)
        return code
    if args.merge:
        spec = sweep.load_spec(out)
        rows = sweep.merge(out, spec, sweep.all_cells(spec), progress=not args.no_progress)
        print((out / "table1.md").read_text())
        return 0 if rows else 1
    if args.plan:
        spec = sweep.SweepSpec(settings=tuple(args.settings), baselines=tuple(args.baselines),
                               train=tuple(args.train), seeds=tuple(args.seeds),
                               minutes=args.minutes, preset=args.preset, overrides=tuple(args.overrides),
                               serial=args.serial, episodes=args.episodes, num_envs=args.num_envs)
        cells = sweep.plan(out, spec)
        for i, cell in enumerate(cells):
            print(f"{i:4d} {cell.name}")
        print(f"planned {len(cells)} cells in {out / 'sweep.json'} (index -> name: {out / 'cells.txt'}); run them "
              f"with `sbatch --array=0-{len(cells) - 1} deploy/slurm/benchmark.sbatch {out}`, a Kubernetes Indexed "
              f"Job of {len(cells)} completions (deploy/k8s/benchmark.yaml), or `navistar benchmark --out {out} "
              "--workers N` with the same options")
        if args.kubernetes:
            from deploy.kubernetes import write_sweep_objects

            path = write_sweep_objects((out / "sweep.json").read_text(), Path(args.kubernetes))
            print(f"Kubernetes: `kubectl apply -f {path}` (ConfigMap navistar-sweep), then deploy/k8s/benchmark.yaml "
                  f"with completions: {len(cells)}")
        return 0
    rows = run_benchmark(out, settings=args.settings, runs=Path(args.runs) if args.runs else None,
                         train=args.train, minutes=args.minutes, preset_name=args.preset, overrides=args.overrides,
                         episodes=args.episodes, num_envs=args.num_envs, progress=not args.no_progress,
                         seeds=args.seeds, workers=args.workers, serial=args.serial, baselines=args.baselines)
    print((out / "table1.md").read_text())
    failed = any((sweep.cell_dir(out, c) / "failed.json").exists() for c in sweep.all_cells(sweep.load_spec(out)))
    return 1 if failed or not rows else 0


def cmd_curves(args: argparse.Namespace) -> int:
    from navistar.curves import plot_curves

    lines = plot_curves(args.runs, args.out, title=args.title)
    for name, seeds in lines.items():
        print(f"  {name}: {seeds} run(s)")
    print(f"wrote {args.out} ({len(lines)} line(s))")
    return 0


def cmd_spare(args: argparse.Namespace) -> int:
    """A warm spare (deploy.supervisor.SparePool): import what every role needs, then wait for the one JSON line
    that says which role to become ({"argv": ..., "env": ..., "log": ...}); EOF: not needed, exit."""
    import time

    started = time.monotonic()
    import tensordict  # noqa: F401 - the seconds a restarted role would otherwise spend importing
    import torch  # noqa: F401
    import torchrl  # noqa: F401

    import actors.main  # noqa: F401
    import learner.main  # noqa: F401
    import replay.main  # noqa: F401
    import reward_model.server
    import reward_model.service  # noqa: F401

    print(f"spare {os.getpid()} ready (imports took {time.monotonic() - started:.1f} s)", flush=True)
    line = sys.stdin.readline()
    if not line:
        return 0
    order = json.loads(line)
    argv, env, log_path = order["argv"], order["env"], order["log"]
    prefix = [sys.executable, "-m", "navistar.cli"]
    if argv[:3] != prefix or not isinstance(env, dict) or not isinstance(log_path, str):
        print(f"navistar spare: error: not a role command line: {argv!r}", file=sys.stderr)
        return 2
    fd = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.environ.update({str(k): str(v) for k, v in env.items()})
    return main(argv[3:])


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except ConfigError as err:
        print(f"navistar {args.command}: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, FileExistsError, json.JSONDecodeError) as err:
        print(f"navistar {args.command}: error: {err}", file=sys.stderr)
        return 2
    except WriteError as err:  # disk full, read-only: one line, and what could not be written is named
        print(f"navistar {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:
        print(f"interrupted{f': {err}' if str(err) else ''}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
