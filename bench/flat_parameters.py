"""Flat parameter groups against one optimiser/clip/Polyak operator per tensor: SAC updates per CPU-second.

    python bench/flat_parameters.py [--humans 5] [--path eager|compiled] [--rounds 10] [--seconds 3]

Two STAR quick agents from the same weights in one process: ``flat`` is ``SacAgent.update`` as it is
(learner.flat: one Adam step, clip, zeroing and Polyak lerp per parameter group), ``per-tensor`` the same update
with the parameters un-flattened and stepped per tensor (Adam per tensor, torch's ``clip_grad_norm_``, TorchRL's
``SoftUpdate``: ``PerTensorUpdate`` of tests/test_flat_parameters.py, the reference that test holds the flat update
equal to). They take turns of ``--seconds``; each turn counts updates per CPU-second of this thread (on a shared
host a turn's wall time depends on the neighbours, its CPU time much less), and the figure is the median of the
turn-by-turn ratios. ``--path compiled`` compiles both agents' critic and actor halves (``learner.compile``).
The machine's reference is measured before and after; a row per run goes to docs/results/flat_parameters.csv.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from learner_speed import CONFIGS, QUICK_STAR, fill_buffer, make_agent  # noqa: E402
from results import append_row, commit, reference_gflops  # noqa: E402

from learner.rewards import relabel  # noqa: E402
from tests.test_flat_parameters import PerTensorUpdate  # noqa: E402

RESULTS = ROOT / "docs" / "results" / "flat_parameters.csv"
COLUMNS = ("date", "commit", "reference_before", "reference_after", "load_before", "load_after", "humans", "path",
           "rounds", "per_tensor_median", "flat_median", "median_paired_ratio", "min_paired_ratio",
           "max_paired_ratio", "compile_s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--humans", type=int, default=5, help="humans in the scene (5: CrowdNav; 10: the paper)")
    parser.add_argument("--path", choices=("eager", "compiled"), default="eager", help="update path of both agents")
    parser.add_argument("--rounds", type=int, default=10, help="turns each agent takes")
    parser.add_argument("--seconds", type=float, default=3.0, help="length of a turn")
    parser.add_argument("--no-append", action="store_true", help=f"do not append to {RESULTS.relative_to(ROOT)}")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.seconds <= 0 or args.humans < 1:
        parser.error("--rounds and --humans must be >= 1 and --seconds > 0")
    torch.set_num_threads(1)
    encoder, _, batch = CONFIGS["STAR quick"]
    env = QUICK_STAR.env.replace(num_humans=args.humans)
    load_before, reference_before = os.getloadavg()[0], reference_gflops()
    replay = fill_buffer(env, 4096, batch)
    flat = make_agent(env, encoder, batch, args.path)
    reference = make_agent(env, encoder, batch, args.path)
    if args.path == "compiled":  # the reference steps per tensor around the same compiled halves
        reference._critic_pass, reference._actor_pass = reference._critic_graph, reference._actor_graph
    per_tensor = PerTensorUpdate(reference)

    def per_tensor_update(sample) -> None:  # what SacAgent.update does around the halves, stepped per tensor
        sample.set(("next", "reward"), relabel(reference.reward_fn, sample, reference.config.reward_scale))
        reference.encoder.train()
        per_tensor(sample)

    started = time.perf_counter()
    flat.update(replay.sample())
    per_tensor_update(replay.sample())
    compile_s = time.perf_counter() - started
    rates: dict[str, list[float]] = {"per-tensor": [], "flat": []}
    for _ in range(args.rounds):
        for name, update in (("per-tensor", per_tensor_update), ("flat", flat.update)):
            n, wall, cpu = 0, time.perf_counter(), time.thread_time()
            while time.perf_counter() - wall < args.seconds:
                update(replay.sample())
                n += 1
            rates[name].append(n / (time.thread_time() - cpu))
    ratios = [f / p for f, p in zip(rates["flat"], rates["per-tensor"], strict=True)]
    load_after, reference_after = os.getloadavg()[0], reference_gflops()
    print(f"STAR quick, {args.humans} humans, {args.path}, 1 thread; {args.rounds} turns of {args.seconds:g} s each; "
          f"reference {reference_before:.1f} GFLOP/s before, {reference_after:.1f} after; "
          f"load {load_before:.1f} -> {load_after:.1f}")
    for name, values in rates.items():
        print(f"  {name:10s} median {statistics.median(values):6.2f} updates per CPU-s  "
              f"(turns {', '.join(f'{v:.1f}' for v in values)})")
    print(f"  flat / per-tensor: median paired ratio {statistics.median(ratios):.3f} "
          f"(turns {min(ratios):.2f}-{max(ratios):.2f}); first updates {compile_s:.0f} s")
    if not args.no_append:
        append_row(RESULTS, COLUMNS, {
            "date": time.strftime("%Y-%m-%d %H:%M"), "commit": commit(), "reference_before": round(reference_before, 1),
            "reference_after": round(reference_after, 1), "load_before": round(load_before, 2),
            "load_after": round(load_after, 2), "humans": args.humans, "path": args.path, "rounds": args.rounds,
            "per_tensor_median": round(statistics.median(rates["per-tensor"]), 3),
            "flat_median": round(statistics.median(rates["flat"]), 3),
            "median_paired_ratio": round(statistics.median(ratios), 3), "min_paired_ratio": round(min(ratios), 3),
            "max_paired_ratio": round(max(ratios), 3), "compile_s": round(compile_s, 1)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
