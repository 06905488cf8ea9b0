"""The labeller's clips draw the FOV wedge where the robot looked: every human the robot saw lies inside it."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

import crowd_env
from crowd_env.config import preset
from reward_model.web import segment_frames


def test_every_human_seen_lies_inside_the_drawn_wedge_and_some_are_not_seen():
    cfg = preset("paper-fov90")
    env = gym.make(crowd_env.ENV_ID, config=cfg)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    steps = {"robot": [], "agents": [], "visible": [], "action": []}
    for _ in range(30):  # random actions turn the robot's heading about
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        for key in ("robot", "agents", "visible"):
            steps[key].append(obs[key])
        steps["action"].append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    frames, _, _ = segment_frames({k: np.array(v) for k, v in steps.items()}, cfg.time_step)
    seen = outside = unseen = 0
    for frame in frames:
        for i, visible in enumerate(frame["visible"]):
            if not visible:
                unseen += 1
                continue
            rel = frame["human_pos"][i] - frame["robot_pos"]
            off = (math.atan2(rel[1], rel[0]) - frame["robot_heading"] + math.pi) % (2 * math.pi) - math.pi
            seen += 1
            outside += abs(math.degrees(off)) > cfg.fov_deg / 2 + 1e-6
    assert seen > 20 and unseen > 20  # the check has cases on both sides of the wedge
    assert outside == 0
