"""Environment behaviour on constructed and seeded cases."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from crowd_env import ENV_ID, Case, CrowdSimBatch, EnvConfig
from crowd_env.env import CrowdNavEnv
from crowd_env.scenarios import Layout, generate_layout
from crowd_env.sim import COLLISION, RUNNING, SUCCESS, TIMEOUT
from runtime.config import ConfigError


def layout(robot, goal, humans, human_goals=None, radius=0.3, v_pref=1.0) -> Layout:
    humans = np.asarray(humans, dtype=float).reshape(-1, 2)
    goals = humans.copy() if human_goals is None else np.asarray(human_goals, dtype=float).reshape(-1, 2)
    n = len(humans)
    return Layout(np.asarray(robot, float), np.asarray(goal, float), humans, goals,
                  np.full(n, radius), np.full(n, v_pref))


def placed(cfg: EnvConfig, lay: Layout) -> CrowdSimBatch:
    sim = CrowdSimBatch(cfg, 1, autoreset=False)
    sim.place(0, lay)
    return sim


FORWARD = np.array([[1.0, 0.0]])  # goal frame: full speed toward the goal
STILL = np.zeros((1, 2))


def test_check_env_passes():
    env = gym.make(ENV_ID, config=EnvConfig(num_humans=3)).unwrapped
    check_env(env, skip_render_check=True)


def test_collision_detected_at_step_end():
    sim = placed(EnvConfig(num_humans=1), layout([0, 0], [0, 5], [[0, 0.75]]))
    result = sim.step(FORWARD)
    assert result.outcome[0] == COLLISION and result.terminated[0] and not result.truncated[0]
    assert result.min_separation[0] < 0
    assert result.reward_components["collision"][0] == -20.0


def test_collision_detected_along_the_segment():
    # With a 2 s step the robot jumps from 1 m before the human to 1 m past it:
    # both endpoints are clear, the segment is not.
    cfg = EnvConfig(num_humans=1, time_step=2.0, time_limit=20.0)
    sim = placed(cfg, layout([0, 0], [0, 10], [[0, 1.0]]))
    assert sim.step(FORWARD).outcome[0] == COLLISION


def test_near_miss_is_not_a_collision_but_discomfort():
    sim = placed(EnvConfig(num_humans=1), layout([0, 0], [0, 5], [[0.7, 0.25]]))
    result = sim.step(FORWARD)
    assert result.outcome[0] == RUNNING
    assert 0 < result.min_separation[0] < 0.45 and result.discomfort[0]


def test_success_when_within_robot_radius_of_goal():
    sim = placed(EnvConfig(num_humans=1), layout([0, 0], [0, 0.5], [[5, 5]]))
    result = sim.step(FORWARD)
    assert result.outcome[0] == SUCCESS and result.terminated[0]
    assert result.episodes[0][1].outcome == "success"
    assert result.episodes[0][1].nav_time == pytest.approx(0.25)


def test_timeout_truncates():
    cfg = EnvConfig(num_humans=1, time_limit=1.0)
    sim = placed(cfg, layout([0, 0], [0, 5], [[5, 5]]))
    outcomes = [sim.step(STILL) for _ in range(4)]
    assert [r.outcome[0] for r in outcomes] == [RUNNING, RUNNING, RUNNING, TIMEOUT]
    assert outcomes[-1].truncated[0] and not outcomes[-1].terminated[0]


def test_fov_masks_exactly_the_humans_outside_the_wedge():
    # Robot at the origin heading +y (toward its goal); 90 deg FOV = +-45 deg around +y.
    humans = [[0, 3], [2, 2.1], [2.1, 2], [3, 0], [0, -3], [-2, 2.1]]
    cfg = EnvConfig(num_humans=len(humans), fov_deg=90.0)
    sim = placed(cfg, layout([0, 0], [0, 8], humans))
    visible = sim.obs["visible"][0, -1, 1:]
    assert visible.tolist() == [1, 1, 0, 0, 0, 1]
    agents = sim.obs["agents"][0, -1, 1:]
    assert np.all(agents[visible == 0] == 0) and np.all(agents[visible == 1, 4] == pytest.approx(0.3))
    full = placed(cfg.replace(fov_deg=360.0), layout([0, 0], [0, 8], humans))
    assert full.obs["visible"][0, -1].all()


def test_observation_is_robot_centric_with_goal_on_x_axis():
    sim = placed(EnvConfig(num_humans=1), layout([1, 1], [1, 6], [[1, 3]]))
    robot, agents = sim.obs["robot"][0], sim.obs["agents"][0, -1]
    assert robot[:2] == pytest.approx([5.0, 0.0])
    assert agents[0, :2] == pytest.approx([0.0, 0.0])
    assert agents[1, :2] == pytest.approx([2.0, 0.0], abs=1e-6)
    assert sim.obs["visible"][0, :-1].sum() == 0  # history before the start: not yet seen


def test_same_seed_same_episode_and_streams_differ():
    def play(seed):
        env = gym.make(ENV_ID, config=EnvConfig(num_humans=5)).unwrapped
        obs, _ = env.reset(seed=seed)
        trace = [obs["agents"].copy()]
        for _ in range(20):
            obs, *_ = env.step(np.array([0.5, 0.2]))
            trace.append(obs["agents"].copy())
        return np.stack(trace)

    assert np.array_equal(play(3), play(3))
    assert not np.array_equal(play(3), play(4))
    cfg = EnvConfig()
    starts = {
        stream: {tuple(np.round(generate_layout(cfg, Case(stream, i).rng()).human_pos.ravel(), 6)) for i in range(200)}
        for stream in ("train", "val", "test")
    }
    assert not (starts["train"] & starts["val"]) and not (starts["val"] & starts["test"])
    assert not (starts["train"] & starts["test"])


def test_batched_episode_equals_single_episode():
    cfg = EnvConfig(num_humans=5)
    cases = [Case("test", i) for i in range(3)]
    batch = CrowdSimBatch(cfg, 3, autoreset=False)
    batch.reset(cases)
    single = CrowdSimBatch(cfg, 1, autoreset=False)
    single.reset([cases[1]])
    rng = np.random.default_rng(0)
    for _ in range(15):
        actions = rng.uniform(-1, 1, (3, 2))
        batch.step(actions)
        single.step(actions[1:2])
        if single.steps[0] != batch.steps[1]:
            break
    assert np.array_equal(batch.obs["agents"][1], single.obs["agents"][0])


def test_autoreset_starts_next_case_and_reports_summary():
    cfg = EnvConfig(num_humans=1)
    sim = CrowdSimBatch(cfg, 2, autoreset=True)
    sim.reset()
    sim.place(0, layout([0, 0], [0, 0.5], [[5, 5]]))
    result = sim.step(np.array([[1.0, 0.0], [0.0, 0.0]]))
    assert [b for b, _ in result.episodes] == [0]
    assert result.obs["robot"][0, 0] == pytest.approx(0.25)  # terminal observation kept
    assert sim.obs["robot"][0, 0] == pytest.approx(8.0)  # next case: 2 * circle radius from its goal
    assert sim.steps[0] == 0 and sim.steps[1] == 1


def test_humans_reach_their_goals_without_the_robot():
    cfg = EnvConfig(num_humans=6, time_limit=60.0)
    sim = CrowdSimBatch(cfg, 1, autoreset=False)
    lay = generate_layout(cfg, Case("test", 7).rng())
    lay.robot_pos, lay.robot_goal = np.array([100.0, 100.0]), np.array([100.0, 120.0])
    sim.place(0, lay)
    for _ in range(150):
        assert sim.step(STILL).outcome[0] == RUNNING
    assert np.linalg.norm(sim.human_pos[0] - sim.human_goal[0], axis=1).max() < 0.3


@pytest.mark.parametrize("v_pref", [1.0, 0.5])
def test_humans_slow_down_near_their_goals_as_in_crowdnav(v_pref):
    """CrowdNav's ORCA rule: full speed toward the goal until 1 m from it, then the distance itself (in m/s)."""
    cfg = EnvConfig(num_humans=1, time_limit=60.0)
    sim = placed(cfg, layout([50, 50], [50, 60], [[0, 0]], human_goals=[[2, 0]], v_pref=v_pref))
    dist = 2.0
    for _ in range(16):
        speed = v_pref if dist > 1.0 else min(v_pref, dist)
        dist -= speed * cfg.time_step
        sim.step(STILL)
        assert sim.human_goal[0, 0, 0] - sim.human_pos[0, 0, 0] == pytest.approx(dist, abs=1e-5)
        assert np.hypot(*sim.human_vel[0, 0]) == pytest.approx(speed, abs=1e-4)
    assert 0.0 < dist < 0.25  # approaching, never overshooting


def test_orca_robot_slows_down_near_its_goal_as_in_crowdnav():
    from crowd_env.orca_policy import OrcaPolicy

    cfg = EnvConfig(num_humans=1)
    sim = placed(cfg, layout([0, 0], [0.8, 0], [[0, 20]]))
    action = OrcaPolicy(cfg)(sim.obs)  # nobody near: ORCA keeps the preferred velocity, 0.8 m from the goal
    assert np.hypot(*action[0]) == pytest.approx(0.8, abs=1e-4)


def test_visible_robot_is_avoided_by_humans():
    lay = layout([0, 0], [5, 0], [[0, 3]], human_goals=[[0, -3]])

    def run(visible: bool) -> int:
        sim = placed(EnvConfig(num_humans=1, robot_visible=visible), lay)
        for _ in range(40):
            outcome = sim.step(STILL).outcome[0]
            if outcome != RUNNING:
                return outcome
        return RUNNING

    assert run(False) == COLLISION
    assert run(True) == RUNNING


def test_actions_are_clipped_to_preferred_speed_and_nan_rejected():
    sim = placed(EnvConfig(num_humans=1), layout([0, 0], [0, 8], [[5, 5]]))
    sim.step(np.array([[30.0, 40.0]]))
    assert np.linalg.norm(sim.robot_vel[0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-finite"):
        sim.step(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        sim.step(np.zeros(3))


def test_reward_components_sum_to_reward():
    sim = CrowdSimBatch(EnvConfig(), 4, seed=2)
    sim.reset()
    rng = np.random.default_rng(1)
    for _ in range(30):
        r = sim.step(rng.uniform(-1, 1, (4, 2)))
        assert r.reward == pytest.approx(sum(r.reward_components.values()))


def test_world_frame_option_keeps_world_axes():
    sim = placed(EnvConfig(num_humans=1, observation_frame="world"), layout([0, 0], [0, 5], [[5, 5]]))
    assert sim.obs["robot"][0, :2] == pytest.approx([0.0, 5.0])
    sim.step(np.array([[0.0, 1.0]]))
    assert sim.robot_pos[0] == pytest.approx([0.0, 0.25])


def test_square_crossing_and_paper_presets_run():
    from crowd_env import preset

    for cfg in (EnvConfig(scenario="square_crossing", num_humans=8), preset("paper-20h"), preset("paper-fov90")):
        sim = CrowdSimBatch(cfg, 2)
        obs = sim.reset()
        assert obs["agents"].shape == (2, cfg.history_length, cfg.num_humans + 1, 5)
        for _ in range(5):
            sim.step(np.zeros((2, 2)))
    assert preset("paper").robot_goal_distance == 18.0


def test_render_rgb_and_gif(tmp_path):
    from crowd_env.render import save_episode_gif

    env = gym.make(ENV_ID, config=EnvConfig(num_humans=3, fov_deg=180.0), render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.array([1.0, 0.0]))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    path = save_episode_gif(env.config, env.sim.trajectories[0], env.sim.robot_goal[0], env.sim.human_radius[0],
                            tmp_path / "ep.gif")
    from PIL import Image

    with Image.open(path) as gif:
        assert gif.n_frames == 4


@pytest.mark.parametrize(
    ("field", "value"),
    [("scenario", "spiral"), ("num_humans", 0), ("num_humans", -3), ("fov_deg", 0.0), ("fov_deg", 400.0),
     ("time_step", -0.25), ("time_limit", 0.1), ("history_length", 0), ("robot_v_pref", 0.0),
     ("num_humans", 2.5), ("robot_visible", "yes")],
)
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        EnvConfig.from_dict({field: value})


def test_too_crowded_circle_rejected():
    with pytest.raises(ConfigError, match="num_humans"):
        EnvConfig(num_humans=50, circle_radius=2.0)


def test_step_after_done_raises():
    env = gym.make(ENV_ID, config=EnvConfig(num_humans=1, time_limit=0.25)).unwrapped
    env.reset(seed=0)
    *_, truncated, _ = env.step(np.zeros(2))
    assert truncated
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))


def test_fov_boundary_uses_half_angle():
    cfg = EnvConfig(num_humans=2, fov_deg=180.0)
    a = math.radians(89.0)
    sim = placed(cfg, layout([0, 0], [0, 8], [[3 * math.cos(a + math.pi / 2), 3 * math.sin(a + math.pi / 2)],
                                               [0, -3]]))
    assert sim.obs["visible"][0, -1, 1:].tolist() == [1, 0]


def test_torchrl_gym_wrapper_takes_the_env_as_it_is():
    """A TorchRL user wraps CrowdNavEnv directly: its specs convert and pass check_env_specs."""
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    env = GymWrapper(CrowdNavEnv(EnvConfig(num_humans=3)))
    check_env_specs(env, seed=0)
    rollout = env.rollout(4, break_when_any_done=False)  # 4 steps even if a random action ends an episode
    assert rollout["visible"].shape == (4, 4, 4) and rollout["visible"].dtype == torch.int8
    assert rollout["next", "agents"].shape == (4, 4, 4, 5)
