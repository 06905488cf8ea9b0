"""Learner throughput: SAC gradient updates per second, today's STAR encoder path vs the optimised one.

Usage: python bench/learner_speed.py [--batch 256] [--seconds 8] [--threads 1] [--only NAME ...]

Fills a replay store from an actor (random actions), then times ``SacAgent.update`` on
uniformly sampled batches (sampling included) for each configuration, in one run and side by side:

* STAR small (T=4, the CrowdNav scenario), STAR paper (the official sizes), the ``quick``
  preset's STAR (T=1, d_model 32, 2 heads, batch 128): each once with the reference path
  (``StarEncoder(reference=True)``: the fused SDPA kernel and per-layer masks, the encoder as it was
  before the speed work) and once with the optimised path, same weights;
* DSRNN's structural RNN (``encoder.kind=srnn``, DSRNN's sizes) at T=4, and at the quick preset's
  T=1 and batch 128 (the SRNN / NaviSRNN baselines);
* the MLP encoder (width 128) and the ``quick-mlp`` preset's MLP (width 64, T=1) for reference.

For every STAR configuration it also prints the largest absolute difference between the two paths
in the features and in the gradients of every encoder parameter on one batch (same maths: ~1e-6).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without reinstalling

from actors.policy import NetworkPolicy
from actors.worker import ActorConfig, ActorWorker
from crowd_env.config import EnvConfig, preset
from learner import LearnerConfig, SacAgent, batch_from_message
from navistar.training import TrainConfig
from networks.config import EncoderConfig
from networks.star import StarEncoder
from replay.store import ReplayConfig, ReplayStore
from runtime.transport import InProcessHub

QUICK_STAR = TrainConfig.preset("quick")
QUICK_MLP = TrainConfig.preset("quick-mlp")
# name -> (encoder, observation window T or None for the scenario's own, batch or None for --batch)
CONFIGS: dict[str, tuple[EncoderConfig, int | None, int | None]] = {
    "STAR small": (EncoderConfig.small(), None, None),
    "STAR paper": (EncoderConfig.paper(), None, None),
    "STAR quick": (QUICK_STAR.encoder, QUICK_STAR.env.history_length, QUICK_STAR.learner.batch_size),
    "SRNN (DSRNN)": (EncoderConfig(kind="srnn"), None, None),
    "SRNN quick": (EncoderConfig(kind="srnn"), QUICK_STAR.env.history_length, QUICK_STAR.learner.batch_size),
    "MLP (width 128)": (EncoderConfig(kind="mlp"), None, None),
    "MLP quick-mlp": (QUICK_MLP.encoder, QUICK_MLP.env.history_length, QUICK_MLP.learner.batch_size),
}


class FilledReplay:
    """A replay store that a real actor filled with uniform random actions; ``sample()`` is a learner batch
    in the protocol's layout (what the learner gets in either placement), sampling cost included."""

    def __init__(self, env_cfg: EnvConfig, capacity: int, batch: int) -> None:
        store = ReplayStore(ReplayConfig(capacity=capacity, min_size_to_sample=1, samples_per_insert=0,
                                         memory_mapped=False))
        self.hub, self.batch = InProcessHub(store), batch
        actor = ActorWorker("bench", env_cfg, ActorConfig(num_envs=32, send_every=1, warmup_policy="random"),
                            NetworkPolicy(env_cfg, EncoderConfig(kind="mlp", mlp_width=8), (8,)), self.hub,
                            self.hub.weights_source(), seed=0)
        while store.inserts < capacity:
            actor.step()

    def sample(self):
        return batch_from_message(self.hub.sample(self.batch))


def fill_buffer(env_cfg: EnvConfig, capacity: int, batch: int) -> FilledReplay:
    return FilledReplay(env_cfg, capacity, batch)


def time_updates(agent: SacAgent, buffer, seconds: float) -> tuple[float, int]:
    for _ in range(3):  # warm-up (lazy init, allocator)
        agent.update(buffer.sample())
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        agent.update(buffer.sample())
        n += 1
    return n / (time.perf_counter() - start), n


def set_reference(agent: SacAgent, reference: bool) -> None:
    for encoder in (agent.encoder, agent.target_encoder):
        if isinstance(encoder, StarEncoder):
            encoder.reference = reference


def path_difference(agent: SacAgent, batch) -> tuple[float, float]:
    """Max |reference - optimised| of the features and of every encoder gradient on ``batch``."""
    out = {}
    weights = torch.randn(batch.batch_size[0], agent.encoder.feature_dim, generator=torch.Generator().manual_seed(0))
    for reference in (True, False):
        set_reference(agent, reference)
        agent.encoder.zero_grad(set_to_none=True)
        torch.manual_seed(1)  # the same dropout masks for both paths (STAR paper has dropout 0.1)
        features = agent.encode(batch)
        (features * weights).sum().backward()
        grads = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in agent.encoder.parameters()]
        out[reference] = (features.detach(), grads)
    agent.encoder.zero_grad(set_to_none=True)
    feature_diff = float((out[True][0] - out[False][0]).abs().max())
    grad_diff = max(float((a - b).abs().max()) for a, b in zip(out[True][1], out[False][1], strict=True))
    return feature_diff, grad_diff


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--batch", type=int, default=256, help="update batch size where the row has none (256)")
    parser.add_argument("--seconds", type=float, default=8.0, help="timing window per row (default 8 s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: robust on a shared CPU); 0 = torch's default")
    parser.add_argument("--env-preset", default="crowdnav", help="scenario preset (default crowdnav)")
    parser.add_argument("--only", action="append", choices=sorted(CONFIGS), help="time only these rows")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    if args.threads:
        torch.set_num_threads(args.threads)
    env_cfg = preset(args.env_preset)
    buffers: dict[tuple[int, int], object] = {}
    rows = []
    for name, (enc_cfg, history, batch) in CONFIGS.items():
        if args.only and name not in args.only:
            continue
        batch = batch or args.batch
        cfg = env_cfg if history is None else env_cfg.replace(history_length=history)
        key = (cfg.history_length, batch)
        if key not in buffers:
            buffers[key] = fill_buffer(cfg, max(4096, 4 * batch), batch)
        buffer = buffers[key]
        torch.manual_seed(0)
        agent = SacAgent(cfg, enc_cfg, LearnerConfig(batch_size=batch, device="cpu"))
        params = sum(p.numel() for p in agent.encoder.parameters())
        star = enc_cfg.kind == "star"
        diff = path_difference(agent, buffer.sample()) if star else (float("nan"), float("nan"))
        speeds = {}
        for reference in ((True, False) if star else (False,)):
            set_reference(agent, reference)
            speeds[reference], _ = time_updates(agent, buffer, args.seconds)
            print(f"  {name} ({'reference' if reference else 'optimised'}): {speeds[reference]:.1f} updates/s",
                  flush=True)
        rows.append((name, cfg.history_length, batch, params, speeds.get(True), speeds[False], *diff))
    print(f"\nSAC learner speed: {env_cfg.num_humans} humans, heads {LearnerConfig().actor_hidden}/"
          f"{LearnerConfig().critic_hidden}, torch threads {torch.get_num_threads()}, {args.seconds:g} s per row")
    header = (f"{'encoder':<17} {'T':>2} {'batch':>5} {'enc params':>10} {'ref upd/s':>9} {'opt upd/s':>9} "
              f"{'ms/upd':>7} {'speed-up':>8} {'max |dF|':>9} {'max |dG|':>9}")
    print(header)
    print("-" * len(header))
    for name, T, batch, params, ref, opt, df, dg in rows:
        ref_s = "-" if ref is None else f"{ref:.1f}"
        ratio = "-" if ref is None else f"{opt / ref:.2f}x"
        diffs = ("-", "-") if np.isnan(df) else (f"{df:.1e}", f"{dg:.1e}")
        print(f"{name:<17} {T:>2} {batch:>5} {params:>10,} {ref_s:>9} {opt:>9.1f} {1e3 / opt:>7.1f} {ratio:>8} "
              f"{diffs[0]:>9} {diffs[1]:>9}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
