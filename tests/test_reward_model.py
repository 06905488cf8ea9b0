"""Reward network, Bradley-Terry loss, query selection, segments, scripted teacher, LearnedReward."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from crowd_env.config import EnvConfig
from networks.reward import (
    LearnedReward,
    RewardEnsemble,
    batch_features,
    bradley_terry_loss,
    feature_dim,
    label_targets,
    prob_right_better,
    reward_features,
)
from protocol.codec import decode, encode
from protocol.messages import preference_label_message, weights_message
from reward_model.config import RewardModelConfig, TeacherConfig
from reward_model.segments import SegmentBuilder
from reward_model.selection import score_pairs, select_pairs
from reward_model.service import RewardModel
from reward_model.store import LabelStore
from reward_model.teacher import ScriptedTeacher, segment_returns, step_rewards
from runtime.config import ConfigError
from tests.conftest import rollout

ENV = EnvConfig(num_humans=3, history_length=1)


# ------------------------------------------------------------------ Bradley-Terry
def test_bradley_terry_loss_matches_hand_computed_values():
    r0 = torch.tensor([1.0, 0.0, 2.0, 0.0])
    r1 = torch.tensor([0.0, 0.0, 0.0, 3.0])
    # left better, equal returns + left label, equal label, right better
    w = label_targets(["left", "left", "equal", "right"])
    expected = [
        math.log(1 + math.exp(-1.0)),  # -log(e^1 / (e^1 + e^0))
        math.log(2.0),  # -log(1/2)
        -(0.5 * math.log(math.exp(2) / (math.exp(2) + 1)) + 0.5 * math.log(1 / (math.exp(2) + 1))),
        math.log(1 + math.exp(-3.0)),
    ]
    for k in range(4):
        got = float(bradley_terry_loss(r0[k:k + 1], r1[k:k + 1], w[k:k + 1]))
        assert got == pytest.approx(expected[k], rel=1e-5)
    assert float(bradley_terry_loss(r0, r1, w)) == pytest.approx(np.mean(expected), rel=1e-5)
    assert float(prob_right_better(torch.tensor(0.0), torch.tensor(math.log(3.0)))) == pytest.approx(0.75)


def test_ensemble_learns_a_known_synthetic_preference():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    F, L, N, n_train = 6, 5, 1000, 800
    true_w = torch.tensor([0.3, -0.5, 0.2, 0.0, 0.0, 0.0])  # r*(x) = w.x: small enough not to saturate tanh
    feats = torch.from_numpy(rng.normal(size=(N, 2, L, F)).astype(np.float32))
    feats[..., -2:] = torch.tensor([3.0, 0.0])  # outcome switch: far from the goal, not terminal
    valid = torch.ones(N, 2, L)
    ret = (feats @ true_w).sum(-1)
    w = label_targets(["right" if ret[i, 1] > ret[i, 0] else "left" for i in range(N)])
    model = RewardEnsemble(F, members=3, hidden=(32, 32))
    optim = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(40):
        for start in range(0, n_train, 100):
            idx = slice(start, start + 100)
            r = model.segment_returns(feats[idx].flatten(0, 1), valid[idx].flatten(0, 1)).reshape(3, -1, 2)
            loss = sum(bradley_terry_loss(r[m, :, 0], r[m, :, 1], w[idx]) for m in range(3))
            optim.zero_grad()
            loss.backward()
            optim.step()
    test = slice(n_train, N)
    with torch.no_grad():
        r = model.segment_returns(feats[test].flatten(0, 1), valid[test].flatten(0, 1)).mean(0).reshape(-1, 2)
    acc = float(((r[:, 1] > r[:, 0]) == (ret[test, 1] > ret[test, 0])).float().mean())
    assert acc > 0.9


def _one_step(goal_x: float, progress: float, terminated: float = 0.0):
    """Features of one hand-built transition: robot at ``goal_x`` m from its goal, moving ``progress`` m."""
    agents = torch.zeros(1, 1, 4, 5)
    agents[..., 1:, 0] = torch.tensor([1.0, 2.0, 3.0])  # three humans ahead, radius 0.3
    agents[..., 1:, 4] = 0.3
    visible = torch.ones(1, 1, 4)
    robot = torch.tensor([[goal_x, 0.0, 1.0, 0.0, 1.0, 0.3, 1.0, 0.0]])
    next_robot = robot.clone()
    next_robot[0, 0] = goal_x - progress
    return reward_features(agents, visible, robot, torch.tensor([[1.0, 0.0]]), agents, visible, next_robot,
                           torch.tensor([terminated]))


def test_step_reward_sees_the_progress_not_how_far_the_goal_is():
    """Only the outcome switch (last two features) may differ between the same step far from and near the goal."""
    far, near, slower = _one_step(6.0, 0.25), _one_step(1.0, 0.25), _one_step(1.0, 0.125)
    assert torch.equal(far[..., :-2], near[..., :-2])
    assert not torch.equal(near[..., :-2], slower[..., :-2])
    model = RewardEnsemble(far.shape[-1], 2, (8,))
    with torch.no_grad():
        assert torch.equal(model(far), model(near))


def test_terminal_steps_get_the_learned_arrival_and_collision_values():
    model = RewardEnsemble(feature_dim(4), 2, (8,))
    with torch.no_grad():
        model.outcome.copy_(torch.tensor([[5.0, -7.0], [3.0, -9.0]]))
        arrival = _one_step(0.4, 0.25, terminated=1.0)  # ends 0.15 m from the goal: inside the 0.3 m radius
        collision = _one_step(2.0, 0.25, terminated=1.0)
        ordinary = _one_step(0.4, 0.25)
        assert model(arrival).flatten().tolist() == [5.0, 3.0]
        assert model(collision).flatten().tolist() == [-7.0, -9.0]
        assert model.member(1, collision).item() == -9.0
        mlp_out = torch.stack([m(ordinary[..., :-2]) for m in model.members]) * model.output_scale
        assert torch.equal(model(ordinary), mlp_out)  # a step that does not end the episode is the MLP's
        assert abs(model(ordinary)).max() <= model.output_scale


def test_outcome_values_are_learned_from_preferences():
    """Same steps, one segment ends in an arrival, the other in a collision: the arrival value ends up higher."""
    cfg = RewardModelConfig(kind="learned", hidden=(16,), members=2)
    model = RewardModel(cfg, 4, ENV.time_step)
    steps = torch.cat([_one_step(3.0 - 0.25 * t, 0.25) for t in range(4)])
    arrive = torch.cat([steps, _one_step(0.4, 0.25, terminated=1.0)])
    crash = torch.cat([steps, _one_step(2.0, 0.25, terminated=1.0)])
    f = torch.stack([torch.stack([arrive, crash]), torch.stack([crash, arrive])])  # (2 pairs, 2, L, F)
    valid = torch.ones(2, 2, 5)
    w = label_targets(["left", "right"])
    for _ in range(30):
        returns = [model.model.centred_member_returns(m, f.flatten(0, 1), valid.flatten(0, 1)).reshape(-1, 2)
                   for m in range(2)]
        loss = sum(bradley_terry_loss(r[:, 0], r[:, 1], w) for r in returns)
        model.optim.zero_grad()
        loss.backward()
        model.optim.step()
    arrival_value, collision_value = model.model.outcome.detach().mean(0).tolist()
    assert arrival_value - collision_value > 1.0  # 30 steps at outcome_lr 0.03: ~1.8 if both move all the way


def test_label_store_of_another_feature_layout_is_refused(tmp_path):
    from reward_model.store import Label, LabelStore

    store = LabelStore(tmp_path / "labels.sqlite")
    old = np.zeros((5, feature_dim(4) + 3), np.float32)
    store.add(Label("q1", "teacher", "left", False, old, old, np.ones(5, np.float32), np.ones(5, np.float32)))
    store.close()
    with pytest.raises(ValueError, match=r"q1: 35 features, this model reads 32"):
        RewardModel(RewardModelConfig(kind="learned", hidden=(8,)), 4, ENV.time_step,
                    LabelStore(tmp_path / "labels.sqlite")).restore()


# ---------------------------------------------------------------- selection
class FixedEnsemble(RewardEnsemble):
    """Members whose segment returns are given: returns[m, n]."""

    def __init__(self, returns: torch.Tensor) -> None:
        super().__init__(3, members=returns.shape[0], hidden=(1,))
        self.fixed = returns

    def segment_returns(self, features, mask):
        return self.fixed


def test_selection_modes_pick_what_they_should():
    # Segments 0..5. Pair (0, 1): members split (one says 0 much better, one 1) -> disagreement.
    # Pair (2, 3): all members think they are equal -> entropy (coin flip), no disagreement.
    # Pair (4, 5): all members agree 5 is far better -> neither.
    returns = torch.tensor([[4.0, 0.0, 1.0, 1.0, 0.0, 9.0],
                            [0.0, 4.0, 1.0, 1.0, 0.0, 9.0]])
    pairs = np.array([[0, 1], [2, 3], [4, 5]])
    from reward_model.selection import member_probabilities

    probs = member_probabilities(FixedEnsemble(returns), torch.zeros(6, 1, 1), torch.ones(6, 1), pairs)
    assert int(torch.argmax(score_pairs("disagreement", probs))) == 0
    assert int(torch.argmax(score_pairs("entropy", probs))) == 1
    assert int(torch.argmin(score_pairs("entropy", probs))) == 2
    assert int(torch.argmin(score_pairs("disagreement", probs))) != 0

    rng = np.random.default_rng(0)
    model = FixedEnsemble(returns)
    features, valid = torch.zeros(6, 1, 1), torch.ones(6, 1)
    picks = select_pairs("disagreement", 3, model, features, valid, rng, large_batch=20)
    assert len(picks) == 3 and all(set(map(int, p)) == {0, 1} for p in picks)
    picks = select_pairs("entropy", 2, model, features, valid, rng, large_batch=20)
    assert all(set(map(int, p)) == {2, 3} for p in picks)
    picks = select_pairs("uniform", 50, None, features, valid, rng)
    assert len(picks) == 50 and (picks[:, 0] != picks[:, 1]).all() and len({tuple(p) for p in picks}) > 10


# ---------------------------------------------------------------- segments, teacher
def test_segments_follow_episodes_and_pad_their_ends():
    builder = SegmentBuilder(length=5)
    for arrays in rollout(60):
        builder.add(arrays, "a0")
    assert builder.pool
    assert any(seg.steps < 5 for seg in builder.pool)  # episodes ended inside windows: padding is exercised
    for seg in builder.pool:
        k = seg.steps
        assert k >= 1 and seg.valid.tolist() == [1.0] * k + [0.0] * (5 - k)  # valid steps first, then padding
        assert seg.arrays["valid"].tolist() == [1] * k + [0] * (5 - k)  # the wire copy says the same
        assert seg.arrays["agents"].shape == (5, 1, 4, 5) and seg.features.shape == (5, feature_dim(4))
        if k < 5:  # only the last window of an episode is short, and it shows the end
            assert seg.arrays["terminated"][k - 1] or seg.arrays["truncated"][k - 1]
            assert not seg.arrays["terminated"][k:].any()


def test_teacher_ground_truth_and_options():
    cfg = TeacherConfig(progress_weight=1.0, discomfort_weight=2.0, time_penalty=0.05)  # hand-computed below
    seg = {
        "robot": np.array([[3.0, 0, 0, 0, 1, 0.3, 1, 0], [2.0, 0, 0, 0, 1, 0.3, 1, 0]], np.float32),
        "next_robot": np.array([[2.0, 0, 0, 0, 1, 0.3, 1, 0], [0.1, 0, 0, 0, 1, 0.3, 1, 0]], np.float32),
        "next_agents": np.zeros((2, 1, 2, 5), np.float32), "next_visible": np.array([[[1, 1]], [[1, 0]]]),
        "valid": np.array([1, 1]), "terminated": np.array([0, 1]),
    }
    seg["next_agents"][0, 0, 1] = [0.0, 0.9, 0, 0, 0.3]  # surface distance 0.3 m < 0.45 m
    r = step_rewards(seg, cfg)
    assert r[0] == pytest.approx(1.0 - 2.0 * 0.15 - 0.05)
    assert r[1] == pytest.approx(1.9 + 10.0 - 0.05)  # arrived: within a robot radius of the goal
    seg["next_robot"][1, :2] = [1.0, 0.0]  # terminated away from the goal: a collision
    assert step_rewards(seg, cfg)[1] == pytest.approx(-10.0 - 0.05)
    myopic = cfg.replace(gamma=0.5)
    assert segment_returns(seg, myopic) == pytest.approx(0.5 * r[0] - 10.05)

    rational = ScriptedTeacher(TeacherConfig())
    assert rational.label_returns(1.0, 2.0) == "right" and rational.label_returns(2.0, 1.0) == "left"
    assert ScriptedTeacher(TeacherConfig(eps_mistake=0.5, seed=1)).label_returns(0.0, 5.0) in ("left", "right")
    mistakes = ScriptedTeacher(TeacherConfig(eps_mistake=0.3, seed=0))
    flips = sum(mistakes.label_returns(0.0, 1.0) == "left" for _ in range(2000)) / 2000
    assert 0.25 < flips < 0.35
    equal = ScriptedTeacher(TeacherConfig(equal_threshold=0.5))
    assert equal.label_returns(10.0, 10.5) == "equal" and equal.label_returns(1.0, 20.0) == "right"
    skip = ScriptedTeacher(TeacherConfig(skip_threshold=0.5))
    skip.label_returns(10.0, -10.0)
    assert skip.label_returns(0.1, 0.2) == "skip"
    noisy = ScriptedTeacher(TeacherConfig(beta=1.0, seed=0))
    share = sum(noisy.label_returns(0.0, 1.0) == "right" for _ in range(2000)) / 2000
    assert abs(share - 1 / (1 + math.exp(-1))) < 0.04


def test_the_named_teachers_are_b_prefs_and_the_human_like_one_departs_in_every_way():
    """Every named teacher validates; "human" is all of B-Pref's departures from the oracle at once: on pairs
    whose returns differ clearly it is sometimes wrong, on close calls it says equal, near zero it skips."""
    from reward_model.config import NAMED_TEACHERS

    assert set(NAMED_TEACHERS) == {"oracle", "noisy", "mistake", "skip", "equal", "myopic", "human"}
    for name in NAMED_TEACHERS:
        TeacherConfig.named(name).validate()
    assert TeacherConfig.named("oracle") == TeacherConfig()
    assert TeacherConfig.named("noisy", seed=3).beta == 1.0 and TeacherConfig.named("noisy", seed=3).seed == 3
    with pytest.raises(ConfigError, match=r"^teacher: must be one of .*got 'sloppy'"):
        TeacherConfig.named("sloppy")
    human, oracle = ScriptedTeacher(TeacherConfig.named("human", seed=0)), ScriptedTeacher(TeacherConfig())
    rng = np.random.default_rng(0)
    pairs = rng.normal(0.0, 5.0, size=(3000, 2))
    labels = [human.label_returns(a, b) for a, b in pairs]
    truth = [oracle.label_returns(a, b) for a, b in pairs]
    decided = [(h, t) for h, t in zip(labels, truth, strict=True) if h in ("left", "right")]
    wrong = sum(h != t for h, t in decided) / len(decided)
    assert 0.1 < wrong < 0.4, wrong  # mistakes (10 %) and Bradley-Terry noise on close pairs
    assert 0.02 < labels.count("equal") / len(labels) < 0.3
    assert 0.0 < labels.count("skip") / len(labels) < 0.2


# ---------------------------------------------------------------- learned reward
def learner_batch(data: dict[str, np.ndarray]) -> TensorDict:
    """A learner batch (the replay's transitions as the learner samples them) from rollout arrays."""
    B = len(data["action"])
    return TensorDict({
        "agents": torch.from_numpy(data["agents"]), "visible": torch.from_numpy(data["visible"] != 0),
        "robot": torch.from_numpy(data["robot"]), "action": torch.from_numpy(data["action"]),
        "next": {"agents": torch.from_numpy(data["next_agents"]),
                 "visible": torch.from_numpy(data["next_visible"] != 0),
                 "robot": torch.from_numpy(data["next_robot"]), "reward": torch.zeros(B, 1)},
    }, batch_size=[B])


def test_learned_reward_relabels_learner_batches_with_received_weights():
    data = rollout(8)[0]
    B = len(data["action"])
    batch = learner_batch(data)
    source = RewardEnsemble(feature_dim(4), 3, (32, 32))
    reward = LearnedReward(4, 3, (32, 32))
    assert reward.version == 0
    message = decode(encode(weights_message("reward", 3, source.numpy_parameters())))
    assert reward.load(message) and reward.version == 3
    assert not reward.load(decode(encode(weights_message("reward", 2, source.numpy_parameters()))))
    out = reward(batch)
    feats = reward_features(data["agents"], data["visible"], data["robot"], data["action"], data["next_agents"],
                            data["next_visible"], data["next_robot"])
    with torch.no_grad():
        assert torch.allclose(out, source.reward(feats), atol=1e-6)
    assert out.shape == (B, 1) and (out.abs() <= 1).all()
    with pytest.raises(ValueError):
        LearnedReward(4, 3, (16,)).load(message)

    from learner.rewards import RewardFunction

    assert isinstance(reward, RewardFunction)

    # With a step cost, r̂ is standardised with the statistics shipped in the weights (fit on ordinary
    # steps by the reward model), then shifted by the cost.
    terminated = torch.zeros(B, 1, dtype=torch.bool)
    terminated[0] = True
    batch.set(("next", "terminated"), terminated)
    feats = batch_features(batch)
    source.fit_statistics(feats[None], torch.ones(1, B))
    with torch.no_grad():
        ordinary = source(feats[1:]).squeeze(-1)  # (M, B-1): the terminal step does not count
        assert torch.allclose(source.baseline, ordinary.mean(-1))
        assert float(source.scale) == pytest.approx(float((ordinary - source.baseline[:, None]).mean(0).std()))
    costly = LearnedReward(4, 3, (32, 32), step_cost=0.1)
    assert costly.load(decode(encode(weights_message("reward", 4, source.numpy_parameters()))))
    shifted = costly(batch)
    with torch.no_grad():
        raw = source.reward(feats)
    assert torch.allclose(shifted, (raw - source.baseline.mean()) / source.scale - 0.1, atol=1e-5)
    assert float(shifted[1:].mean()) == pytest.approx(-0.1, abs=1e-4)
    assert float(shifted[1:].std()) == pytest.approx(1.0, abs=1e-3)


def test_serial_placement_of_the_reward_model_and_teacher_versions_the_reward():
    """The serial runner's preference roles: RewardModelLoop + TeacherLoop on the in-process channel."""
    from reward_model.server import RewardModelLoop
    from reward_model.sources import InProcessPreferences, TeacherLoop
    from runtime.transport import InProcessHub

    cfg = RewardModelConfig(kind="learned", segment_length=10, first_round_steps=100, round_every_steps=200,
                            queries_per_round=40, train_every_labels=40, train_epochs=5, hidden=(32, 32))
    model = RewardModel(cfg, 4, ENV.time_step)
    hub = InProcessHub(store=None)
    loop = RewardModelLoop(model, hub, report=lambda state, stats: None)
    teacher = TeacherLoop(InProcessPreferences(model, "teacher-0"), cfg.teacher)
    reward = cfg.learned_reward(4)
    weights = hub.weights_source("reward")
    versions = []
    for arrays in rollout(150, random_share=0.0):
        model.add_transitions(arrays, "a0")
        loop.step()
        while teacher.step():
            pass
        message = weights.latest()
        if message is not None and reward.load(message):
            versions.append(reward.version)
    assert versions and versions == sorted(versions) and versions[-1] >= 2
    assert model.stats()["labels"] >= 80 and teacher.counts["accepted"] == model.stats()["labels"]


def test_labels_rejected_with_reasons():
    cfg = RewardModelConfig(segment_length=5, first_round_steps=0, queries_per_round=3, max_offers=1,
                            query_timeout_s=10.0, hidden=(16,))
    model = RewardModel(cfg, 4, 0.25)
    for arrays in rollout(30):
        model.add_transitions(arrays, "a0")
    assert model.maybe_start_round() == 3
    q1 = model.next_query("s1", now=0.0)
    q2 = model.next_query("s2", now=0.0)
    q3 = model.next_query("s3", now=0.0)
    assert {q.type for q in (q1, q2, q3)} == {"preference_query"}
    assert model.next_query("s4", now=1.0).type == "no_query"
    id1, id2 = q1.meta["query_id"], q2.meta["query_id"]

    def submit(qid, label="left", source="s1"):
        return model.submit_label(encode(preference_label_message(qid, source, label))).meta

    assert submit(id1)["accepted"]
    assert submit(id1, "right")["reason"] == "duplicate"  # the same labeller again
    second = submit(id1, "right", "s2")  # another labeller: kept as a second opinion, not trained on
    assert second["accepted"] and second["reason"] == "second_opinion"
    assert submit(id1, "left", "s2")["reason"] == "duplicate"
    assert submit("q-never-issued")["reason"] == "unknown"
    bad = model.submit_label(b"this is not a frame").meta
    assert not bad["accepted"] and bad["reason"] == "malformed" and "bad_magic" in bad["detail"]
    frame = bytearray(encode(preference_label_message(id2, "s2", "left")))
    frame[frame.index(b'"left"'):frame.index(b'"left"') + 6] = b'"lfet"'
    bad = model.submit_label(bytes(frame)).meta
    assert bad["reason"] == "malformed" and "label" in bad["detail"]
    model.next_query("s5", now=100.0)  # past the deadline with max_offers=1: q2, q3 expire
    assert submit(id2, source="s2")["reason"] == "expired"
    assert model.stats()["rejected_duplicate"] == 2 and model.stats()["labels"] == 1
    labels = model.store.labels()
    assert [(lab.query_id, lab.source, lab.label) for lab in labels] == [(id1, "s1", "left")]


def test_unanswered_queries_are_reoffered_then_expire_and_budget_holds():
    cfg = RewardModelConfig(segment_length=5, first_round_steps=0, queries_per_round=2, max_offers=2,
                            query_timeout_s=10.0, max_feedback=3, hidden=(16,))
    model = RewardModel(cfg, 4, 0.25)
    for arrays in rollout(30):
        model.add_transitions(arrays, "a0")
    assert model.maybe_start_round() == 2
    first = model.next_query("slow", now=0.0)
    assert first.meta["offer"] == 1
    model.next_query("other", now=0.0)
    assert model.next_query("third", now=5.0).type == "no_query"  # both out, none timed out yet
    again = model.next_query("fast", now=11.0)  # the first one timed out: offered again, to someone else
    assert again.meta["query_id"] == first.meta["query_id"] and again.meta["offer"] == 2
    ack = model.submit_label(encode(preference_label_message(first.meta["query_id"], "slow", "left")))
    assert ack.meta["accepted"]  # the late answer of the first source still counts: the query is live
    assert model.next_query("x", now=30.0).meta["offer"] == 2  # the second query, re-offered too
    model.next_query("y", now=41.0)  # ... and unanswered again: its two offers are spent
    assert model.stats()["expired_queries"] == 1 and model.live == 0
    model._next_round_at = 0
    assert model.maybe_start_round() == 2 and model.budget_left() == 0  # 1 label + 2 live = max_feedback 3


def _fed_model(**fields) -> RewardModel:
    """A small reward model (one 16-unit member, no held-out split) fed 40 steps of 4 environments."""
    cfg = RewardModelConfig(**{"segment_length": 5, "hidden": (16,), "holdout_fraction": 0.0, "train_epochs": 2,
                               "members": 1, **fields})
    model = RewardModel(cfg, 4, 0.25)
    for arrays in rollout(40):
        model.add_transitions(arrays, "a0")
    return model


def test_a_walk_away_holds_the_first_version_only_until_the_rounds_deadline():
    """One person holds a query of the first round and walks away: before, the first version waited until that
    query had used all its offers (max_offers x query_timeout_s: 90 s by default) while the learner waited for it;
    now the round trains with what it has at round_deadline_s, and the held query is re-offered on time by the
    service loop itself (no other source need ask)."""
    model = _fed_model(first_round_steps=0, queries_per_round=4, query_timeout_s=30.0, max_offers=3,
                       round_deadline_s=5.0)
    assert model.maybe_start_round(now=0.0) == 4
    held = model.next_query("walks-away", now=0.0)  # opened, never answered
    for _ in range(3):
        q = model.next_query("teacher", now=0.0)
        assert model.submit_label(encode(preference_label_message(q.meta["query_id"], "teacher", "left"))).meta[
            "accepted"]
    assert model.maybe_train(now=4.9) is None  # the round is still open, its deadline not reached
    weights = model.maybe_train(now=5.0)
    assert weights is not None and model.version == 1  # trained on the 3 labels it has
    assert model.maybe_train(now=6.0) is None  # one deadline training per round
    model.maybe_train(now=30.0)  # the service loop's pass: the held query is back in the queue, on time
    assert model.stats()["ready_queries"] == 1 and model.stats()["live_queries"] == 1
    again = model.next_query("someone-else", now=30.5)
    assert again.meta["query_id"] == held.meta["query_id"] and again.meta["offer"] == 2


def test_a_round_can_be_queued_ahead_of_the_step_the_learner_waits_at():
    """reward.round_lead_steps: people get the first round's queries before the learner stops for its reward."""
    base = dict(segment_length=5, first_round_steps=10_000, queries_per_round=2, hidden=(16,))
    late, early = (RewardModel(RewardModelConfig(**base, round_lead_steps=lead), 4, 0.25) for lead in (0, 9_900))
    for arrays in rollout(40):
        late.add_transitions(arrays, "a0")
        early.add_transitions(arrays, "a0")
    assert late.env_steps < 10_000 and early.env_steps >= 100
    assert late.maybe_start_round() == 0 and early.maybe_start_round(now=0.0) == 2
    q = early.next_query("alice", now=0.0)
    assert early.maybe_train(now=100.0) is None  # its deadline runs from the due step, not from the head start
    early.observe_run_steps(10_000)
    assert early.maybe_train(now=101.0) is None  # due now: the deadline starts, whether or not labels came yet
    early.submit_label(encode(preference_label_message(q.meta["query_id"], "alice", "left")))
    assert early.maybe_train(now=130.9) is None and early.maybe_train(now=131.0) is not None


def test_the_next_round_queued_ahead_does_not_hold_off_the_first_rounds_deadline():
    """Rounds every 2,500 steps, queued 1,500 ahead, the first due at 4,000 (the quick preset's figures): the next
    round was counted from the step the first was queued at, so it was queued at 3,600 with a due step of 5,100
    that replaced the first's; the learner waited at 4,000 with the actors paused, 5,100 never came, and the first
    version waited for every query of the round (119 s with two people in bench/web_labelling.py)."""
    model = _fed_model(first_round_steps=4_000, unsupervised_steps=0, round_lead_steps=1_500,
                       round_every_steps=2_500, queries_per_round=4, round_deadline_s=5.0)
    model.observe_run_steps(2_600)
    assert model.maybe_start_round(now=0.0) == 4  # the first round, queued ahead of its step
    q = model.next_query("alice", now=0.0)
    assert model.submit_label(encode(preference_label_message(q.meta["query_id"], "alice", "left"))).meta["accepted"]
    model.observe_run_steps(3_700)
    model.maybe_start_round(now=1.0)  # the next round is counted from 4,000: not yet in its lead window
    assert model.stats()["rounds"] == 1
    model.observe_run_steps(4_008)  # the learner waits here; the actors pause
    assert model.maybe_train(now=2.0) is None  # due: the deadline starts
    assert model.maybe_train(now=6.9) is None and model.maybe_train(now=7.0) is not None  # trains with 1 label
    assert model.version == 1


def test_a_round_answered_in_full_leaves_no_deadline_for_the_next_rounds_first_label():
    """Round 1 is answered at once and trains; round 2 is queued later: its first label must not train a version
    on one label through round 1's deadline, which was still armed (its deadline starts at its own due step)."""
    model = _fed_model(first_round_steps=0, round_every_steps=1_000, queries_per_round=3, train_every_labels=3,
                       round_deadline_s=5.0)

    def answer(now: float) -> None:
        q = model.next_query("teacher", now=now)
        assert model.submit_label(encode(preference_label_message(q.meta["query_id"], "teacher", "left"))).meta[
            "accepted"]

    model.observe_run_steps(model.env_steps)  # the run's step count, from the start (as the replay's status)
    assert model.maybe_start_round(now=0.0) == 3
    for _ in range(3):
        answer(0.5)
    assert model.maybe_train(now=1.0) is not None and model.version == 1  # the whole round: trained at once
    model.observe_run_steps(model.env_steps + 1_000)
    assert model.maybe_start_round(now=200.0) == 3  # round 2, due now: its deadline runs 200 -> 205
    answer(201.0)
    assert model.maybe_train(now=201.5) is None  # one label: neither its deadline nor train_every_labels yet
    assert model.maybe_train(now=205.0) is not None and model.version == 2  # its own deadline, with what it has


def test_labels_carry_who_gave_them_and_people_are_compared(tmp_path):
    """A label is stored under the sender its key names (a forged source_id is refused as ``key``) and the person
    behind a source serving several; other people's labels of a labelled query are second opinions, and the status
    reports labels per person, their agreement with each other and with the teacher's ground truth."""
    cfg = RewardModelConfig(segment_length=5, first_round_steps=0, queries_per_round=6, hidden=(16,))
    store = LabelStore(tmp_path / "labels.sqlite")
    model = RewardModel(cfg, 4, 0.25, store)
    for arrays in rollout(40):
        model.add_transitions(arrays, "a0")
    model.maybe_start_round()
    queries = [model.next_query("web-0") for _ in range(3)]
    ids = [q.meta["query_id"] for q in queries]
    truths = [model._truth(model.queries[i]) for i in ids]

    def submit(qid, label, source="web-0", labeller="", sender="web-0"):
        return model.submit_label(encode(preference_label_message(qid, source, label, labeller)), sender=sender).meta

    forged = submit(ids[0], "left", source="teacher-0")
    assert not forged["accepted"] and forged["reason"] == "key" and "'teacher-0'" in forged["detail"]
    flip = {"left": "right", "right": "left", "equal": "left"}
    assert submit(ids[0], truths[0], labeller="alice")["detail"] == "stored from alice@web-0"
    assert submit(ids[1], flip[truths[1]], labeller="bob")["accepted"]
    assert submit(ids[0], truths[0], labeller="bob")["reason"] == "second_opinion"  # bob agrees with alice on 0
    assert submit(ids[0], "left", labeller="bob")["reason"] == "duplicate"
    stats = model.stats()
    assert stats["labels/alice@web-0"] == 1 and stats["labels/bob@web-0"] == 1 and stats["labellers"] == 2
    assert stats["opinions/bob@web-0"] == 1 and stats["shared_queries"] == (1 if truths[0] != "equal" else 0)
    if truths[0] != "equal":
        assert stats["people_agreement"] == 1.0 and stats["agreement/alice@web-0"] == 1.0
        assert stats["teacher_agreement/alice@web-0"] == 1.0
    if truths[1] != "equal" and truths[0] != "equal":
        assert stats["teacher_agreement/bob@web-0"] == 0.5  # wrong on his own, right on the shared one
    store.close()
    reloaded = RewardModel(cfg, 4, 0.25, LabelStore(tmp_path / "labels.sqlite"))
    reloaded.restore()  # who labelled what, and the second opinions, survive a restart
    assert {lab.who for lab in reloaded.labels} == {"alice@web-0", "bob@web-0"}
    assert reloaded.people() == model.people()
    assert reloaded.submit_label(encode(preference_label_message(ids[0], "web-0", "left", "alice")),
                                 sender="web-0").meta["reason"] == "duplicate"


def test_a_label_store_from_before_the_labeller_columns_opens_and_keeps_its_labels(tmp_path):
    import sqlite3

    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.executescript("""CREATE TABLE labels (query_id TEXT PRIMARY KEY, source TEXT NOT NULL, label TEXT NOT NULL,
        created REAL NOT NULL, holdout INTEGER NOT NULL, length INTEGER NOT NULL, dim INTEGER NOT NULL,
        features0 BLOB NOT NULL, features1 BLOB NOT NULL, valid0 BLOB NOT NULL, valid1 BLOB NOT NULL);""")
    f = np.zeros((2, 3), "<f4").tobytes()
    v = np.ones(2, "<f4").tobytes()
    db.execute("INSERT INTO labels VALUES ('q1', 'teacher-0', 'left', 1.0, 0, 2, 3, ?, ?, ?, ?)", (f, f, v, v))
    db.commit()
    db.close()
    labels = LabelStore(path).labels()
    assert [(lab.query_id, lab.who, lab.truth) for lab in labels] == [("q1", "teacher-0", "")]


# ------------------------------------------------------------------ PEBBLE pre-training
def test_knn_log_distance_matches_hand_computed_values():
    from networks.exploration import knn_log_distance

    points = torch.tensor([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    # 1st neighbours: 1, 1, 2 (to x=1), 4 (to (3, 0)); 2nd: 3, 2, 3, sqrt(20) (to (1, 0)).
    assert torch.allclose(knn_log_distance(points, 1), torch.log(1 + torch.tensor([1.0, 1.0, 2.0, 4.0])))
    assert torch.allclose(knn_log_distance(points, 2), torch.log(1 + torch.tensor([3.0, 2.0, 3.0, 20**0.5])))
    with pytest.raises(ValueError, match="B > k"):
        knn_log_distance(points, 4)


def _batch(data: dict[str, np.ndarray]) -> TensorDict:
    B = len(data["action"])
    return TensorDict({
        "agents": torch.from_numpy(data["agents"]), "visible": torch.from_numpy(data["visible"] != 0),
        "robot": torch.from_numpy(data["robot"]), "action": torch.from_numpy(data["action"]),
        "next": {"agents": torch.from_numpy(data["next_agents"]),
                 "visible": torch.from_numpy(data["next_visible"] != 0),
                 "robot": torch.from_numpy(data["next_robot"]), "reward": torch.zeros(B, 1),
                 "terminated": torch.zeros(B, 1, dtype=torch.bool), "done": torch.zeros(B, 1, dtype=torch.bool)},
    }, batch_size=[B])


def test_state_entropy_reward_pays_the_unusual_state_most():
    from networks.exploration import StateEntropyReward

    data = rollout(1, num_envs=16)[0]
    crowd = {k: np.repeat(v[:1], 16, axis=0).copy() for k, v in data.items()}  # 16 copies of one state ...
    crowd["next_robot"][-1, :2] += 3.0  # ... and one whose goal is 3 m elsewhere
    crowd["next_robot"][:-1, :2] += np.random.default_rng(0).normal(0, 0.01, (15, 2)).astype(np.float32)
    reward_fn = StateEntropyReward(k=3)
    reward = reward_fn(_batch(crowd))
    assert reward.shape == (16, 1) and torch.isfinite(reward).all()
    assert int(reward.argmax()) == 15 and float(reward[15]) > float(reward[:15].max()) + 2.0
    assert abs(float(reward.mean())) < 1e-4  # centred: no pay for merely staying alive
    same = {k: np.repeat(v[:1], 16, axis=0).copy() for k, v in data.items()}
    fresh = StateEntropyReward(k=3)
    assert torch.isfinite(fresh(_batch(same))).all() and fresh.std is None  # a degenerate batch sets no scale
    assert (StateEntropyReward()(_batch({k: v[:2] for k, v in data.items()})) == 0).all()  # too few states


def test_pebble_exploration_reward_until_the_first_weights_then_critic_reset():
    from learner.agent import SacAgent
    from networks.exploration import StateEntropyReward

    cfg = RewardModelConfig(kind="learned", hidden=(32, 32), unsupervised_steps=500)
    reward = cfg.learned_reward(4)
    assert isinstance(reward.exploration, StateEntropyReward)
    assert RewardModelConfig(kind="learned").learned_reward(4).exploration is None
    batch = _batch(rollout(8, num_envs=16)[-1])
    before = reward(batch)
    assert reward.version == 0 and before.abs().sum() > 0  # intrinsic, not the zeros of a plain LearnedReward
    source = RewardEnsemble(feature_dim(4), 3, (32, 32))
    assert reward.load(decode(encode(weights_message("reward", 1, source.numpy_parameters()))))
    with torch.no_grad():
        expected = source.reward(reward_features(*(batch.get(k) for k in ("agents", "visible", "robot", "action")),
                                                 *(batch.get(("next", k)) for k in ("agents", "visible", "robot")),
                                                 batch.get(("next", "terminated"))))
    after = reward(batch)  # a fresh ensemble ships baseline 0, scale 1
    assert torch.allclose(after, (expected - cfg.step_cost) * cfg.sac_scale, atol=1e-5)
    assert cfg.resets_critic_on(0, 1) and not cfg.resets_critic_on(1, 2)
    assert not RewardModelConfig(kind="learned").resets_critic_on(0, 1)  # no pre-training, nothing to forget
    assert not RewardModelConfig(unsupervised_steps=10, reset_critic=False).resets_critic_on(0, 1)

    agent = SacAgent(ENV)
    agent.update(batch)  # Adam has moments for every critic parameter now
    q_key = next(iter(agent.loss.qvalue_network_params.keys(True, True)))
    q_before = agent.loss.qvalue_network_params.get(q_key).detach().clone()
    encoder_before = [p.detach().clone() for p in agent.encoder.parameters()]
    actor_before = [p.detach().clone() for p in agent.actor_params]
    agent.reset_critic()
    q_after = agent.loss.qvalue_network_params.get(q_key)
    assert not torch.equal(q_before, q_after)
    assert torch.equal(q_after, agent.loss.target_qvalue_network_params.get(q_key))
    assert all(torch.equal(a, b) for a, b in zip(encoder_before, agent.encoder.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(actor_before, agent.actor_params, strict=True))
    # The heads' Adam moments are gone, the encoder's kept (each group lives in one flat tensor: learner.flat).
    heads, encoder = agent.critic_optim.param_groups[0]["params"]
    assert heads not in agent.critic_optim.state
    assert float(agent.critic_optim.state[encoder]["exp_avg_sq"].abs().sum()) > 0
    agent.set_reward_function(reward)
    q_reset = q_after.detach().clone()
    assert math.isfinite(agent.update(batch)["loss_qvalue"])
    assert not torch.equal(q_reset, agent.loss.qvalue_network_params.get(q_key))  # the heads train on


def test_first_feedback_round_waits_for_pebble_pre_training():
    cfg = RewardModelConfig(kind="learned", segment_length=10, first_round_steps=50, unsupervised_steps=400,
                            queries_per_round=10, hidden=(32, 32))
    model = RewardModel(cfg, 4, ENV.time_step)
    rounds_at = []
    for arrays in rollout(130, num_envs=4):
        model.add_transitions(arrays, "a")
        if model.maybe_start_round():
            rounds_at.append(model.env_steps)
    assert rounds_at and rounds_at[0] >= 400


def test_restarted_reward_model_with_labels_skips_the_pre_training_wait(tmp_path):
    from reward_model.store import LabelStore

    cfg = RewardModelConfig(kind="learned", segment_length=5, first_round_steps=0, unsupervised_steps=100_000,
                            round_every_steps=40, queries_per_round=4, hidden=(16,))
    model = RewardModel(cfg.replace(unsupervised_steps=0), 4, ENV.time_step, LabelStore(tmp_path / "l.sqlite"))
    for arrays in rollout(30):
        model.add_transitions(arrays, "a0")
    assert model.maybe_start_round() == 4
    query = model.next_query("t")
    assert model.submit_label(encode(preference_label_message(query.meta["query_id"], "t", "left"))).meta["accepted"]
    model.store.close()

    restarted = RewardModel(cfg, 4, ENV.time_step, LabelStore(tmp_path / "l.sqlite"))
    assert restarted.restore() and len(restarted.labels) == 1
    rounds_at = []
    for arrays in rollout(30, seed=1):
        restarted.add_transitions(arrays, "a0")
        if restarted.maybe_start_round():
            rounds_at.append(restarted.env_steps)
    assert rounds_at and rounds_at[0] <= 60  # round_every_steps, not unsupervised_steps
    restarted.store.close()


def test_checkpoint_keeps_the_reward_version_while_a_resumed_learner_waits_for_weights(tmp_path):
    from learner.agent import SacAgent
    from learner.checkpoint import load_checkpoint
    from learner.rewards import ConstantReward

    trained = SacAgent(ENV, reward_fn=ConstantReward(0.0, version=3))
    trained.save_checkpoint(tmp_path / "a.pt")
    resumed = SacAgent(ENV, reward_fn=RewardModelConfig(kind="learned", hidden=(16,)).learned_reward(4, 3))
    assert resumed.load_checkpoint(tmp_path / "a.pt")["reward_version"] == 3
    resumed.save_checkpoint(tmp_path / "b.pt")  # no reward weights yet (version 0): still "trained on v3"
    assert load_checkpoint(tmp_path / "b.pt")["reward_version"] == 3


def test_training_returns_are_centred_on_ordinary_steps():
    """Padding after an episode's end is worth an average step: length alone cannot make a segment worse."""
    torch.manual_seed(0)
    model = RewardEnsemble(5, 2, (8,))
    features = torch.randn(3, 4, 5)
    features[..., -1] = 0.0
    features[0, 1, -1] = 1.0  # segment 0 ends (terminal step) at t = 1, then padding
    mask = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 0.0]])
    with torch.no_grad():
        r = model.member(1, features).squeeze(-1)
    ordinary = mask.clone()
    ordinary[0, 1] = 0.0
    centre = (r * ordinary).sum() / ordinary.sum()
    got = model.centred_member_returns(1, features, mask)
    assert torch.allclose(got, ((r - centre) * mask).sum(-1), atol=1e-6)
    model.fit_statistics(features, mask)
    with torch.no_grad():
        assert float((model.standardised(features).squeeze(-1)[ordinary.bool()]).mean()) == pytest.approx(0, abs=1e-5)
        assert torch.allclose(model.segment_returns(features, mask)[1], got, atol=1e-5)  # stats of the same data


def test_first_reward_model_waits_for_its_round_to_be_answered():
    cfg = RewardModelConfig(kind="learned", segment_length=5, first_round_steps=0, queries_per_round=4,
                            train_every_labels=100, hidden=(16,))
    model = RewardModel(cfg, 4, ENV.time_step)
    for arrays in rollout(30):
        model.add_transitions(arrays, "a0")
    assert model.maybe_start_round() == 4
    for n in range(4):
        query = model.next_query("t")
        model.submit_label(encode(preference_label_message(query.meta["query_id"], "t", "left")))
        weights = model.maybe_train()
        assert (weights is None) == (n < 3), n  # not on 1, 2 or 3 labels: on the whole round
    assert model.version == 1


def _first_round(cfg: RewardModelConfig, steps: int = 200, invert: bool = False) -> RewardModel:
    """A reward model after its first round: rollout segments, one uniform round, scripted-teacher labels
    (``invert``: each decided label swapped, a labeller who wants the opposite)."""
    model = RewardModel(cfg, 4, ENV.time_step)
    for arrays in rollout(steps, seed=3):
        model.add_transitions(arrays, "a0")
    assert model.maybe_start_round() == cfg.queries_per_round
    teacher = ScriptedTeacher(TeacherConfig())
    for _ in range(cfg.queries_per_round):
        query = model.next_query("t")
        label = teacher.label(query.arrays)
        if invert:
            label = {"left": "right", "right": "left"}.get(label, label)
        model.submit_label(encode(preference_label_message(query.meta["query_id"], "t", label)))
    assert model.maybe_train() is not None and model.version == 1
    return model


def test_after_the_first_round_arrival_pays_and_collision_costs():
    """Labels that prefer arriving and punish colliding give arrival > 0 > collision (in std of an ordinary
    step) after the very first round, with the outcome prior (the default)."""
    cfg = RewardModelConfig(kind="learned", segment_length=10, first_round_steps=0, queries_per_round=30,
                            train_every_labels=30, hidden=(32, 32), train_epochs=5)
    model = _first_round(cfg)
    margin = cfg.outcome_prior_margin
    assert model.arrival_value >= margin - 1e-4 and model.collision_value <= -margin + 1e-4, (
        model.arrival_value, model.collision_value)
    assert model.stats()["arrival_value"] == model.arrival_value  # what status / the supervisor shows


def test_status_reports_teacher_agreement_on_the_newest_segments(caplog):
    """teacher_agreement ranks the newest segments with r̂ against the teacher's ground truth: high for a
    model fit to the teacher's labels, low for one fit to their opposite, which also pays arriving less than
    an ordinary step and is warned about (no outcome prior here to hold the signs)."""
    cfg = RewardModelConfig(kind="learned", segment_length=10, first_round_steps=0, queries_per_round=60,
                            train_every_labels=60, hidden=(32, 32), train_epochs=50, outcome_prior=False)
    assert math.isnan(RewardModel(cfg, 4, ENV.time_step).stats().get("teacher_agreement", math.nan))
    fit = _first_round(cfg)
    inverted = _first_round(cfg, invert=True)
    assert math.isnan(fit.teacher_agreement)  # measured once the new version is out (RewardModelLoop), not before
    fit.measure_teacher_agreement(), inverted.measure_teacher_agreement()
    good, bad = fit.stats()["teacher_agreement"], inverted.stats()["teacher_agreement"]
    assert good > 0.7 and bad < 0.4, (good, bad)
    assert "disagrees with the teacher on terminal outcomes" in caplog.text  # the inverted one pays collisions
    fit.cfg = cfg.replace(agreement_segments=0)
    assert math.isnan(fit.measure_teacher_agreement()) and "teacher_agreement" not in fit.stats()


def test_the_outcome_prior_is_what_sets_unseen_outcomes():
    """Segments without a single terminal step say nothing about arrivals and collisions: eq. 19 alone leaves
    both values where they started (the learner would pay an arrival like an average step); the prior
    places them on the right side of an ordinary step."""
    cfg = RewardModelConfig(kind="learned", segment_length=5, first_round_steps=0, queries_per_round=8,
                            train_every_labels=8, hidden=(16,), train_epochs=3)
    ordinary = [torch.cat([_one_step(4.0 - 0.2 * t, p) for t in range(5)]) for p in (0.25, 0.1, 0.0, -0.1)]
    f = torch.stack([torch.stack([ordinary[i], ordinary[(i + 1) % 4]]) for i in range(4)])  # (4 pairs, 2, 5, F)
    valid = torch.ones(4, 2, 5)
    for prior in (False, True):
        model = RewardModel(cfg.replace(outcome_prior=prior), 4, ENV.time_step)
        model._dataset = lambda holdout, f=f, valid=valid: None if holdout else (f, valid, label_targets(["left"] * 4))
        model.train()
        if prior:
            assert model.arrival_value >= cfg.outcome_prior_margin - 1e-4
            assert model.collision_value <= -cfg.outcome_prior_margin + 1e-4
        else:
            assert torch.equal(model.model.outcome.detach(), torch.zeros(cfg.members, 2))


def test_a_restarted_reward_model_serves_its_last_version_at_once(tmp_path):
    """The published weights live in the label store: a restart serves them before any retraining."""
    from reward_model.store import LabelStore

    cfg = RewardModelConfig(kind="learned", segment_length=10, first_round_steps=0, queries_per_round=30,
                            train_every_labels=30, hidden=(32, 32), train_epochs=5)
    model = RewardModel(cfg, 4, ENV.time_step, LabelStore(tmp_path / "labels.sqlite"))
    for arrays in rollout(200, seed=3):
        model.add_transitions(arrays, "a0")
    model.maybe_start_round()
    teacher = ScriptedTeacher(TeacherConfig())
    for _ in range(30):
        query = model.next_query("t")
        model.submit_label(encode(preference_label_message(query.meta["query_id"], "t", teacher.label(query.arrays))))
    published = model.maybe_train()
    model.save()
    assert not (tmp_path / "labels.sqlite-wal").stat().st_size  # the write-ahead log folded into the file
    model.store.close()

    restarted = RewardModel(cfg, 4, ENV.time_step, LabelStore(tmp_path / "labels.sqlite"))
    assert restarted.version == 0 and restarted.restore() and not restarted.restore()
    assert restarted.version == 1 and restarted.latest_weights is not None
    assert restarted.latest_weights.meta == published.meta
    for name, value in published.arrays.items():
        assert np.array_equal(restarted.latest_weights.arrays[name], value)
        assert np.array_equal(restarted.model.state_dict()[name].numpy(), value)
    assert restarted.arrival_value == model.arrival_value
    assert restarted.maybe_train() is None  # nothing new to learn from: no retraining round
    restarted.store.close()


def test_outcome_dominance_makes_colliding_worse_and_arriving_better_than_any_continuation():
    """SAC's learned reward with outcome dominance: whatever r̂ says about ordinary steps, no discounted
    sum of them over an episode reaches a collision's or an arrival's value."""
    from navistar.training import TrainConfig

    # the worst-case bound (outcome_bound null): the guarantee holds for any r̂
    cfg = TrainConfig.quick().with_overrides(["env.num_humans=3", "reward.kind=learned", "reward.hidden=[16]",
                                              "reward.outcome_bound=null"])
    horizon = cfg.discounted_horizon
    reward = cfg.reward.learned_reward(4, discounted_horizon=horizon)
    source = RewardEnsemble(feature_dim(4), 3, (16,), output_scale=10.0)
    with torch.no_grad():
        source.outcome.copy_(torch.tensor([[0.5, 0.2]] * 3))  # a weak r̂: arrival and collision barely apart
        source.scale.fill_(0.05)  # ... and ordinary steps spread wide in std units (|r̂| up to 200 std)
    assert reward.load(decode(encode(weights_message("reward", 1, source.numpy_parameters()))))
    data = rollout(8)[0]
    steps = {"arrival": _one_step(0.4, 0.25, terminated=1.0), "collision": _one_step(2.0, 0.25, terminated=1.0)}
    with torch.no_grad():
        r = {k: float(reward.model.standardised(f)) for k, f in steps.items()}
        assert r["arrival"] < 20 and r["collision"] > -20  # r̂ alone: a collision is no worse than a bad step
    B = len(data["action"])
    batch = learner_batch(data)
    batch.set(("next", "terminated"), torch.zeros(B, 1, dtype=torch.bool))
    ordinary = reward(batch)
    scale, outcome = cfg.reward.sac_scale, (cfg.reward.step_clip * horizon + 1.0) * cfg.reward.sac_scale
    assert float(ordinary.abs().max()) <= cfg.reward.step_clip * scale + 1e-6  # clipped, then scaled
    assert float(ordinary.abs().max()) * horizon < outcome  # no continuation adds up to an outcome
    # Terminal steps of the same batch: relabelled as arrival (goal reached) or collision.
    batch.set(("next", "terminated"), torch.ones(B, 1, dtype=torch.bool))
    feats = batch_features(batch)
    arrived = feats[..., -2:-1] < 1.0
    terminal = reward(batch)
    assert (terminal[arrived] >= outcome - 1e-4).all() and (terminal[~arrived] <= -outcome + 1e-4).all()


def test_outcome_scaling_ratio_keeps_the_learned_ratio_of_collision_to_arrival_beyond_the_bound():
    """clamp hands SAC +-bound for any learned outcomes inside it; ratio scales both by one factor, so a
    collision the model found 1.5x as bad as an arrival is good stays 1.5x; a sign error falls back to clamp."""
    from navistar.training import TrainConfig

    # first with the worst-case bound (outcome_bound null), then with an explicit one (below)
    cfg = TrainConfig.quick().with_overrides(["env.num_humans=3", "reward.kind=learned", "reward.hidden=[16]",
                                              "reward.outcome_bound=null"])
    horizon = cfg.discounted_horizon
    bound = cfg.reward.step_clip * horizon + 1.0

    def sac_outcomes(scaling: str, arrival: float, collision: float, **changes) -> tuple[float, float]:
        reward = cfg.reward.replace(outcome_scaling=scaling, **changes).learned_reward(4, discounted_horizon=horizon)
        source = RewardEnsemble(feature_dim(4), 3, (16,), output_scale=10.0)
        with torch.no_grad():
            source.outcome.copy_(torch.tensor([[arrival, collision]] * 3))  # baseline 0, scale 1: std units
        assert reward.load(decode(encode(weights_message("reward", 1, source.numpy_parameters()))))
        batch = learner_batch(rollout(8)[0])
        batch.set(("next", "terminated"), torch.ones(len(batch), 1, dtype=torch.bool))
        next_robot = batch.get(("next", "robot")).clone()
        next_robot[::2, :2] = 0.0  # every other step ends at its goal (the goal is at the robot's frame origin)
        batch.set(("next", "robot"), next_robot)
        arrived = (batch_features(batch)[..., -2:-1] < 1.0).squeeze(-1)
        assert arrived.any() and (~arrived).any()
        terminal = reward(batch).squeeze(-1) / cfg.reward.sac_scale
        assert torch.allclose(terminal[arrived], terminal[arrived][0]), "one arrival value per version"
        assert (float(terminal[arrived][0]), float(terminal[~arrived][0])) == pytest.approx(reward.outcome_values())
        return float(terminal[arrived][0]), float(terminal[~arrived][0])

    assert sac_outcomes("clamp", 24.0, -36.0) == pytest.approx((bound, -bound), rel=1e-5)
    assert sac_outcomes("ratio", 24.0, -36.0) == pytest.approx((bound, -1.5 * bound), rel=1e-5)
    assert sac_outcomes("ratio", 36.0, -24.0) == pytest.approx((1.5 * bound, -bound), rel=1e-5)
    assert sac_outcomes("ratio", 1.0, -100.0) == pytest.approx((bound, -4.0 * bound), rel=1e-5)  # the cap
    assert sac_outcomes("ratio", 2.0 * bound, -3.0 * bound) == pytest.approx((2 * bound, -3 * bound), rel=1e-5)
    assert sac_outcomes("ratio", 24.0, 5.0) == pytest.approx((bound, -bound), rel=1e-5)  # a sign error: clamp
    # An explicit outcome_bound replaces the worst-case one; the learned values beyond it are kept.
    assert sac_outcomes("clamp", 24.0, -36.0, outcome_bound=30.0) == pytest.approx((30.0, -36.0), rel=1e-5)
    assert sac_outcomes("ratio", 12.0, -18.0, outcome_bound=30.0) == pytest.approx((30.0, -45.0), rel=1e-5)
    assert sac_outcomes("ratio", 1.0, -100.0, outcome_bound=30.0) == pytest.approx((30.0, -120.0), rel=1e-5)
    with pytest.raises(ConfigError, match="outcome_bound"):
        cfg.with_overrides(["reward.outcome_bound=-1"])
