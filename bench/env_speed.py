"""Environment steps per second: single env, batched env and the raw RVO2 step, side by side.

For each human count the script times, in one run:
  raw do_step      RVO2's solver alone (pyrvo ``do_step``) on a circle-crossing crowd
  raw RVO2 + I/O   do_step plus the minimum binding traffic any RVO2 user pays per step
                   (set each preferred velocity, read each new position)
  single env       crowd_env through the gymnasium API (B=1)
  batched env      CrowdSimBatch with B environments, per environment step; inside the
                   same run it also clocks the time spent in do_step on exactly the env's
                   agents ("in-env do_step"), so the last ratio is our overhead on the
                   very same ORCA work
and prints the batched cost as a multiple of the raw costs.

    python bench/env_speed.py [--batch 32] [--seconds 2]
"""

from __future__ import annotations

import argparse
import time
import types

import gymnasium as gym
import numpy as np
import pyrvo

import crowd_env.sim as crowd_sim
from crowd_env import ENV_ID, CrowdSimBatch, EnvConfig


def _rate(fn, seconds: float, per_call: int = 1) -> float:
    fn()  # warm up
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        fn()
        calls += 1
    return calls * per_call / elapsed


class _TimedSimulator(pyrvo.RVOSimulator):
    """RVO2 simulator that accumulates the wall time spent in do_step."""

    spent = 0.0

    def do_step(self) -> None:
        start = time.perf_counter()
        super().do_step()
        _TimedSimulator.spent += time.perf_counter() - start


def _raw_sim(cfg: EnvConfig, seed: int = 0):
    rng = np.random.default_rng(seed)
    sim = pyrvo.RVOSimulator(cfg.time_step, cfg.orca_neighbor_dist, cfg.orca_max_neighbors, cfg.orca_time_horizon,
                             cfg.orca_time_horizon_obst, cfg.human_radius + 0.01, cfg.human_v_pref)
    angles = rng.uniform(0, 2 * np.pi, cfg.num_humans)
    for a in angles:
        sim.add_agent((float(cfg.circle_radius * np.cos(a)), float(cfg.circle_radius * np.sin(a))))
    prefs = [(-float(np.cos(a)), -float(np.sin(a))) for a in angles]
    return sim, prefs


def bench(num_humans: int, batch: int, seconds: float) -> dict[str, float]:
    cfg = EnvConfig(num_humans=num_humans, circle_radius=4.0 if num_humans <= 10 else 6.0, time_limit=1e6)
    sim, prefs = _raw_sim(cfg)
    n = cfg.num_humans

    def raw_io():
        for i in range(n):
            sim.set_agent_pref_velocity(i, prefs[i])
        sim.do_step()
        for i in range(n):
            sim.get_agent_position(i).to_tuple()

    rates = {"raw do_step": _rate(sim.do_step, seconds)}
    sim, prefs = _raw_sim(cfg)
    rates["raw RVO2 + I/O"] = _rate(raw_io, seconds)

    env = gym.make(ENV_ID, config=cfg).unwrapped
    env.reset(seed=0)
    action = np.array([0.3, 0.1])

    def single():
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()

    rates["single env"] = _rate(single, seconds)
    sim_b = CrowdSimBatch(cfg, batch, seed=0)
    sim_b.reset()
    actions = np.tile([0.3, 0.1], (batch, 1))
    rates[f"batched env (B={batch})"] = _rate(lambda: sim_b.step(actions), seconds, per_call=batch)

    # Same batched run again, with do_step clocked on the env's own simulators.
    crowd_sim.pyrvo = types.SimpleNamespace(RVOSimulator=_TimedSimulator)
    try:
        sim_t = CrowdSimBatch(cfg, batch, seed=0)
        sim_t.reset()
        _TimedSimulator.spent = 0.0
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            sim_t.step(actions)
            steps += batch
        rates["in-env do_step"] = steps / _TimedSimulator.spent
    finally:
        crowd_sim.pyrvo = pyrvo
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32, help="batch size of the batched env (default 32)")
    parser.add_argument("--seconds", type=float, default=2.0, help="timing window per measurement (default 2)")
    parser.add_argument("--humans", type=int, nargs="+", default=[5, 10, 20], help="human counts (default 5 10 20)")
    args = parser.parse_args()
    print(f"{'humans':>6} {'measurement':<22} {'steps/s':>10} {'us/step':>9}")
    for n in args.humans:
        rates = bench(n, args.batch, args.seconds)
        for name, rate in rates.items():
            print(f"{n:>6} {name:<22} {rate:>10.0f} {1e6 / rate:>9.1f}")
        batched = rates[f"batched env (B={args.batch})"]
        print(f"{n:>6} {'ratio batched/do_step':<22} {rates['raw do_step'] / batched:>10.2f}x")
        print(f"{n:>6} {'ratio batched/RVO2+I/O':<22} {rates['raw RVO2 + I/O'] / batched:>10.2f}x")
        print(f"{n:>6} {'ratio single/RVO2+I/O':<22} {rates['raw RVO2 + I/O'] / rates['single env']:>10.2f}x")
        print(f"{n:>6} {'ratio batched/in-env':<22} {rates['in-env do_step'] / batched:>10.2f}x")


if __name__ == "__main__":
    main()
