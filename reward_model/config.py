"""Configuration of preference learning: the reward model, query schedule, sources and scripted teacher."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import field
from typing import TYPE_CHECKING, Literal

from runtime.config import Config, ConfigError, doc

if TYPE_CHECKING:
    from networks.exploration import Pretraining


@dataclasses.dataclass(frozen=True)
class TeacherConfig(Config):
    """Scripted teacher: social ground-truth return and B-Pref's teacher options (docs/reward_model.md).

    The defaults rank, per step on the quick scenario: ORCA +0.065 > standing still -0.106 > driving
    straight at the goal -0.276. The first defaults (progress 1, time 0.05, discomfort 2) ranked standing
    still first (-0.062 vs ORCA -0.19), and SAC on the learned reward stopped moving.
    """

    progress_weight: float = field(default=2.0, metadata=doc("ground truth per metre of progress toward the goal"))
    success_bonus: float = field(default=10.0, metadata=doc("ground truth for reaching the goal"))
    collision_penalty: float = field(default=10.0, metadata=doc("ground-truth penalty for a collision"))
    discomfort_dist: float = field(
        default=0.45, metadata=doc("d_u (m): separation below which a step is uncomfortable (paper's social score)")
    )
    discomfort_weight: float = field(
        default=1.0, metadata=doc("penalty per step and metre of intrusion below discomfort_dist")
    )
    time_penalty: float = field(default=0.1, metadata=doc("ground-truth cost of every step (time)"))
    beta: float = field(default=0.0, metadata=doc("Bradley-Terry rationality; <= 0 = perfectly rational"))
    gamma: float = field(default=1.0, metadata=doc("myopia: step t of L weighs gamma^(L-1-t); 1 = not myopic"))
    eps_mistake: float = field(default=0.0, metadata=doc("probability of flipping a label"))
    skip_threshold: float = field(
        default=0.0, metadata=doc("skip when both |returns| < this x mean |segment return|; 0 = never")
    )
    equal_threshold: float = field(
        default=0.0, metadata=doc("label equal when |R0 - R1| < this x mean |segment return|; 0 = never")
    )
    seed: int = field(default=0, metadata=doc("teacher RNG seed (noise, mistakes)"))

    @classmethod
    def named(cls, name: str, **changes: object) -> TeacherConfig:
        """One of :data:`NAMED_TEACHERS` (B-Pref's simulated teachers, and all their departures at once)."""
        if name not in NAMED_TEACHERS:
            raise ConfigError(f"teacher: must be one of {sorted(NAMED_TEACHERS)}, got {name!r}")
        return cls(**{**NAMED_TEACHERS[name], **changes})  # type: ignore[arg-type]

    def validate(self) -> None:
        for name in ("progress_weight", "success_bonus", "collision_penalty", "discomfort_dist",
                     "discomfort_weight", "time_penalty", "skip_threshold", "equal_threshold"):
            v = getattr(self, name)
            self._require(math.isfinite(v) and v >= 0, name, "must be finite and >= 0")
        self._require(math.isfinite(self.beta), "beta", "must be finite")
        self._require(0 < self.gamma <= 1, "gamma", "must be in (0, 1]")
        self._require(0 <= self.eps_mistake <= 0.5, "eps_mistake", "must be in [0, 0.5]")
        self._require(self.seed >= 0, "seed", "must be >= 0")


# B-Pref's simulated teachers (Lee et al. 2021, github.com/rll-research/BPref): each departs from the perfectly
# rational oracle in one way, at B-Pref's level. "human" is ours: all five departures at once, the teacher the
# paper's claims are tested with (a person is stochastic, sometimes wrong, says "equal" or skips close calls,
# and weighs the end of a clip more than its start).
NAMED_TEACHERS: dict[str, dict[str, float]] = {
    "oracle": {},
    "noisy": {"beta": 1.0},
    "mistake": {"eps_mistake": 0.1},
    "skip": {"skip_threshold": 0.1},
    "equal": {"equal_threshold": 0.1},
    "myopic": {"gamma": 0.9},
    "human": {"beta": 1.0, "eps_mistake": 0.1, "skip_threshold": 0.1, "equal_threshold": 0.1, "gamma": 0.9},
}


# The learned reward without what this project adds to the paper's (issue 29's control): no prior on the outcome
# values' signs (the paper's plain eq. 19) and no outcome dominance (SAC gets r̂ as it is, standardised and scaled).
NO_OUTCOME_PRIOR = {"outcome_prior": False, "outcome_dominance": False}


@dataclasses.dataclass(frozen=True)
class RewardModelConfig(Config):
    """Preference-based reward learning (PEBBLE/B-Pref/FAPL style; see docs/reward_model.md)."""

    kind: Literal["handcrafted", "learned"] = field(
        default="handcrafted",
        metadata=doc("SAC's reward: 'handcrafted' (environment reward) or 'learned' (preference reward model)"),
    )
    segment_length: int = field(default=50, metadata=doc("steps per trajectory segment shown in a query"))
    members: int = field(default=3, metadata=doc("reward ensemble size"))
    hidden: tuple[int, ...] = field(default=(256, 256, 256), metadata=doc("hidden widths of each ensemble MLP"))
    step_cost: float | None = field(
        default=0.0,
        metadata=doc("learner side: SAC gets r̂ standardised on non-terminal steps ((r̂ - running mean) / running "
                     "std) minus this, in units of that std (an ordinary step is worth 0, so not arriving does not "
                     "pay; keep it << (1 - gamma) x the collision penalty); null = raw r̂"),
    )
    outcome_dominance: bool = field(
        default=True,
        metadata=doc("learner side: SAC's ordinary steps get r̂ (standardised) clipped to +-step_clip, an arrival "
                     "at least and a collision at most +-(step_clip x the discounted horizon + 1): ending an "
                     "episode early never pays more than any continuation, arriving always does (off: r̂ as it "
                     "is; docs/reward_model.md, 'Outcome dominance')"),
    )
    step_clip: float = field(default=3.0, metadata=doc("outcome_dominance: clip of an ordinary step's r̂ (std)"))
    outcome_bound: float | None = field(
        default=30.0,
        metadata=doc("outcome_dominance: the least an arrival is worth and a collision costs (std of a step); 30 "
                     "x sac_scale 1/3 = the handcrafted reward's arrival (10); null = step_clip x the discounted "
                     "horizon + 1, so no sum of clipped steps reaches it (docs/reward_model.md, 'How large the "
                     "outcomes are')"),
    )
    outcome_scaling: Literal["clamp", "ratio"] = field(
        default="ratio",
        metadata=doc("outcome_dominance: clamp = an arrival and a collision each at least the bound (the learned "
                     "values, well inside it, both become +-bound); ratio = both scaled by one factor until the "
                     "smaller reaches the bound, keeping the learned ratio of a collision's cost to an arrival's "
                     "worth (the larger at most outcome_ratio_cap x the bound); docs/reward_model.md"),
    )
    outcome_ratio_cap: float = field(
        default=4.0, metadata=doc("outcome_scaling=ratio: the larger outcome at most this x the bound")
    )
    sac_scale: float = field(
        default=1.0 / 3.0,
        metadata=doc("learner side: SAC gets this x the (standardised, dominance-bounded) r̂; 1/3 puts a step of "
                     "r̂ on the handcrafted reward's scale (1.5 std of progress ~ its 0.5 per step), which the "
                     "presets' SAC settings (entropy temperature) were tuned on"),
    )
    unsupervised_steps: int = field(
        default=0,
        metadata=doc("PEBBLE pre-training: SAC maximises state entropy (k-NN intrinsic reward) until the first "
                     "reward weights; the first feedback round waits max(first_round_steps, this) env steps; "
                     "0 = off"),
    )
    entropy_k: int = field(default=5, metadata=doc("k of the k-NN state-entropy estimate (PEBBLE pre-training)"))
    reset_critic: bool = field(
        default=True,
        metadata=doc("PEBBLE: re-initialise the Q heads when the first learned reward replaces the intrinsic one "
                     "(only with unsupervised_steps > 0)"),
    )
    output_scale: float = field(
        default=10.0, metadata=doc("r̂ of a step that does not end the episode = output_scale x tanh(MLP)")
    )
    lr: float = field(default=3e-4, metadata=doc("Adam learning rate of the reward model"))
    outcome_lr: float = field(
        default=0.03, metadata=doc("Adam learning rate of the learned arrival and collision values (one scalar "
                                   "each per member, which must travel further than a weight)")
    )
    selection: Literal["uniform", "disagreement", "entropy"] = field(
        default="disagreement", metadata=doc("query selection (B-Pref feed type); the first round is uniform")
    )
    large_batch: int = field(
        default=10, metadata=doc("disagreement/entropy: candidate pairs = large_batch x queries of the round")
    )
    queries_per_round: int = field(default=100, metadata=doc("queries issued per feedback round"))
    round_every_steps: int = field(default=5000, metadata=doc("env steps between feedback rounds"))
    first_round_steps: int = field(default=2000, metadata=doc("env steps received before the first round"))
    max_feedback: int = field(default=1400, metadata=doc("total label budget (queries answered)"))
    max_segments: int = field(default=5000, metadata=doc("segment pool size (oldest dropped)"))
    query_timeout_s: float = field(default=30.0, metadata=doc("a handed-out query not answered in this is re-offered"))
    max_offers: int = field(default=3, metadata=doc("offers per query before it expires"))
    round_lead_steps: int = field(
        default=0,
        metadata=doc("queue each feedback round this many env steps before it is due, so that people have labelled "
                     "some of it by the time the learner waits for the first reward version (0: at the due step)"),
    )
    round_deadline_s: float = field(
        default=30.0,
        metadata=doc("a feedback round short of labels this long after its due step trains with the labels it has "
                     "(the first reward version too, which the learner waits for): no person who walks away holds "
                     "the run up longer; with people labelling, 5 keeps the learner's wait at 5 s"),
    )
    reward_batch: int = field(default=128, metadata=doc("labelled pairs per reward-model gradient step"))
    train_epochs: int = field(default=50, metadata=doc("max epochs over the labels per training round"))
    outcome_prior: bool = field(
        default=True,
        metadata=doc("prior on the outcome values' signs while training: arrival above, collision below an "
                     "ordinary step by outcome_prior_margin std (off: the paper's plain eq. 19)"),
    )
    outcome_prior_margin: float = field(
        default=1.0, metadata=doc("the prior's margin, in std of an ordinary step's r̂ on the batch")
    )
    early_stop_accuracy: float = field(
        default=0.97, metadata=doc("stop a training round when training accuracy exceeds this")
    )
    train_every_labels: int = field(
        default=100, metadata=doc("retrain after this many new labels (default: once per round)")
    )
    holdout_fraction: float = field(
        default=0.1, metadata=doc("share of labels held out (by query id hash) to measure label accuracy")
    )
    agreement_segments: int = field(
        default=200,
        metadata=doc("diagnostic: the newest this many segments (the newest policy's) on which r̂'s ordering is "
                     "compared with the scripted teacher's ground truth (status teacher_agreement); 0 = off"),
    )
    agreement_every_s: float = field(
        default=30.0, metadata=doc("diagnostic: re-measure teacher_agreement this often (and after every version)")
    )
    teacher: TeacherConfig = field(default_factory=TeacherConfig, metadata=doc("scripted teacher"))
    scripted_teacher: bool = field(default=True, metadata=doc("cluster: also start a scripted-teacher process"))
    seed: int = field(default=0, metadata=doc("reward-model seed (init, selection, holdout split)"))

    def validate(self) -> None:
        self._require(1 <= self.segment_length <= 1000, "segment_length", "must be in [1, 1000]")
        self._require(self.members >= 1, "members", "must be >= 1")
        self._require(len(self.hidden) >= 1 and all(h > 0 for h in self.hidden), "hidden", "widths must be > 0")
        self._require(math.isfinite(self.lr) and self.lr > 0, "lr", "must be > 0")
        self._require(math.isfinite(self.outcome_lr) and self.outcome_lr > 0, "outcome_lr", "must be > 0")
        self._require(math.isfinite(self.output_scale) and self.output_scale > 0, "output_scale", "must be > 0")
        self._require(math.isfinite(self.step_clip) and self.step_clip > 0, "step_clip", "must be > 0")
        self._require(math.isfinite(self.sac_scale) and self.sac_scale > 0, "sac_scale", "must be > 0")
        self._require(self.outcome_bound is None or (math.isfinite(self.outcome_bound) and self.outcome_bound > 0),
                      "outcome_bound", "must be > 0 or null")
        self._require(math.isfinite(self.outcome_ratio_cap) and self.outcome_ratio_cap >= 1, "outcome_ratio_cap",
                      "must be >= 1")
        self._require(math.isfinite(self.outcome_prior_margin) and self.outcome_prior_margin >= 0,
                      "outcome_prior_margin", "must be >= 0")
        self._require(self.step_cost is None or (math.isfinite(self.step_cost) and self.step_cost >= 0),
                      "step_cost", "must be >= 0 or null")
        for name in ("large_batch", "queries_per_round", "round_every_steps", "max_segments", "max_offers",
                     "reward_batch", "train_epochs", "train_every_labels"):
            self._require(getattr(self, name) >= 1, name, "must be >= 1")
        self._require(self.first_round_steps >= 0, "first_round_steps", "must be >= 0")
        self._require(self.agreement_segments >= 0, "agreement_segments", "must be >= 0")
        self._require(math.isfinite(self.agreement_every_s) and self.agreement_every_s > 0, "agreement_every_s",
                      "must be > 0 s")
        self._require(self.unsupervised_steps >= 0, "unsupervised_steps", "must be >= 0")
        self._require(self.entropy_k >= 1, "entropy_k", "must be >= 1")
        self._require(self.max_feedback >= 0, "max_feedback", "must be >= 0")
        # The wire format's limits (protocol/schemas.py, preference_query): beyond them every query would fail
        # to encode and each source would get an internal error instead of work.
        self._require(0 < self.query_timeout_s <= 86400, "query_timeout_s", "must be in (0, 86400] s")
        self._require(self.max_offers <= 1000, "max_offers", "must be <= 1000")
        self._require(self.round_lead_steps >= 0, "round_lead_steps", "must be >= 0")
        self._require(math.isfinite(self.round_deadline_s) and self.round_deadline_s > 0, "round_deadline_s",
                      "must be > 0 s")
        self._require(0 < self.early_stop_accuracy <= 1, "early_stop_accuracy", "must be in (0, 1]")
        self._require(0 <= self.holdout_fraction < 1, "holdout_fraction", "must be in [0, 1)")
        self._require(self.seed >= 0, "seed", "must be >= 0")

    @property
    def pretraining(self) -> Pretraining:
        """This config's PEBBLE schedule (:class:`networks.exploration.Pretraining`; imported here: no torch for
        a process that only reads the config)."""
        from networks.exploration import Pretraining

        return Pretraining(self.unsupervised_steps, self.first_round_steps, self.entropy_k, self.reset_critic)

    @property
    def first_round_due(self) -> int:
        """Env steps before the first feedback round: PEBBLE's exploration phase, at least ``first_round_steps``."""
        return self.pretraining.first_round_due

    def learned_reward(self, num_agents: int, resumed_version: int = 0, discounted_horizon: float | None = None):
        """The learner's :class:`networks.reward.LearnedReward` for this config.

        With PEBBLE pre-training, it explores until the first weights, unless the learner resumes a
        checkpoint already trained on a learned reward (``resumed_version`` > 0). ``discounted_horizon``
        (sum of gamma^t over an episode's steps) sets the outcome-dominance bound; None: no dominance.
        """
        from networks.reward import LearnedReward

        exploration = self.pretraining.intrinsic_reward(resumed_version)
        dominant = self.outcome_dominance and discounted_horizon is not None and self.step_cost is not None
        return LearnedReward(num_agents, self.members, self.hidden, step_cost=self.step_cost,
                             exploration=exploration,
                             step_clip=self.step_clip if dominant else None,
                             outcome_bound=self.dominance_bound(discounted_horizon) if dominant else None,
                             sac_scale=self.sac_scale, outcome_scaling=self.outcome_scaling,
                             outcome_ratio_cap=self.outcome_ratio_cap)

    def dominance_bound(self, discounted_horizon: float) -> float:
        """The outcome-dominance bound in std of a step: ``outcome_bound`` or, unset, the worst case."""
        if self.outcome_bound is not None:
            return self.outcome_bound
        return self.step_clip * discounted_horizon + 1.0

    def resets_critic_on(self, previous_version: int, version: int) -> bool:
        """Whether the learner re-initialises its Q heads when the reward goes from one version to the next."""
        return self.pretraining.resets_critic_on(previous_version, version)
