"""The ``navistar`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from navistar.config import ConfigError, describe

DESCRIPTION = """\
navistar: socially aware robot navigation with a spatio-temporal graph transformer,
SAC and preference learning, on an ORCA crowd simulator.

Commands:
  evaluate   run a policy (ORCA baseline or a checkpoint) on the 500 test cases and
             print success/collision/timeout rates, navigation time, discomfort and
             the paper's social score F_SC
  render     write GIFs of a policy playing chosen test cases
  config     list every configuration field with its default and meaning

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
    if args.policy == "orca":
        from crowd_env.orca_policy import OrcaPolicy

        return OrcaPolicy(env_cfg), "ORCA"
    raise ConfigError(f"--policy: unknown policy {args.policy!r} (available: orca)")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from navistar.evaluation import evaluate_policy

    env_cfg = env_config_from_args(args)
    policy, name = _policy_from_args(args, env_cfg)
    result = evaluate_policy(policy, env_cfg, episodes=args.episodes, stream=args.stream,
                             num_envs=args.num_envs, progress=not args.no_progress, name=name)
    print(result.table())
    if args.json:
        result.save_json(args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from crowd_env.cases import Case
    from navistar.evaluation import render_episodes

    env_cfg = env_config_from_args(args)
    policy, _ = _policy_from_args(args, env_cfg)
    cases = [Case(args.stream, i) for i in args.cases]
    for path in render_episodes(policy, env_cfg, cases, args.out):
        print(path)
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from crowd_env.config import EnvConfig

    if args.json:
        print(EnvConfig().to_json())
    else:
        print("# environment (EnvConfig); override with --set KEY=VALUE or --env-config FILE")
        print("\n".join(describe(EnvConfig)))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="navistar", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    ev = sub.add_parser("evaluate", help="evaluate a policy on test cases and print the metrics table",
                        description="Run a policy on held-out cases (test cases by default, the same 500 "
                                    "for every run) and print the paper's metrics.")
    ev.add_argument("--policy", default="orca", help="policy to evaluate: orca (the ORCA baseline)")
    ev.add_argument("--episodes", type=int, default=500, help="number of cases (default 500)")
    ev.add_argument("--stream", default="test", choices=["test", "val"], help="case stream (default test)")
    ev.add_argument("--num-envs", type=int, default=16, help="environments stepped together (default 16)")
    ev.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    ev.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _env_arguments(ev)
    ev.set_defaults(func=cmd_evaluate)

    rd = sub.add_parser("render", help="write GIFs of a policy playing test cases",
                        description="Play chosen cases with a policy and save one GIF per case.")
    rd.add_argument("--policy", default="orca", help="policy: orca")
    rd.add_argument("--cases", type=int, nargs="+", default=[0], help="case indices (default 0)")
    rd.add_argument("--stream", default="test", choices=["test", "val", "train"], help="case stream")
    rd.add_argument("--out", default="renders", help="output folder (default renders/)")
    _env_arguments(rd)
    rd.set_defaults(func=cmd_render)

    cf = sub.add_parser("config", help="list configuration fields, defaults and docs")
    cf.add_argument("--json", action="store_true", help="print the defaults as JSON instead")
    cf.set_defaults(func=cmd_config)
    return parser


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
    except (FileNotFoundError, json.JSONDecodeError) as err:
        print(f"navistar {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
