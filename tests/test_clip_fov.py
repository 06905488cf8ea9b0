"""The labellers' clips: the FOV wedge is drawn where the robot looked (every human the robot saw lies inside it),
and the web page's scene of a query holds both segments as they were stepped."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import crowd_env
from crowd_env.config import preset
from protocol import decode, encode
from protocol.messages import preference_query_message
from reward_model.web import prepare_query, segment_frames


def _random_steps(cfg, seed: int, steps: int = 30) -> dict[str, np.ndarray]:
    """A segment's arrays from ``steps`` random actions (they turn the robot's heading about)."""
    env = gym.make(crowd_env.ENV_ID, config=cfg)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("robot", "agents", "visible", "action", "next_robot", "next_agents", "next_visible",
                           "terminated", "truncated")}
    for _ in range(steps):
        action = rng.uniform(-1, 1, 2).astype(np.float32)
        for key in ("robot", "agents", "visible"):
            out[key].append(obs[key])
        out["action"].append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        for key in ("robot", "agents", "visible"):
            out["next_" + key].append(obs[key])
        out["terminated"].append(terminated)
        out["truncated"].append(truncated)
        if terminated or truncated:
            break
    return {k: np.array(v) for k, v in out.items()}


def test_every_human_seen_lies_inside_the_drawn_wedge_and_some_are_not_seen():
    cfg = preset("paper-fov90")
    steps = _random_steps(cfg, seed=3)
    frames, _, _ = segment_frames(steps, cfg.time_step)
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


def test_the_web_pages_scene_holds_both_segments_as_stepped_and_only_the_humans_seen():
    cfg = preset("paper-fov90")
    length = 12
    sides = []
    for seed, valid_steps in ((3, 12), (4, 7)):  # the right segment ends early: its last rows are padding
        steps = {k: v[:length] for k, v in _random_steps(cfg, seed, steps=length).items()}
        assert len(steps["robot"]) == length
        steps["valid"] = (np.arange(length) < valid_steps).astype(np.uint8)
        sides.append(steps)
    # Through the codec, as the reward model sends it and the labeller receives it.
    query = decode(encode(preference_query_message("q-1", 1, 30.0, cfg.time_step, 0, 10, sides[0], sides[1])),
                   "preference_query")
    raw, summaries = prepare_query(query, cfg)
    scene = json.loads(raw)  # strict JSON: no NaN or Infinity reaches the page
    assert summaries[0].startswith("left") and summaries[1].startswith("right")
    assert scene["fov_deg"] == 90.0 and scene["time_step"] == cfg.time_step
    assert [len(side["frames"]) for side in scene["sides"]] == [12, 7]
    x0, x1, y0, y1 = scene["view"]
    assert x1 - x0 == pytest.approx(y1 - y0) and x1 > x0  # one square view for both sides
    for steps, side in zip(sides, scene["sides"], strict=True):
        frames, goal, _ = segment_frames({k: v[: len(side["frames"])] for k, v in steps.items()}, cfg.time_step)
        assert side["goal"] == pytest.approx(goal.tolist(), abs=1e-3)
        for frame, drawn in zip(frames, side["frames"], strict=True):
            assert drawn["robot"] == pytest.approx(frame["robot_pos"].tolist(), abs=1e-3)
            assert drawn["heading"] == pytest.approx(frame["robot_heading"], abs=1e-4)
            assert [h is not None for h in drawn["humans"]] == frame["visible"].tolist()
            for h, pos, seen in zip(drawn["humans"], frame["human_pos"], frame["visible"], strict=True):
                if seen:
                    assert x0 <= h[0] <= x1 and y0 <= h[1] <= y1  # inside the view
                    assert h == pytest.approx(pos.tolist(), abs=1e-3)
    assert any(h is None for side in scene["sides"] for f in side["frames"] for h in f["humans"])
    assert any(h is not None for side in scene["sides"] for f in side["frames"] for h in f["humans"])
