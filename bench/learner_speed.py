"""Learner throughput: SAC gradient updates per second per encoder, eager beside compiled, 1 beside 2 threads.

Usage: python bench/learner_speed.py [--only NAME ...] [--variants eager-1 compiled-1 eager-2 compiled-2]
                                     [--humans 5] [--rounds 3] [--seconds 4] [--profile] [--no-append]

Fills a replay store from an actor (random actions), then times ``SacAgent.update`` on uniformly sampled
batches (sampling included) for every row and variant, in one run and side by side: the variants of a row
take turns, ``--rounds`` times, and each reports its best round (the host is shared; its slow moments are not
the code's). A variant is ``PATH-THREADS``: ``eager`` is today's update path (``learner.compile=off``),
``compiled`` the same update with ``learner.compile=default`` (the critic's and the actor's halves of the update
each one ``torch.compile`` graph: encoder passes, heads, TorchRL's losses and their backward); THREADS is the
learner's torch threads. The machine's own reference (one thread on a 256x256 matmul chain,
``bench/results.py``) is measured before and after.

Rows: the ``quick`` preset's STAR (T=1, d_model 32, 2 heads, batch 128), the ``paper-cpu`` preset's (the same
at T=4: the temporal stage and 2*4*(N+1) fused tokens), STAR small (T=4) and paper, DSRNN's
structural RNN at T=4 and at the quick preset's T=1 / batch 128, the MLP (width 128) and the ``quick-mlp``
preset's MLP. ``--humans 10`` is the paper's scenario size.

``--profile`` adds per row: GFLOP per update (torch's FLOP counter), achieved GFLOP/s of each variant and its
share of the reference, operators per update (every ``aten::`` call the profiler records, nested included)
and the top operators by self time. For every compiled variant it prints the largest absolute difference to
the eager path in the critic loss and in every gradient on one batch (same maths: ~1e-6).

Every (row, variant) is appended to docs/results/learner_speed.csv with the reference figure and the commit.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without reinstalling
sys.path.insert(0, str(ROOT / "bench"))

from results import append_row, commit, reference_gflops  # noqa: E402

from actors.policy import NetworkPolicy  # noqa: E402
from actors.worker import ActorConfig, ActorWorker  # noqa: E402
from crowd_env.config import EnvConfig, preset  # noqa: E402
from learner import LearnerConfig, SacAgent, batch_from_message  # noqa: E402
from navistar.training import TrainConfig  # noqa: E402
from networks.config import EncoderConfig, MlpConfig  # noqa: E402
from replay.store import ReplayConfig, ReplayStore  # noqa: E402
from runtime.allocator import tune_allocator  # noqa: E402
from runtime.transport import InProcessHub  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "learner_speed.csv"
COLUMNS = ("date", "commit", "reference_gflops", "encoder", "humans", "T", "batch", "variant", "threads",
           "updates_per_s", "ms_per_update", "gflop_per_update", "achieved_gflops", "share_of_reference",
           "ops_per_update", "compile_s", "speedup_vs_eager_1", "max_loss_diff", "max_grad_diff")

QUICK_STAR = TrainConfig.preset("quick")
QUICK_MLP = TrainConfig.preset("quick-mlp")
PAPER_CPU = TrainConfig.preset("paper-cpu")  # the paper's claims at a CPU budget: quick's STAR at T=4
# name -> (encoder, observation window T or None for 4, batch or None for --batch)
CONFIGS: dict[str, tuple[EncoderConfig, int | None, int | None]] = {
    "STAR quick": (QUICK_STAR.encoder, QUICK_STAR.env.history_length, QUICK_STAR.learner.batch_size),
    "STAR paper-cpu": (PAPER_CPU.encoder, PAPER_CPU.env.history_length, PAPER_CPU.learner.batch_size),
    "STAR small": (EncoderConfig.small(), None, None),
    "STAR paper": (EncoderConfig.paper(), None, None),
    "SRNN (DSRNN)": (EncoderConfig(kind="srnn"), None, None),
    "SRNN quick": (EncoderConfig(kind="srnn"), QUICK_STAR.env.history_length, QUICK_STAR.learner.batch_size),
    "MLP (width 128)": (EncoderConfig(kind="mlp"), None, None),
    "MLP quick-mlp": (QUICK_MLP.encoder, QUICK_MLP.env.history_length, QUICK_MLP.learner.batch_size),
}
VARIANTS = ("eager-1", "compiled-1", "eager-2", "compiled-2")


class FilledReplay:
    """A replay store that a real actor filled with uniform random actions; ``sample()`` is a learner batch
    in the protocol's layout (what the learner gets in either placement), sampling cost included."""

    def __init__(self, env_cfg: EnvConfig, capacity: int, batch: int) -> None:
        store = ReplayStore(ReplayConfig(capacity=capacity, min_size_to_sample=1, samples_per_insert=0,
                                         memory_mapped=False))
        self.hub, self.batch = InProcessHub(store), batch
        actor = ActorWorker("bench", env_cfg, ActorConfig(num_envs=32, send_every=1, warmup_policy="random"),
                            NetworkPolicy(env_cfg, EncoderConfig(kind="mlp", mlp=MlpConfig(width=8)), (8,)), self.hub,
                            self.hub.weights_source(), seed=0)
        while store.inserts < capacity:
            actor.step()

    def sample(self):
        return batch_from_message(self.hub.sample(self.batch))


def fill_buffer(env_cfg: EnvConfig, capacity: int, batch: int) -> FilledReplay:
    return FilledReplay(env_cfg, capacity, batch)


def time_updates(agent: SacAgent, buffer, seconds: float) -> tuple[float, int]:
    """Updates per second over ``seconds`` (after one warm-up update)."""
    agent.update(buffer.sample())
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        agent.update(buffer.sample())
        n += 1
    return n / (time.perf_counter() - start), n


def parse_variant(variant: str) -> tuple[str, int]:
    path, _, threads = variant.partition("-")
    if path not in ("eager", "compiled") or not threads.isdigit() or int(threads) < 1:
        raise argparse.ArgumentTypeError(f"variant {variant!r}: expected eager-N or compiled-N (N threads >= 1)")
    return path, int(threads)


def make_agent(cfg: EnvConfig, enc_cfg: EncoderConfig, batch: int, path: str) -> SacAgent:
    torch.manual_seed(0)  # every variant of a row starts from the same weights
    return SacAgent(cfg, enc_cfg, LearnerConfig(batch_size=batch, device="cpu",
                                                compile="default" if path == "compiled" else "off"))


def update_flops(agent: SacAgent, batch) -> float:
    """FLOPs of one update (torch's counter: matmuls, convolutions, attention), on a copy of the agent."""
    from torch.utils.flop_counter import FlopCounterMode

    probe = copy.deepcopy(agent)
    with FlopCounterMode(display=False) as counter:
        probe.update(batch)
    return float(counter.get_total_flops())


def operator_profile(agent: SacAgent, buffer, updates: int = 5) -> tuple[float, list[tuple[str, float, float]]]:
    """(aten operators per update, [(operator, self ms per update, share of the time)] top 8 by self time)."""
    from torch.profiler import ProfilerActivity, profile

    batches = [buffer.sample() for _ in range(updates)]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for batch in batches:
            agent.update(batch)
    events = prof.key_averages()
    ops = sum(e.count for e in events if e.key.startswith("aten::")) / updates
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:8]
    return ops, [(e.key[:48], e.self_cpu_time_total / 1e3 / updates, e.self_cpu_time_total / total) for e in top]


def path_difference(eager: SacAgent, compiled: SacAgent, batch) -> tuple[float, float]:
    """Max |eager - compiled| of the critic loss and of every critic gradient (encoder + Q heads) on ``batch``,
    from equal weights (the compiled agent's are overwritten with the eager one's)."""
    compiled.load_state_dict(copy.deepcopy(eager.state_dict()))
    out = []
    for agent in (eager, compiled):
        torch.manual_seed(0)  # the same next actions (inductor draws with torch's generator: fallback_random)
        agent.encoder.train()
        nxt = batch.get("next")
        obs, next_obs = (tuple(td.get(k) for k in ("agents", "visible", "robot")) for td in (batch, nxt))
        loss, _, _ = agent._critic_graph(obs, next_obs, batch.get("action"), nxt.get("reward"), nxt.get("done"),
                                         nxt.get("terminated"))
        for flat in agent._critic_flats:  # every critic gradient is a view into these (learner.flat)
            flat.zero_grad()
        loss.backward()
        out.append((loss.detach(), [p.grad.clone() for p in agent.critic_params]))
        for flat in agent._critic_flats:
            flat.zero_grad()
    loss_diff = float((out[0][0] - out[1][0]).abs())
    grad_diff = max(float((a - b).abs().max()) for a, b in zip(out[0][1], out[1][1], strict=True))
    return loss_diff, grad_diff


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--only", action="append", choices=sorted(CONFIGS), help="time only these rows")
    parser.add_argument("--variants", nargs="+", type=parse_variant, default=[parse_variant(v) for v in VARIANTS],
                        metavar="PATH-THREADS", help=f"update variants (default: {' '.join(VARIANTS)})")
    parser.add_argument("--batch", type=int, default=256, help="update batch size where the row has none (256)")
    parser.add_argument("--humans", type=int, default=5, help="humans in the scene (5: CrowdNav; 10: the paper)")
    parser.add_argument("--rounds", type=int, default=3, help="turns each variant takes (best one reported)")
    parser.add_argument("--seconds", type=float, default=4.0, help="timing window per turn (default 4 s)")
    parser.add_argument("--profile", action="store_true",
                        help="FLOPs, achieved GFLOP/s, share of the reference, operators and top operators per row")
    parser.add_argument("--no-append", action="store_true", help="do not append to docs/results/learner_speed.csv")
    args = parser.parse_args(argv)
    tune_allocator()  # as the learner runs in either placement (runtime/allocator.py); NAVISTAR_MALLOC_DEFAULTS=1: not
    warnings.filterwarnings("ignore")
    # Compiled graphs draw their random numbers (SAC's sampled actions, dropout) from torch's generator, as eager
    # does, so the paths can be compared on one batch; its cost is a few small kernels per update.
    torch._inductor.config.fallback_random = True
    variants = [f"{p}-{t}" for p, t in args.variants]
    reference = reference_gflops()
    print(f"machine reference: {reference:.1f} GFLOP/s (1 thread, 256x256 matmul chain)", flush=True)
    env_cfg = preset("crowdnav").replace(num_humans=args.humans)
    rows = []
    for name, (enc_cfg, history, batch) in CONFIGS.items():
        if args.only and name not in args.only:
            continue
        batch = batch or args.batch
        cfg = env_cfg.replace(history_length=history or 4)
        buffer = fill_buffer(cfg, max(4096, 4 * batch), batch)
        agents: dict[str, SacAgent] = {}
        compile_s: dict[str, float] = {}
        for (path, threads), variant in zip(args.variants, variants, strict=True):
            torch.set_num_threads(threads)
            agents[variant] = make_agent(cfg, enc_cfg, batch, path)
            start = time.perf_counter()
            for _ in range(2):  # compiles happen here (and the allocator warms up)
                agents[variant].update(buffer.sample())
            compile_s[variant] = time.perf_counter() - start
            if agents[variant].compile_failures:  # it fell back to eager: its figures would not be compiled ones
                raise SystemExit(f"{name} {variant}: compile failed: {'; '.join(agents[variant].compile_failures)}")
            if path == "compiled":
                print(f"  {name} {variant}: compiled in {compile_s[variant]:.0f} s", flush=True)
        speeds: dict[str, list[float]] = {v: [] for v in variants}
        for _ in range(args.rounds):
            for (_path, threads), variant in zip(args.variants, variants, strict=True):
                torch.set_num_threads(threads)
                speeds[variant].append(time_updates(agents[variant], buffer, args.seconds)[0])
        best = {v: max(s) for v, s in speeds.items()}
        print(f"  {name}: " + ", ".join(f"{v} {best[v]:.1f} (median {statistics.median(speeds[v]):.1f})"
                                        for v in variants) + " updates/s", flush=True)
        flops = None
        diffs: dict[str, tuple[float, float]] = {}
        tops: dict[str, list] = {}
        ops_per: dict[str, float] = {}
        if args.profile:
            torch.set_num_threads(1)
            flops = update_flops(agents[variants[0]], buffer.sample())
            for (path, threads), variant in zip(args.variants, variants, strict=True):
                torch.set_num_threads(threads)
                if threads == 1:  # the profiler's own cost swamps a multi-threaded update on a shared host
                    ops_per[variant], tops[variant] = operator_profile(agents[variant], buffer)
                eager = next((agents[v] for (p, t), v in zip(args.variants, variants, strict=True)
                              if p == "eager" and t == threads), None)
                if path == "compiled" and eager is not None:
                    diffs[variant] = path_difference(eager, agents[variant], buffer.sample())
        base = best.get("eager-1")
        for (path, threads), variant in zip(args.variants, variants, strict=True):
            gflop = None if flops is None else flops / 1e9
            achieved = None if gflop is None else gflop * best[variant]
            row = {"date": datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), "commit": commit(),
                   "reference_gflops": round(reference, 1), "encoder": name, "humans": args.humans,
                   "T": cfg.history_length, "batch": batch, "variant": path, "threads": threads,
                   "updates_per_s": best[variant], "ms_per_update": 1e3 / best[variant],
                   "gflop_per_update": gflop if gflop is not None else "",
                   "achieved_gflops": achieved if achieved is not None else "",
                   "share_of_reference": achieved / reference if achieved is not None else "",
                   "ops_per_update": ops_per.get(variant, ""),
                   "compile_s": compile_s[variant] if path == "compiled" else "",
                   "speedup_vs_eager_1": best[variant] / base if base else "",
                   "max_loss_diff": diffs.get(variant, ("", ""))[0], "max_grad_diff": diffs.get(variant, ("", ""))[1]}
            rows.append(row)
            if not args.no_append:
                append_row(RESULTS, COLUMNS, row)
        for variant in tops:
            print(f"    top operators, {name} {variant} ({ops_per[variant]:,.0f} aten operators per update):")
            for key, ms, share in tops[variant]:
                print(f"      {key:<48} {ms:7.2f} ms/update {share:6.1%}")
        del agents
    after = reference_gflops()
    print(f"\nSAC learner speed: {args.humans} humans, heads {LearnerConfig().actor_hidden}/"
          f"{LearnerConfig().critic_hidden}; {args.rounds} turns of {args.seconds:g} s per variant, best shown; "
          f"reference {reference:.1f} GFLOP/s before, {after:.1f} after")
    header = (f"{'encoder':<16} {'T':>2} {'batch':>5} {'variant':<11} {'upd/s':>6} {'ms/upd':>7} {'vs eager-1':>10} "
              f"{'GFLOP/upd':>9} {'GFLOP/s':>7} {'of ref':>6} {'ops/upd':>8} {'compile s':>9} {'max|dL|':>8} "
              f"{'max|dG|':>8}")
    print(header)
    print("-" * len(header))

    def cell(value, fmt: str) -> str:
        return "-" if value in ("", None) else format(value, fmt)

    for r in rows:
        print(f"{r['encoder']:<16} {r['T']:>2} {r['batch']:>5} {r['variant'] + '-' + str(r['threads']):<11} "
              f"{r['updates_per_s']:>6.1f} {r['ms_per_update']:>7.1f} {cell(r['speedup_vs_eager_1'], '.2f'):>10} "
              f"{cell(r['gflop_per_update'], '.3f'):>9} {cell(r['achieved_gflops'], '.1f'):>7} "
              f"{cell(r['share_of_reference'], '.0%'):>6} {cell(r['ops_per_update'], ',.0f'):>8} "
              f"{cell(r['compile_s'], '.0f'):>9} {cell(r['max_loss_diff'], '.1e'):>8} "
              f"{cell(r['max_grad_diff'], '.1e'):>8}")
    if not args.no_append:
        print(f"\nappended {len(rows)} rows to {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
