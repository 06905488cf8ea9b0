"""The ``navistar`` command line: it only parses and dispatches.

:func:`build_parser` adds each command's parser (one ``_add_<command>_parser`` each); each command's ``cmd_*``
function turns the parsed arguments into one call of the library code that does the work: training and preparing
runs (navistar/runners/start.py), a role process (navistar/runners/role_process.py), a warm spare
(navistar/runners/spare.py), labelling (navistar/labelling.py), evaluating and rendering (navistar/policies.py),
Table I (navistar/benchmark.py), the learning curves (navistar/curves.py). :func:`main` turns a refused input into
one line and exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.config import ConfigError
from runtime.files import WriteError

if TYPE_CHECKING:
    from navistar.policies import Scenario
    from navistar.runners.start import RunChoices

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
  export-policy
             write a checkpoint's acting weights alone (a released policy, about
             an eighth of the size): it evaluates and renders, it cannot resume training
  replay, learner, actor, reward-model, teacher
             run one role of a distributed training run by hand (e.g. actors on
             another machine): navistar actor --connect tls/HOST:PORT --run-dir DIR
             --credentials FILE (the run's RUN_DIR/secrets/actor.<id>.json)
  label      label preference queries yourself: shows both segments (PNG [+ GIF] + text)
             and reads l/r/e/s: navistar label --connect tls/HOST:PORT --run-id RUN
             --credentials FILE

Run `navistar COMMAND --help` for a command's options.
"""


# ------------------------------------------------------------------------------------------------ the commands
def cmd_train(args: argparse.Namespace) -> int:
    from navistar.runners.start import train_command

    return train_command(_run_choices(args), args.run_dir, run_id=args.run_id, resume=args.resume,
                         serial=args.serial, progress=not args.no_progress)


def cmd_prepare(args: argparse.Namespace) -> int:
    from navistar.runners.start import prepare_command

    return prepare_command(_run_choices(args), Path(args.run_dir), kubernetes=args.kubernetes)


def _run_choices(args: argparse.Namespace) -> RunChoices:
    """The run config's arguments (_add_config_arguments) of train and prepare."""
    from navistar.runners.start import RunChoices

    return RunChoices(preset=args.preset, config=args.config, overrides=args.overrides, actors=args.actors,
                      minutes=args.minutes)


def cmd_role(args: argparse.Namespace) -> int:
    """replay, learner, actor, reward-model and teacher: one role of a distributed run."""
    from navistar.runners.role_process import RoleStart, run_role_process

    return run_role_process(RoleStart(
        command=args.command, run_dir=Path(args.run_dir), connect=args.connect, config=args.config,
        run_id=args.run_id, connect_timeout=args.connect_timeout, credentials=args.credentials,
        node_id=getattr(args, "id", None), resume=getattr(args, "resume", False)))


def cmd_label(args: argparse.Namespace) -> int:
    from navistar import labelling
    from navistar.runners.role_process import client_session

    zcfg = client_session(args.connect, args.connect_timeout, args.credentials or None)
    if args.web:
        return labelling.label_on_the_web(
            args.run_id, zcfg, args.id, args.web, args.out, labellers=args.labellers, accounts=args.accounts,
            tls_cert=args.tls_cert, tls_key=args.tls_key, run_config=args.run_config, share=args.share,
            find_run_s=args.connect_timeout)
    return labelling.label_in_terminal(args.run_id, zcfg, args.id, args.out, gif=args.gif,
                                       find_run_s=args.connect_timeout)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from navistar.policies import evaluate_command

    return evaluate_command(_scenario(args), args.policy, args.checkpoint, episodes=args.episodes,
                            stream=args.stream, num_envs=args.num_envs, progress=not args.no_progress,
                            fsc_reading=args.fsc_reading, json_path=args.json)


def cmd_render(args: argparse.Namespace) -> int:
    from navistar.policies import render_command

    return render_command(_scenario(args), args.policy, args.checkpoint, cases=args.cases, stream=args.stream,
                          out=args.out)


def _scenario(args: argparse.Namespace) -> Scenario:
    """The scenario arguments (_env_arguments) of evaluate and render."""
    from navistar.policies import Scenario

    return Scenario(preset=args.preset, env_config=args.env_config, scenario=args.scenario, humans=args.humans,
                    fov=args.fov, overrides=args.overrides)


def cmd_attention(args: argparse.Namespace) -> int:
    from navistar.attention import render_attention

    path = render_attention(args.checkpoint, case_index=args.case, step=args.step, out=args.out,
                            stream=args.stream)
    print(path)
    return 0


def cmd_benchmark(args: argparse.Namespace) -> int:
    from navistar import benchmark

    out = Path(args.out)
    benchmark.check_modes(cell_index=args.cell_index, cell=args.cell, merge_only=args.merge, plan_only=args.plan,
                          spec=args.spec, kubernetes=args.kubernetes)
    if args.cell_index is not None or args.cell:
        return benchmark.work_one_cell(out, index=args.cell_index, name=args.cell, spec_path=args.spec)
    if args.merge:
        return benchmark.merge_table(out, progress=not args.no_progress)
    if "none" in args.baselines and len(args.baselines) > 1:
        print("navistar benchmark: --baselines none cannot be combined with methods "
              f"(got {' '.join(args.baselines)})", file=sys.stderr)
        return 2
    baselines = [b for b in args.baselines if b != "none"]
    sweep = dict(settings=args.settings, baselines=baselines, train=args.train, seeds=args.seeds,
                 minutes=args.minutes, preset_name=args.preset, overrides=args.overrides, serial=args.serial,
                 episodes=args.episodes, num_envs=args.num_envs)
    if args.plan:
        return benchmark.plan_sweep(out, kubernetes=args.kubernetes, **sweep)
    return benchmark.run_and_report(out, runs=Path(args.runs) if args.runs else None, workers=args.workers,
                                    progress=not args.no_progress, **sweep)


def cmd_curves(args: argparse.Namespace) -> int:
    from navistar.curves import plot_curves

    lines = plot_curves(args.runs, args.out, title=args.title)
    for name, seeds in lines.items():
        print(f"  {name}: {seeds} run(s)")
    print(f"wrote {args.out} ({len(lines)} line(s))")
    return 0


def cmd_spare(args: argparse.Namespace) -> int:
    from navistar.runners.spare import wait_for_role

    role_argv = wait_for_role()  # None: not needed
    return 0 if role_argv is None else main(role_argv)


def cmd_add_digest(args: argparse.Namespace) -> int:
    from learner.checkpoint import add_digest

    print(f"added a sha256 digest to {add_digest(args.checkpoint)}")
    return 0


def cmd_export_policy(args: argparse.Namespace) -> int:
    from navistar.policies import export_policy

    out, size, source_size = export_policy(args.checkpoint, args.out)
    print(f"released policy {out} ({size / 1e6:.2f} MB; the checkpoint: {source_size / 1e6:.2f} MB)")
    return 0


def cmd_config(args: argparse.Namespace) -> int:
    from navistar.training import config_listing

    print(config_listing(args.section, args.preset, as_json=args.json))
    return 0


# ------------------------------------------------------------------------------------------------ the parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="navistar", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_train_parser, _add_prepare_parser, _add_role_parsers, _add_label_parser, _add_evaluate_parser,
                _add_render_parser, _add_attention_parser, _add_benchmark_parser, _add_curves_parser,
                _add_spare_parser, _add_add_digest_parser, _add_export_policy_parser, _add_config_parser):
        add(sub)
    return parser


def _add_train_parser(sub: argparse._SubParsersAction) -> None:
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


def _add_prepare_parser(sub: argparse._SubParsersAction) -> None:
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


def _add_role_parsers(sub: argparse._SubParsersAction) -> None:
    """replay, learner, actor, reward-model, teacher, replica: one parser each, the same options."""
    for role, text in (("replay", "the replay service (stores transitions, serves sample batches)"),
                       ("learner", "the SAC learner (samples from replay, publishes policy weights)"),
                       ("actor", "an actor (steps environments, streams transitions)"),
                       ("reward-model", "the reward model (segments, preference queries, labels, reward weights)"),
                       ("teacher", "the scripted teacher (a preference source labelling by social ground truth)"),
                       ("replica", "a data-parallel SAC replica (takes a share of each update, learner/replicas.py)")):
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
        if role == "replica":
            rp.add_argument("--id", default="replica-remote-0",
                            help="replica id, unique within the run (default replica-remote-0: the first of the "
                                 "cluster.remote_replicas credentials made for other machines)")
        if role == "learner":
            rp.add_argument("--resume", action="store_true", help="start from RUN_DIR/checkpoints/last.pt")
        rp.set_defaults(func=cmd_role)


def _add_label_parser(sub: argparse._SubParsersAction) -> None:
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


def _add_evaluate_parser(sub: argparse._SubParsersAction) -> None:
    from navistar.metrics import DEFAULT_FSC_READING, FSC_READINGS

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


def _add_render_parser(sub: argparse._SubParsersAction) -> None:
    rd = sub.add_parser("render", help="write GIFs of a policy playing test cases",
                        description="Play chosen cases with a policy and save one GIF per case.")
    rd.add_argument("--policy", default="orca", help="policy: orca or still")
    rd.add_argument("--checkpoint", help="render a trained policy from this checkpoint instead")
    rd.add_argument("--cases", type=_case_index, nargs="+", default=[0], help="case indices (default 0)")
    rd.add_argument("--stream", default="test", choices=["test", "val", "train"], help="case stream")
    rd.add_argument("--out", default="renders", help="output folder (default renders/)")
    _env_arguments(rd)
    rd.set_defaults(func=cmd_render)


def _add_attention_parser(sub: argparse._SubParsersAction) -> None:
    at = sub.add_parser("attention", help="draw the STAR encoder's attention maps at one step of an episode",
                        description="Play a case with a trained STAR policy up to --step and save a PNG of the "
                                    "spatial, temporal, cross-modal and self-attention maps there.")
    at.add_argument("checkpoint", help="a training checkpoint whose encoder is STAR")
    at.add_argument("--case", type=int, default=0, help="case index (default 0)")
    at.add_argument("--stream", default="test", choices=["test", "val", "train"], help="case stream")
    at.add_argument("--step", type=int, default=10, help="episode step to inspect (default 10)")
    at.add_argument("--out", default="attention.png", help="output PNG (default attention.png)")
    at.set_defaults(func=cmd_attention)


def _add_benchmark_parser(sub: argparse._SubParsersAction) -> None:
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
    bm.add_argument("--baselines", nargs="*", default=["orca"], choices=[*BASELINES, "none"], metavar="METHOD",
                    help="methods evaluated in every chosen setting without training: orca (ORCA), still (the robot "
                         "that never moves: Table I's floor) (default orca; 'none', or the flag with no method: "
                         "only the trained rows)")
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
    _add_benchmark_placement_arguments(bm)
    bm.set_defaults(func=cmd_benchmark)


def _add_benchmark_placement_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_argument_group(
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


def _add_curves_parser(sub: argparse._SubParsersAction) -> None:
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


def _add_spare_parser(sub: argparse._SubParsersAction) -> None:
    sp = sub.add_parser("spare", help="(started by the supervisor) a warm process that becomes a restarted role",
                        description="Import torch, TorchRL and the roles' code, then wait on stdin for the role "
                                    "to become: the supervisor keeps one ready (cluster.warm_spares) so that a "
                                    "killed role serves again in about a second instead of spending its imports.")
    sp.add_argument("--run-dir", required=True, help="the run folder (names the spare's run in ps)")
    sp.set_defaults(func=cmd_spare)


def _add_add_digest_parser(sub: argparse._SubParsersAction) -> None:
    ad = sub.add_parser("add-digest", help="give a trusted checkpoint written without a sha256 digest its digest",
                        description="Checkpoints carry a sha256 digest of their values and are refused without it "
                                    "(a damaged tensor would otherwise load silently). One written before digests "
                                    "existed, that you trust, gets its digest here, in place.")
    ad.add_argument("checkpoint", help="the checkpoint (.pt)")
    ad.set_defaults(func=cmd_add_digest)


def _add_export_policy_parser(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("export-policy", help="write a checkpoint's acting weights alone (a released policy)",
                        description="Write the configs and only the weights a policy acts with (encoder and actor "
                                    "head; CADRL/SARL: the value network) from a training checkpoint: no critic, "
                                    "targets or optimiser state (STAR quick: 0.55 of 4.26 MB). `navistar evaluate`, "
                                    "`render`, `attention` and `benchmark --runs` read it like a checkpoint; a run "
                                    "cannot resume from it.")
    ex.add_argument("checkpoint", help="the training checkpoint (.pt), e.g. RUN_DIR/checkpoints/best.pt")
    ex.add_argument("out", help="the released policy's file (.pt); refused if it exists")
    ex.set_defaults(func=cmd_export_policy)


def _add_config_parser(sub: argparse._SubParsersAction) -> None:
    from navistar.training import TRAIN_PRESETS

    cf = sub.add_parser("config", help="list configuration fields, defaults and docs")
    cf.add_argument("--section", choices=["env", "train"], default="train",
                    help="train (the whole training run, default) or env (the environment alone)")
    cf.add_argument("--preset", choices=sorted(TRAIN_PRESETS),
                    help="the values of this training preset (navistar train's default is quick) instead of "
                         "every field's default")
    cf.add_argument("--json", action="store_true", help="print the values as JSON instead")
    cf.set_defaults(func=cmd_config)


# ------------------------------------------------------------------------------------------------ argument types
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


def _seed(text: str) -> int:
    return _integer_at_least(0, "a seed is >= 0, got {}")(text)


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
