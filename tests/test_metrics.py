"""Social score F_SC and summary metrics on hand-computed cases (docs/metrics.md)."""

from __future__ import annotations

import math

import pytest

from crowd_env.cases import Case
from crowd_env.sim import EpisodeSummary
from navistar.metrics import discomfort_intensity, social_compliance_score, social_score, summarize, time_score

SIG1 = 1 / (1 + math.exp(-1))  # sigmoid(1) = 0.7310585786


def episode(outcome="success", nav_time=10.0, disc_steps=0, disc_sum=0.0, length=None, min_sep=0.5, sep_sum=None):
    length = length or int(nav_time / 0.25)
    return EpisodeSummary(
        case=Case("test", 0), outcome=outcome, length=length, nav_time=nav_time,
        episode_return=1.0, path_length=nav_time, min_separation=min_sep, discomfort_steps=disc_steps,
        discomfort_separation_sum=disc_sum, time_step=0.25, goal_distance=8.0,
        separation_sum=length * 1.0 if sep_sum is None else sep_sum,
    )


def test_time_score():
    assert time_score([10.0, 12.0, 14.0]) == pytest.approx(0.5)
    assert time_score([10.0, 10.0, 14.0]) == pytest.approx(1 - (0 + 0 + 1) / 3)
    assert time_score([]) == 0.0
    assert time_score([11.0]) == 1.0
    assert time_score([9.0, 9.0]) == 1.0


def test_discomfort_intensity():
    # Two uncomfortable steps with separations summing to 0.45 m: mean 0.225 = d_u / 2.
    assert discomfort_intensity(2, 0.45, 0.45) == pytest.approx(SIG1)
    # Barely uncomfortable: mean separation == d_u -> sigmoid(0) = 0.5.
    assert discomfort_intensity(4, 1.8, 0.45) == pytest.approx(0.5)
    assert discomfort_intensity(1, 0.0, 0.45) == 1.0  # touching (collision)
    with pytest.raises(ValueError):
        discomfort_intensity(0, 0.0, 0.45)


def test_social_compliance_score():
    eps = [episode(), episode(disc_steps=2, disc_sum=0.45), episode(), episode()]
    assert social_compliance_score(eps, 0.45, "uncomfortable") == pytest.approx(1 - 0.5 * (SIG1 + 0.25))
    assert social_compliance_score([episode(), episode()], 0.45) == 1.0


def test_social_score_mixed_case_by_hand():
    eps = [
        episode("success", 10.0),
        episode("success", 14.0, disc_steps=2, disc_sum=0.45),
        episode("collision", 3.0, disc_steps=1, disc_sum=0.0),
        episode("timeout", 25.0),
    ]
    f_time = 0.5  # successes at 10 s and 14 s
    f_scc = 1 - 0.5 * ((SIG1 + 1.0) / 2 + 2 / 4)
    expected = 100 * (0.35 * f_time + 0.65 * f_scc - 0.25 * 0.5)
    assert expected == pytest.approx(25.6203, abs=1e-4)
    assert social_score(eps, reading="uncomfortable") == pytest.approx(expected)


def test_social_score_extremes():
    assert social_score([episode(nav_time=9.0)] * 5) == pytest.approx(100.0)
    worst = [episode("collision", 2.0, disc_steps=3, disc_sum=0.0, sep_sum=0.0)] * 4
    assert social_score(worst) == pytest.approx(-25.0)
    with pytest.raises(ValueError):
        social_score([])
    with pytest.raises(ValueError, match="v_penalty"):
        social_score([episode()], v_penalty=-0.25)


def test_summarize_keys_and_values():
    eps = [episode("success", 10.0, length=40), episode("collision", 5.0, disc_steps=2, disc_sum=0.2, length=20,
                                                           min_sep=-0.1)]
    m = summarize(eps)
    assert m["success_rate"] == 0.5 and m["collision_rate"] == 0.5 and m["timeout_rate"] == 0.0
    assert m["nav_time"] == 10.0
    assert m["discomfort_frequency"] == pytest.approx(2 / 60)
    assert m["discomfort_separation"] == pytest.approx(0.1)
    assert m["min_separation"] == pytest.approx(0.2)
    assert summarize([episode("timeout", 25.0)])["nav_time"] is None


def test_every_social_score_reading_by_hand():
    """The four readings of F_scc (docs/metrics.md) on one hand-computed set."""
    from navistar.metrics import FSC_READINGS

    eps = [
        episode("success", 10.0, disc_steps=2, disc_sum=0.45, sep_sum=40 * 0.9),  # 40 steps, mean 0.9 m = 2 d_u
        episode("success", 10.0),  # comfortable
        episode("collision", 5.0, disc_steps=4, disc_sum=0.0, sep_sum=0.0),  # 20 steps, contact
        episode("timeout", 10.0, disc_steps=1, disc_sum=0.45, sep_sum=40 * 0.45),  # mean separation = d_u
    ]
    sig = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    steps = (SIG1 + 1.0 + sig(0.0)) / 3  # uncomfortable steps: d_u/2, contact, d_u
    whole = (sig(0.5 - 1) + 1.0 + sig(0.0)) / 3  # whole episodes: 2 d_u, contact, d_u
    k2_over_k, k1_over_k2 = 3 / 4, 2 / 3
    expected_scc = {"uncomfortable": 1 - 0.5 * (steps + k2_over_k), "episode": 1 - 0.5 * (whole + k2_over_k),
                    "literal": 1 - 0.5 * (steps + k1_over_k2), "episode-literal": 1 - 0.5 * (whole + k1_over_k2)}
    assert set(expected_scc) == set(FSC_READINGS)
    for reading, f_scc in expected_scc.items():
        assert social_compliance_score(eps, 0.45, reading) == pytest.approx(f_scc), reading
        # F_time = 1 (both successes 10 s), FF = 2 / 4
        assert social_score(eps, reading=reading) == pytest.approx(100 * (0.35 + 0.65 * f_scc - 0.25 * 0.5))
        assert summarize(eps)[f"social_score_{reading}"] == pytest.approx(social_score(eps, reading=reading))
    with pytest.raises(ValueError, match="reading"):
        social_compliance_score(eps, 0.45, "integral")
