"""Learner throughput: SAC gradient updates per second at batch 256, per observation encoder.

Usage: python bench/learner_speed.py [--batch 256] [--seconds 10] [--threads 1] [--env-preset crowdnav]

Fills a replay buffer from the environment (random actions), then times
``SacAgent.update`` on uniformly sampled batches (sampling included) for the
STAR encoder (``small`` and ``paper`` presets) and the MLP baseline, with the
default LearnerConfig heads (256 x 256). Prints one table.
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

from crowd_env import CrowdSimBatch
from crowd_env.config import preset
from learner import LearnerConfig, SacAgent, make_replay_buffer, make_transitions
from networks.config import EncoderConfig

# name -> (encoder, observation window T or None for the scenario's own)
ENCODERS = {
    "STAR small": (EncoderConfig.small(), None),
    "STAR paper": (EncoderConfig.paper(), None),
    "MLP (width 128)": (EncoderConfig(kind="mlp"), None),
    "MLP 64, T=1 (quick)": (EncoderConfig(kind="mlp", mlp_width=64), 1),
}


def fill_buffer(env_cfg, capacity: int, batch: int):
    buffer = make_replay_buffer(capacity, batch)
    env = CrowdSimBatch(env_cfg, 32, seed=0)
    obs = env.reset()
    rng = np.random.default_rng(0)
    while len(buffer) < capacity:
        actions = rng.uniform(-env_cfg.robot_v_pref, env_cfg.robot_v_pref, (32, 2))
        step = env.step(actions)
        buffer.extend(make_transitions(obs, actions, step.obs, step.reward, step.terminated, step.truncated))
        obs = env.obs
    return buffer


def time_updates(agent: SacAgent, buffer, seconds: float) -> tuple[float, int]:
    for _ in range(3):  # warm-up (lazy init, allocator)
        agent.update(buffer.sample())
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        agent.update(buffer.sample())
        n += 1
    return n / (time.perf_counter() - start), n


def time_act(agent: SacAgent, buffer, batch: int, seconds: float = 2.0) -> float:
    sample = buffer.sample()[:batch]
    obs = {k: sample[k].numpy() for k in ("agents", "visible", "robot")}
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        agent.act(obs)
        n += 1
    return (time.perf_counter() - start) / n * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="update batch size (default 256)")
    parser.add_argument("--seconds", type=float, default=10.0, help="timing window per encoder (default 10 s)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (default 1: robust on a shared CPU); 0 = torch's default")
    parser.add_argument("--env-preset", default="crowdnav", help="scenario preset (default crowdnav)")
    parser.add_argument("--only", action="append", choices=sorted(ENCODERS), help="time only these encoders")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore")
    if args.threads:
        torch.set_num_threads(args.threads)
    env_cfg = preset(args.env_preset)
    learner_cfg = LearnerConfig(batch_size=args.batch)
    buffers: dict[int, object] = {}
    rows = []
    for name, (enc_cfg, history) in ENCODERS.items():
        if args.only and name not in args.only:
            continue
        cfg = env_cfg if history is None else env_cfg.replace(history_length=history)
        if cfg.history_length not in buffers:
            buffers[cfg.history_length] = fill_buffer(cfg, max(4096, 4 * args.batch), args.batch)
        buffer = buffers[cfg.history_length]
        torch.manual_seed(0)
        agent = SacAgent(cfg, enc_cfg, learner_cfg)
        enc_params = sum(p.numel() for p in agent.encoder.parameters())
        ups, n = time_updates(agent, buffer, args.seconds)
        act_ms = time_act(agent, buffer, 16)
        rows.append((name, enc_params, ups, 1e3 / ups, n, act_ms))
        print(f"  {name}: {ups:.1f} updates/s", flush=True)
    print(f"\nSAC learner speed: batch {args.batch}, {env_cfg.num_humans} humans, T={env_cfg.history_length} "
          f"(quick: T=1), heads {learner_cfg.actor_hidden}/{learner_cfg.critic_hidden}, "
          f"torch threads {torch.get_num_threads()}")
    header = f"{'encoder':<20} {'enc params':>10} {'updates/s':>10} {'ms/update':>10} {'updates':>8} {'act(16) ms':>10}"
    print(header)
    print("-" * len(header))
    for name, params, ups, ms, n, act_ms in rows:
        print(f"{name:<20} {params:>10,} {ups:>10.1f} {ms:>10.1f} {n:>8} {act_ms:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
