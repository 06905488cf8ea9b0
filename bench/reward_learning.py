"""Reward-learning benchmark: the reward model alone, labelled by the scripted teacher.

Usage: python bench/reward_learning.py [--labels 1400] [--per-round 280] [--steps 30000] [--selection disagreement]

Rolls out a mix of behaviours in the CrowdNav default scenario (ORCA, ORCA with
action noise, straight-to-goal at full speed, uniform random actions) and streams
the transitions into :class:`reward_model.service.RewardModel` exactly as the
service receives them. Feedback rounds of ``--per-round`` queries (first uniform,
then ``--selection``) are answered by the in-process scripted teacher through the
wire messages, up to ``--labels`` labels; the ensemble trains after each round.

Reported: label count, held-out label accuracy (the service's own split), and the
held-out preference agreement: on ``--eval-pairs`` random pairs of segments from
*separate* rollouts (other cases, other seed) that the reward model never saw,
the share where the learned reward's segment returns order the pair as the
teacher's ground truth does (pairs with equal ground truth are left out).
Target: >= 90 % with <= 1,400 labels. Writes ``--out`` (JSON) too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without reinstalling

import numpy as np
import torch

from actors.episodes import EpisodeTracker
from crowd_env.cases import CaseCounter
from crowd_env.config import EnvConfig
from crowd_env.orca_policy import OrcaPolicy
from crowd_env.sim import CrowdSimBatch
from reward_model.config import RewardModelConfig
from reward_model.segments import SegmentBuilder
from reward_model.service import RewardModel
from reward_model.sources import InProcessPreferences, TeacherLoop
from reward_model.teacher import segment_returns


def behaviour_mix(env_cfg: EnvConfig, num_envs: int, rng: np.random.Generator):
    """A policy whose env slots follow ORCA, noisy ORCA, straight-to-goal or random actions."""
    orca = OrcaPolicy(env_cfg)
    v = env_cfg.robot_v_pref
    kinds = np.arange(num_envs) % 4

    def act(obs):
        base = orca(obs)
        goal = obs["robot"][:, :2]
        straight = goal / np.maximum(np.linalg.norm(goal, axis=1, keepdims=True), 1e-6) * v
        noisy = np.clip(base + rng.normal(0, 0.5 * v, base.shape), -v, v)
        rand = rng.uniform(-v, v, base.shape)
        return np.select([kinds[:, None] == 0, kinds[:, None] == 1, kinds[:, None] == 2], [base, noisy, straight],
                         rand).astype(np.float32)

    return act


def rollouts(env_cfg: EnvConfig, steps: int, num_envs: int, seed: int, stream: str):
    rng = np.random.default_rng(seed)
    sim = CrowdSimBatch(env_cfg, num_envs, cases=CaseCounter(stream, 0, seed))
    obs = sim.reset()
    policy = behaviour_mix(env_cfg, num_envs, rng)
    tracker = EpisodeTracker(num_envs)
    for _ in range(steps // num_envs):
        actions = policy(obs)
        result = sim.step(actions)
        yield tracker.arrays(obs, actions, result)
        obs = sim.obs


@torch.no_grad()
def agreement(model: RewardModel, segments, pairs: int, rng: np.random.Generator) -> dict[str, float]:
    cfg = model.cfg.teacher
    f = torch.stack([s.features for s in segments])
    v = torch.stack([s.valid for s in segments])
    learned = model.model.segment_returns(f, v).mean(0).numpy()
    truth = np.array([float(segment_returns(s.arrays, cfg)) for s in segments])
    i = rng.integers(0, len(segments), pairs)
    j = rng.integers(0, len(segments), pairs)
    keep = (i != j) & (np.abs(truth[i] - truth[j]) > 1e-6)
    agree = np.sign(learned[i] - learned[j]) == np.sign(truth[i] - truth[j])
    corr = float(np.corrcoef(learned, truth)[0, 1])
    return {"agreement": float(agree[keep].mean()), "pairs": int(keep.sum()), "return_correlation": corr}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--labels", type=int, default=1400, help="label budget (max_feedback)")
    p.add_argument("--per-round", type=int, default=280, help="queries per feedback round")
    p.add_argument("--steps", type=int, default=30_000, help="env transitions streamed to the reward model")
    p.add_argument("--selection", default="disagreement", choices=["uniform", "disagreement", "entropy"])
    p.add_argument("--epochs", type=int, default=50, help="max epochs per training round")
    p.add_argument("--hidden", default="256,256,256", help="hidden widths of each ensemble MLP")
    p.add_argument("--eval-steps", type=int, default=8_000, help="transitions of the held-out rollouts")
    p.add_argument("--eval-pairs", type=int, default=5_000, help="held-out pairs scored")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default="runs/bench_reward_learning.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    env_cfg = EnvConfig(history_length=1)
    num_envs = 8
    rounds = max(1, -(-args.labels // args.per_round))
    cfg = RewardModelConfig(kind="learned", max_feedback=args.labels, queries_per_round=args.per_round,
                            first_round_steps=args.steps // (rounds + 1),
                            round_every_steps=max(1, args.steps // (rounds + 1)), selection=args.selection,
                            train_every_labels=args.per_round, train_epochs=args.epochs, seed=args.seed,
                            hidden=tuple(int(h) for h in args.hidden.split(",")))
    model = RewardModel(cfg, env_cfg.num_humans + 1, env_cfg.time_step)
    teacher = TeacherLoop(InProcessPreferences(model, "teacher-0"), cfg.teacher)  # as the serial runner labels
    started = time.monotonic()
    history = []
    for arrays in rollouts(env_cfg, args.steps, num_envs, args.seed, "train"):
        model.add_transitions(arrays, "bench")
        if model.maybe_start_round():
            while teacher.step():
                pass
        if model.maybe_train() is not None:
            s = model.stats()
            history.append({"labels": s["labels"], "version": s["reward_version"],
                            "holdout_accuracy": s.get("holdout_accuracy"), "t": time.monotonic() - started})
            print(f"v{int(s['reward_version'])}: {int(s['labels'])} labels, held-out label accuracy "
                  f"{s.get('holdout_accuracy', float('nan')):.3f}, {time.monotonic() - started:.0f} s", flush=True)
    if model.labels and len(model.labels) > model._labels_at_train:
        model.train()
    # Held-out rollouts: other cases ("val" stream), other seed.
    builder = SegmentBuilder(cfg.segment_length, max_segments=100_000)
    for arrays in rollouts(env_cfg, args.eval_steps, num_envs, args.seed + 1000, "val"):
        builder.add(arrays, "eval")
    result = agreement(model, list(builder.pool), args.eval_pairs, np.random.default_rng(args.seed + 1))
    stats = model.stats()
    summary = {
        "labels": int(stats["labels"]), "reward_version": int(stats["reward_version"]),
        "holdout_label_accuracy": stats.get("holdout_accuracy"), "heldout_preference_agreement": result["agreement"],
        "heldout_pairs": result["pairs"], "return_correlation": result["return_correlation"],
        "eval_segments": len(builder.pool), "selection": args.selection, "per_round": args.per_round,
        "hidden": list(cfg.hidden), "epochs": args.epochs,
        "steps": args.steps, "wall_s": time.monotonic() - started, "history": history,
    }
    print(f"labels used: {summary['labels']} (budget {args.labels}); held-out preference agreement "
          f"{100 * result['agreement']:.1f} % on {result['pairs']} pairs of {len(builder.pool)} unseen segments; "
          f"return correlation {result['return_correlation']:.3f}; held-out label accuracy "
          f"{100 * (stats.get('holdout_accuracy') or float('nan')):.1f} %; {summary['wall_s']:.0f} s")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
