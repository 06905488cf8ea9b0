"""How well labels and r̂ agree with each other and with the ground truth: the status's people figures.

* :func:`truth_label`: the scripted teacher's noiseless label of a pair (its ground-truth
  returns), stored with every label, so a person's labels can be compared with it;
* :func:`people`: per labeller, labels, second opinions, agreement with the ground truth
  and with the other people who labelled the same queries;
* :func:`agreement_between_people`: the share of second opinions that agree with the first label;
* :func:`teacher_agreement`: how often r̂ orders the newest segments as the ground truth does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from networks.reward import RewardEnsemble
from reward_model.config import TeacherConfig
from reward_model.segments import Segment
from reward_model.store import Label
from reward_model.teacher import segment_returns

PEOPLE_IN_STATUS = 16  # per-labeller figures in the status message, for the first this many labellers
TEACHER_KEYS = ("robot", "next_robot", "next_agents", "next_visible", "valid", "terminated")

Opinion = tuple[str, str, str]  # (query id, who, label) of a second opinion


def truth_label(left: Segment, right: Segment, teacher: TeacherConfig) -> str:
    """The scripted teacher's noiseless label of the pair (``teacher_agreement/<who>`` in the status)."""
    r = segment_returns({k: np.stack([left.arrays[k], right.arrays[k]]) for k in TEACHER_KEYS}, teacher)
    return "equal" if r[0] == r[1] else ("right" if r[1] > r[0] else "left")


def people(labels: Sequence[Label], opinions: Sequence[Opinion]) -> dict[str, dict[str, float]]:
    """Per labeller: ``labels`` stored (first labels), ``opinions`` (second opinions), ``teacher_agreement``
    (share of their left/right labels the ground truth decides the same way) and ``agreement`` (share of
    the shared queries, labelled by them and someone else, where both said the same; left/right only)."""
    firsts = {lab.query_id: (lab.who, lab.label, lab.truth) for lab in labels}
    out: dict[str, dict[str, float]] = {}
    truth_hits: dict[str, list[bool]] = {}
    for who, label, truth in firsts.values():
        out.setdefault(who, {"labels": 0.0, "opinions": 0.0})["labels"] += 1
        if label in ("left", "right") and truth in ("left", "right"):
            truth_hits.setdefault(who, []).append(label == truth)
    shared: dict[str, list[bool]] = {}
    for qid, who, label in opinions:
        out.setdefault(who, {"labels": 0.0, "opinions": 0.0})["opinions"] += 1
        first = firsts.get(qid)
        if first is None or label not in ("left", "right") or first[1] not in ("left", "right"):
            continue
        same = label == first[1]
        shared.setdefault(who, []).append(same)
        shared.setdefault(first[0], []).append(same)
        if first[2] in ("left", "right"):
            truth_hits.setdefault(who, []).append(label == first[2])
    for who, hits in truth_hits.items():
        out[who]["teacher_agreement"] = float(np.mean(hits))
    for who, hits in shared.items():
        out[who]["agreement"] = float(np.mean(hits))
        out[who]["shared"] = float(len(hits))
    return out


def agreement_between_people(labels: Sequence[Label], opinions: Sequence[Opinion]) -> tuple[float, int]:
    """(share of agreeing pairs, pairs) over second opinions whose first label and the opinion are both
    left/right; NaN with none."""
    firsts = {lab.query_id: lab.label for lab in labels}
    pairs = [(firsts.get(q), label) for q, _, label in opinions]
    pairs = [(a, b) for a, b in pairs if a in ("left", "right") and b in ("left", "right")]
    return (float(np.mean([a == b for a, b in pairs])) if pairs else float("nan")), len(pairs)


def people_status(found: dict[str, dict[str, float]], agreement: tuple[float, int]) -> dict[str, float]:
    """The status message's people figures from :func:`people` and :func:`agreement_between_people`."""
    s = {"labellers": float(len(found))}
    for who, figures in list(found.items())[:PEOPLE_IN_STATUS]:
        for name, value in figures.items():
            s[f"{name}/{who}"[:64]] = value
    share, pairs = agreement
    s["shared_queries"] = float(pairs)
    if pairs:
        s["people_agreement"] = share
    return s


@torch.no_grad()
def teacher_agreement(model: RewardEnsemble, pool: Sequence[Segment], teacher: TeacherConfig, seed: int,
                      pairs: int) -> float:
    """Share of ``pairs`` random pairs of ``pool`` (pairs the ground truth ties skipped) that the ensemble-mean
    r̂ orders as the scripted teacher's ground truth does; NaN with fewer than 2 segments or no decided pair."""
    if len(pool) < 2:
        return float("nan")
    truth = segment_returns({k: np.stack([s.arrays[k] for s in pool]) for k in TEACHER_KEYS}, teacher)
    predicted = model.segment_returns(torch.stack([s.features for s in pool]),
                                      torch.stack([s.valid for s in pool])).mean(0).numpy()
    i, j = np.random.default_rng(seed).integers(0, len(pool), (2, pairs))
    decided = truth[i] != truth[j]  # also drops i == j
    if not decided.any():
        return float("nan")
    agree = (predicted[i] > predicted[j]) == (truth[i] > truth[j])
    return float(agree[decided].mean())
