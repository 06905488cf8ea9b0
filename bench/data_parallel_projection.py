"""Data-parallel SAC, projected before built: updates/s against replicas from measured update and all-reduce costs.

Usage: python bench/data_parallel_projection.py [--humans 5 10] [--updates 40] [--repeats 30]
                                                [--threshold 1.5] [--no-append]

A data-parallel learner of the same algorithm splits each update's batch B over k replicas: each computes the
gradients of its B/k transitions, the replicas average them (an all-reduce), and every replica takes the same
optimiser step. SAC's update has two gradient phases in order, so two all-reduces per update: the critic's
gradients (Q heads + encoder) before the critic step, then the actor's and the temperature's (the actor loss
reads the Q heads the critic step just changed). One update then costs

    t(k) = t_grad(B/k) + t_allreduce(k) + t_step

with t_grad the per-replica part (relabel, the critic's and the actor's forward + backward), t_step the part
every replica repeats whole (gradient clipping, the three fused Adam steps, the Polyak target updates, the stats
read-back) and t_allreduce the two buckets' ring all-reduce, 2(k-1)/k x bytes / bandwidth + 2(k-1) x latency.

What it measures, in one run on this machine (one torch thread, the learner's setting):

1. The update's split at B (the ``quick`` preset's 128) and at B/k for k = 2, 4, 8, eager, on one agent with
   the batch sizes taking turns update by update (``--updates`` of each, the median per section; the 25th
   percentile, a quieter core's figure, as a second projection); beside it the whole ``SacAgent.update`` at each
   size, as a check that the instrumented copy of the update (``timed_update``) times the same work.
2. A real gloo all-reduce between 2 processes on 127.0.0.1 (tcp:// rendezvous on a free port, the sockets on
   the loopback interface): the gradient's size as one flat bucket, as the two buckets the update needs and
   one message per parameter tensor, plus a one-float message (the per-message latency) and a few sizes for the
   bandwidth fit; median of ``--repeats``.
3. The projection for k = 1, 2, 4, 8 on two links: the loopback figures fitted to the ring model (optimistic:
   a memory copy, no NIC; what replicas on the cores of one machine would see at best) and a 10 Gb/s link with
   50 us per message (replicas on separate machines). Beside it, the other scheme: each replica keeps batch B
   (effective batch kB). That is a different algorithm (a larger batch per update), not the same updates faster.

The verdict: a gain at >= 4 replicas for the same algorithm means ``--threshold`` (1.5x) the updates/s of one
learner at k = 4. Every (humans, link, scheme, k) row is appended to docs/results/data_parallel_projection.csv
with the commit, the load average and the machine's reference (one thread on a 256x256 matmul chain,
``bench/results.py``) measured before and after in the same run.
"""

from __future__ import annotations

import argparse
import datetime
import os
import socket
import statistics
import sys
import time
from datetime import timedelta
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without reinstalling
sys.path.insert(0, str(ROOT / "bench"))

RESULTS = ROOT / "docs" / "results" / "data_parallel_projection.csv"
COLUMNS = ("date", "commit", "reference_gflops", "reference_after", "load_1min", "humans", "batch", "k",
           "replica_batch", "scheme", "link", "grad_ms", "step_ms", "comm_ms", "update_ms", "updates_per_s",
           "speedup_vs_1", "samples_per_s", "params", "critic_params", "actor_params", "latency_us",
           "bandwidth_gb_s", "allreduce_flat_ms", "allreduce_two_buckets_ms", "allreduce_per_param_ms",
           "whole_update_ms", "verdict")
REPLICAS = (1, 2, 4, 8)
# Sections of one update, in order; GRAD ones scale with the replica's batch, the rest every replica does whole.
GRAD_SECTIONS = ("prep", "critic_grad", "actor_grad")
STEP_SECTIONS = ("critic_step", "actor_step", "target", "stats")
SECTIONS = ("prep", "critic_grad", "critic_step", "actor_grad", "actor_step", "target", "stats")
REAL_LINK = ("10 Gb/s, 50 us", 10e9 / 8, 50e-6)  # (name, bytes/s, seconds per message)
LOOPBACK = "loopback (measured)"


# ----------------------------------------------------------------------------------------------- the model
def ring_allreduce_s(k: int, nbytes: float, bandwidth: float, latency: float) -> float:
    """Seconds of a ring all-reduce of ``nbytes`` over ``k`` replicas: 2(k-1) steps (reduce-scatter then
    all-gather), each moving nbytes/k and paying one message latency. One replica: nothing to reduce."""
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if k == 1:
        return 0.0
    return 2 * (k - 1) / k * nbytes / bandwidth + 2 * (k - 1) * latency


def fit_ring(small_s: float, sizes: list[tuple[float, float]]) -> tuple[float, float]:
    """(bandwidth bytes/s, latency s) of the ring model from 2-process measurements: at k = 2 it reads
    t = bytes / bandwidth + 2 latency, so the one-float message gives the latency (small_s / 2) and the
    least-squares slope of (t - 2 latency) against bytes over ``sizes`` [(bytes, seconds)] the bandwidth."""
    latency = small_s / 2
    num = sum(b * (t - 2 * latency) for b, t in sizes)
    den = sum(b * b for b, _ in sizes)
    if den <= 0 or num <= 0:
        raise ValueError(f"cannot fit a bandwidth to {sizes} with latency {latency}")
    return den / num, latency


def project(grad_s: dict[int, float], step_s: float, buckets: list[float], full_batch: int, bandwidth: float,
            latency: float, replicas=REPLICAS) -> list[dict]:
    """Projected update time per replica count, both schemes.

    ``grad_s``: measured per-replica seconds by batch size (must hold ``full_batch // k`` for every k, and
    ``full_batch``); ``step_s``: the part every replica repeats; ``buckets``: bytes of each all-reduce per update.
    ``same``: the same algorithm (B/k per replica); ``larger``: B per replica (effective batch kB)."""
    rows = []
    base = grad_s[full_batch] + step_s
    for scheme in ("same", "larger"):
        for k in replicas:
            per = full_batch // k if scheme == "same" else full_batch
            comm = sum(ring_allreduce_s(k, b, bandwidth, latency) for b in buckets)
            total = grad_s[per] + comm + step_s
            rows.append({"scheme": scheme, "k": k, "replica_batch": per, "grad_s": grad_s[per], "step_s": step_s,
                         "comm_s": comm, "update_s": total, "updates_per_s": 1 / total,
                         "speedup_vs_1": base / total, "samples_per_s": per * k / total})
    return rows


def verdict(rows: list[dict], threshold: float, at: int = 4) -> bool:
    """A gain at >= ``at`` replicas: the same algorithm reaches ``threshold`` x one learner's updates/s there."""
    return any(r["speedup_vs_1"] >= threshold for r in rows if r["scheme"] == "same" and r["k"] >= at)


# ------------------------------------------------------------------------------------------ the all-reduce
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _allreduce_worker(rank: int, world: int, port: int, cases: dict[str, list[tuple[int, ...]]], repeats: int,
                      queue) -> None:
    """One rank: for every case (a list of tensor shapes, all-reduced one after another) the seconds of each
    repeat, measured between barriers; rank 0 puts {case: [seconds]} on ``queue``."""
    import torch.distributed as dist

    torch.set_num_threads(1)  # first: a forked child runs torch's kernels inline, outside any thread pool
    os.environ["GLOO_SOCKET_IFNAME"] = "lo"  # gloo's sockets on the loopback interface, nothing else
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
                            timeout=timedelta(seconds=60))
    try:
        out = {}
        for name, shapes in cases.items():
            tensors = [torch.randn(s) for s in shapes]
            times = []
            for i in range(repeats + 3):  # 3 warm-up repeats
                dist.barrier()
                start = time.perf_counter()
                for t in tensors:
                    dist.all_reduce(t)
                if i >= 3:
                    times.append(time.perf_counter() - start)
            out[name] = times
        if rank == 0:
            queue.put(out)
        dist.barrier()
    finally:
        dist.destroy_process_group()


def measure_allreduce(cases: dict[str, list[tuple[int, ...]]], repeats: int = 30, world: int = 2,
                      timeout: float = 120.0) -> dict[str, float]:
    """Median seconds of each case's all-reduce(s) between ``world`` gloo processes on 127.0.0.1."""
    import multiprocessing as mp

    # fork where there is one: a spawned process spends seconds importing torch again (7 s on this loaded host)
    ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
    queue = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_allreduce_worker, args=(r, world, port, cases, repeats, queue), daemon=True)
             for r in range(world)]
    for p in procs:
        p.start()
    try:
        out = queue.get(timeout=timeout)
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    return {name: statistics.median(times) for name, times in out.items()}


# -------------------------------------------------------------------------------------------- the update
def timed_update(agent, batch) -> dict[str, float]:
    """``SacAgent.update`` (actor and targets every update, as the quick preset has them) with a clock between
    its sections; returns seconds per section (SECTIONS). A CPU update is synchronous, so the clock is exact."""
    from learner.batches import OBS_KEYS
    from learner.rewards import relabel

    cfg, clock = agent.config, time.perf_counter
    t0 = clock()
    reward = relabel(agent.reward_fn, batch, cfg.reward_scale).to(agent.device)
    batch = batch.to(agent.device)
    agent.encoder.train()
    nxt = batch.get("next")
    t1 = clock()
    loss_q, td_error, features = agent._critic_graph(
        tuple(batch.get(k) for k in OBS_KEYS), tuple(nxt.get(k) for k in OBS_KEYS), batch.get("action"),
        reward, nxt.get("done"), nxt.get("terminated"))
    for flat in agent._critic_flats:
        flat.zero_grad()
    loss_q.backward()
    t2 = clock()  # a data-parallel learner all-reduces the critic's gradients here
    stats = {"loss_qvalue": loss_q.detach(), "td_error": td_error,
             "grad_norm_critic": agent._clip_flat(agent._critic_flats)}
    agent.critic_optim.step()
    t3 = clock()
    loss_actor, log_prob = agent._actor_graph(features)
    agent._flat_actor.zero_grad()
    loss_actor.backward()
    loss_alpha = agent.loss.alpha_loss(log_prob.detach()).mean()
    agent.alpha_optim.zero_grad(set_to_none=True)
    loss_alpha.backward()
    t4 = clock()  # ... and the actor's and the temperature's here
    stats["grad_norm_actor"] = agent._clip_flat((agent._flat_actor,))
    agent.actor_optim.step()
    agent.alpha_optim.step()
    t5 = clock()
    agent.num_updates += 1
    agent._update_targets()
    t6 = clock()
    stats.update(loss_actor=loss_actor.detach(), loss_alpha=loss_alpha.detach(), alpha=agent.loss.log_alpha.exp(),
                 reward_mean=reward.mean())
    torch.stack([v.float().reshape(()) for v in stats.values()]).tolist()
    t7 = clock()
    marks = (t0, t1, t2, t3, t4, t5, t6, t7)
    return {name: marks[i + 1] - marks[i] for i, name in enumerate(SECTIONS)}


def quick_agent_and_replay(humans: int, batch: int):
    """(agent, sample(b)): the ``quick`` preset's SAC + STAR agent (eager) on its scene with ``humans`` humans,
    and uniform batches of any size from a replay a random actor filled (bench/learner_speed.py's way)."""
    from learner_speed import QUICK_STAR, FilledReplay, make_agent

    from learner import batch_from_message

    cfg = QUICK_STAR.env.replace(num_humans=humans)
    buffer = FilledReplay(cfg, 4096, batch)
    agent = make_agent(cfg, QUICK_STAR.encoder, batch, "eager")
    return agent, lambda b: batch_from_message(buffer.hub.sample(b))


def measure_split(humans: int, sizes: list[int], repeats: int) -> dict:
    """Median and 25th-percentile seconds per section, and median of the whole ``SacAgent.update``, at every batch
    size. The sizes take turns update by update (in a shuffled order each time), so a neighbour's load on this
    shared host falls on all of them alike."""
    import random

    agent, sample = quick_agent_and_replay(humans, max(sizes))
    for b in sizes:  # warm-up: allocator, first calls
        agent.update(sample(b))
        timed_update(agent, sample(b))
    sections = {b: {s: [] for s in SECTIONS} for b in sizes}
    whole = {b: [] for b in sizes}
    order, rng = list(sizes), random.Random(0)
    for _ in range(repeats):
        rng.shuffle(order)
        for b in order:
            for name, sec in timed_update(agent, sample(b)).items():
                sections[b][name].append(sec)
            batch = sample(b)
            start = time.perf_counter()
            agent.update(batch)
            whole[b].append(time.perf_counter() - start)

    def p25(v: list[float]) -> float:
        return statistics.quantiles(v, n=4, method="inclusive")[0]

    return {"agent": agent,
            "sections": {b: {s: statistics.median(v) for s, v in sections[b].items()} for b in sizes},
            "quiet": {b: {s: p25(v) for s, v in sections[b].items()} for b in sizes},
            "whole": {b: statistics.median(v) for b, v in whole.items()}}


def gradient_shapes(agent) -> tuple[list[tuple[int, ...]], list[tuple[int, ...]]]:
    """(critic's, actor's + temperature's) gradient shapes: what the two all-reduces of an update carry."""
    critic = [tuple(p.shape) for p in agent.critic_params if p.requires_grad]
    actor = [tuple(p.shape) for p in agent.actor_params if p.requires_grad] + [tuple(agent.loss.log_alpha.shape)]
    return critic, actor


def numel(shapes) -> int:
    n = 0
    for s in shapes:
        m = 1
        for d in s:
            m *= d
        n += m
    return n


# ------------------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--humans", type=int, nargs="+", default=[5, 10], help="humans per scene (5 and 10)")
    parser.add_argument("--updates", type=int, default=40,
                        help="timed updates per batch size, instrumented and whole each (default 40)")
    parser.add_argument("--repeats", type=int, default=30, help="repeats of every all-reduce (default 30)")
    parser.add_argument("--threshold", type=float, default=1.5,
                        help="the speed-up at k = 4 that counts as a gain (default 1.5)")
    parser.add_argument("--no-append", action="store_true", help="do not append to " + str(RESULTS.name))
    args = parser.parse_args(argv)

    import warnings

    from results import append_row, commit, reference_gflops

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    reference = reference_gflops()
    print(f"machine reference: {reference:.1f} GFLOP/s (1 thread, 256x256 matmul chain); load average "
          f"{os.getloadavg()}", flush=True)
    from navistar.training import TrainConfig

    full = TrainConfig.preset("quick").learner.batch_size
    sizes = sorted({full // k for k in REPLICAS}, reverse=True)
    splits = {}
    for humans in args.humans:
        splits[humans] = measure_split(humans, sizes, args.updates)
        sec = splits[humans]["sections"]
        print(f"\nupdate split, STAR quick, {humans} humans, eager, 1 thread (median ms of {args.updates} updates "
              "per size, sizes in turns; update(): the whole SacAgent.update, timed beside it):")
        print(f"  {'batch':>5} " + " ".join(f"{s:>11}" for s in SECTIONS) + f" {'grad':>7} {'step':>7} {'sum':>7}"
              f" {'update()':>8}")
        for b in sizes:
            grad, step = sum(sec[b][s] for s in GRAD_SECTIONS), sum(sec[b][s] for s in STEP_SECTIONS)
            print(f"  {b:>5} " + " ".join(f"{1e3 * sec[b][s]:>11.2f}" for s in SECTIONS)
                  + f" {1e3 * grad:>7.2f} {1e3 * step:>7.2f} {1e3 * (grad + step):>7.2f}"
                  f" {1e3 * splits[humans]['whole'][b]:>8.2f}", flush=True)

    agent = splits[args.humans[0]]["agent"]
    critic_shapes, actor_shapes = gradient_shapes(agent)
    n_critic, n_actor = numel(critic_shapes), numel(actor_shapes)
    n_total = n_critic + n_actor
    for humans in args.humans[1:]:  # the gradient's size does not depend on the scene (checked, not assumed)
        other = gradient_shapes(splits[humans]["agent"])
        if (numel(other[0]), numel(other[1])) != (n_critic, n_actor):
            print(f"  note: {humans} humans: {numel(other[0])} + {numel(other[1])} parameters")
    fit_sizes = [256, 4096, 65536, n_total, 4 * n_total]
    cases = {"one float": [(1,)], "flat bucket": [(n_total,)], "two buckets": [(n_critic,), (n_actor,)],
             "per parameter": critic_shapes + actor_shapes, **{f"fit {n}": [(n,)] for n in fit_sizes}}
    print(f"\ngradient: {n_total:,} parameters ({n_critic:,} critic: Q heads + encoder; {n_actor:,} actor + "
          f"temperature), {4 * n_total / 1e6:.2f} MB fp32, {len(critic_shapes) + len(actor_shapes)} tensors",
          flush=True)
    allreduce = measure_allreduce(cases, repeats=args.repeats)
    bandwidth, latency = fit_ring(allreduce["one float"], [(4.0 * n, allreduce[f"fit {n}"]) for n in fit_sizes])
    print(f"gloo all-reduce, 2 processes on 127.0.0.1, median of {args.repeats}: one float "
          f"{1e6 * allreduce['one float']:.0f} us; flat bucket {1e3 * allreduce['flat bucket']:.3f} ms; two buckets "
          f"{1e3 * allreduce['two buckets']:.3f} ms; per parameter {1e3 * allreduce['per parameter']:.3f} ms")
    print("  fit sizes: " + ", ".join(f"{4 * n / 1e6:.3g} MB {1e3 * allreduce[f'fit {n}']:.3f} ms" for n in fit_sizes))
    print(f"  ring model fitted to the loopback: latency {1e6 * latency:.0f} us per message, bandwidth "
          f"{bandwidth / 1e9:.2f} GB/s (optimistic: a memory copy between two processes, no NIC); model at k = 2: "
          f"two buckets {1e3 * sum(ring_allreduce_s(2, 4 * n, bandwidth, latency) for n in (n_critic, n_actor)):.3f}"
          f" ms, per parameter "
          f"{1e3 * sum(ring_allreduce_s(2, 4 * numel([s]), bandwidth, latency) for s in cases['per parameter']):.3f}"
          " ms")
    print(f"  real link assumed: {REAL_LINK[0]} ({REAL_LINK[1] / 1e9:.2f} GB/s)")

    after = reference_gflops()
    load_after = os.getloadavg()[0]
    links = [(LOOPBACK, bandwidth, latency), REAL_LINK]
    buckets = [4.0 * n_critic, 4.0 * n_actor]
    verdicts = {}
    date, sha = datetime.datetime.now().strftime("%Y-%m-%d %H:%M"), commit()
    for humans in args.humans:
        sec = splits[humans]["sections"]
        grad_s = {b: sum(sec[b][s] for s in GRAD_SECTIONS) for b in sizes}
        step_s = sum(sec[full][s] for s in STEP_SECTIONS)
        bound = grad_s[full] + step_s
        print(f"\nprojection, STAR quick, {humans} humans, B = {full}: t(k) = t_grad(B/k) + t_allreduce(k) + t_step "
              f"(t_step {1e3 * step_s:.2f} ms, measured at B; no communication at all would give at most "
              f"{bound / (grad_s[min(sizes)] + step_s):.2f}x at k = 8)")
        header = (f"  {'link':<20} {'scheme':<28} {'k':>2} {'B/rep':>5} {'grad ms':>8} {'comm ms':>8} {'step ms':>8} "
                  f"{'upd ms':>8} {'upd/s':>6} {'x k=1':>6} {'samples/s':>9}")
        print(header)
        quiet = splits[humans]["quiet"]
        quiet_grad = {b: sum(quiet[b][s] for s in GRAD_SECTIONS) for b in sizes}
        quiet_step = sum(quiet[full][s] for s in STEP_SECTIONS)
        for link, bw, lat in links:
            rows = project(grad_s, step_s, buckets, full, bw, lat)
            ok = verdict(rows, args.threshold)
            verdicts[(humans, link)] = ok
            alt = project(quiet_grad, quiet_step, buckets, full, bw, lat)
            print(f"  {link}: from the 25th percentiles instead of the medians, same algorithm: "
                  + ", ".join(f"k={r['k']} {r['speedup_vs_1']:.2f}x" for r in alt if r["scheme"] == "same"))
            for r in rows:
                scheme = "same (B/k each)" if r["scheme"] == "same" else "larger batch (kB: other alg.)"
                print(f"  {link:<20} {scheme:<28} {r['k']:>2} {r['replica_batch']:>5} {1e3 * r['grad_s']:>8.2f} "
                      f"{1e3 * r['comm_s']:>8.3f} {1e3 * r['step_s']:>8.2f} {1e3 * r['update_s']:>8.2f} "
                      f"{r['updates_per_s']:>6.1f} {r['speedup_vs_1']:>6.2f} {r['samples_per_s']:>9.0f}")
                row = {"date": date, "commit": sha, "reference_gflops": round(reference, 1),
                       "reference_after": round(after, 1), "load_1min": round(max(load, load_after), 2),
                       "humans": humans, "batch": full, "k": r["k"], "replica_batch": r["replica_batch"],
                       "scheme": r["scheme"], "link": link, "grad_ms": 1e3 * r["grad_s"], "step_ms": 1e3 * step_s,
                       "comm_ms": 1e3 * r["comm_s"], "update_ms": 1e3 * r["update_s"],
                       "updates_per_s": r["updates_per_s"], "speedup_vs_1": r["speedup_vs_1"],
                       "samples_per_s": r["samples_per_s"], "params": n_total, "critic_params": n_critic,
                       "actor_params": n_actor, "latency_us": 1e6 * lat, "bandwidth_gb_s": bw / 1e9,
                       "allreduce_flat_ms": 1e3 * allreduce["flat bucket"],
                       "allreduce_two_buckets_ms": 1e3 * allreduce["two buckets"],
                       "allreduce_per_param_ms": 1e3 * allreduce["per parameter"],
                       "whole_update_ms": 1e3 * splits[humans]["whole"][r["replica_batch"]],
                       "verdict": "gain" if ok else "no gain"}
                if not args.no_append:
                    append_row(RESULTS, COLUMNS, row)
    print(f"\nreference {reference:.1f} GFLOP/s before, {after:.1f} after; load average {load:.2f} before, "
          f"{load_after:.2f} after (2 cores)")
    for (humans, link), ok in verdicts.items():
        print(f"verdict, {humans} humans, {link}: {'GAIN' if ok else 'no gain'} at >= 4 replicas for the same "
              f"algorithm (threshold {args.threshold:g}x one learner's updates/s)")
    if not args.no_append:
        print(f"appended {len(verdicts) * 2 * len(REPLICAS)} rows to {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
