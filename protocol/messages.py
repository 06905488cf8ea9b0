"""Builders for the messages roles send, so every sender produces exactly the documented schema."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Mapping

import numpy as np

from protocol.codec import Message

OUTCOME_CODES = {"success": 1, "collision": 2, "timeout": 3}


def transitions_message(actor_id: str, seq: int, arrays: Mapping[str, np.ndarray]) -> Message:
    """A ``transitions`` message; ``arrays`` holds every array of the schema with a leading batch dim."""
    cast = {
        "visible": np.uint8, "next_visible": np.uint8, "terminated": np.uint8, "truncated": np.uint8,
        "episode_id": np.int64, "step": np.int32, "policy_version": np.int64,
    }
    out = {k: np.ascontiguousarray(v, dtype=cast.get(k, np.float32)) for k, v in arrays.items()}
    return Message("transitions", {"actor_id": actor_id, "seq": seq, "sent_at": time.time()}, out)


def episodes_message(actor_id: str, rows: list[dict]) -> Message:
    """An ``episodes`` message from dict rows with the schema's array names (outcome as a name or code)."""
    dtypes = {"episode_id": np.int64, "outcome": np.uint8, "length": np.int32, "discomfort_steps": np.int32,
              "policy_version": np.int64}
    names = ["episode_id", "outcome", "length", "nav_time", "episode_return", "path_length", "min_separation",
             "discomfort_steps", "discomfort_separation_sum", "policy_version"]
    arrays = {}
    for name in names:
        values = [OUTCOME_CODES.get(r[name], r[name]) if name == "outcome" else r[name] for r in rows]
        arrays[name] = np.asarray(values, dtype=dtypes.get(name, np.float32))
    return Message("episodes", {"actor_id": actor_id}, arrays)


def fingerprint(shapes: Mapping[str, tuple[int, ...]]) -> str:
    """A short hash of parameter names and shapes: receivers refuse weights for another architecture."""
    text = ";".join(f"{k}:{'x'.join(map(str, v))}" for k, v in sorted(shapes.items()))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def weights_message(model: str, version: int, params: Mapping[str, np.ndarray]) -> Message:
    arrays = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in params.items()}
    meta = {"version": version, "model": model, "fingerprint": fingerprint({k: v.shape for k, v in arrays.items()})}
    return Message("weights", meta, arrays)


def preference_query_message(query_id: str, offer: int, expires_in: float, time_step: float, labels: int,
                             budget: int, left: Mapping[str, np.ndarray], right: Mapping[str, np.ndarray]) -> Message:
    """A ``preference_query``: ``left``/``right`` hold a segment's arrays (leading dim L, see the schema)."""
    cast = {"visible": np.uint8, "next_visible": np.uint8, "terminated": np.uint8, "truncated": np.uint8,
            "valid": np.uint8}
    arrays = {k: np.ascontiguousarray(np.stack([left[k], right[k]]), dtype=cast.get(k, np.float32))
              for k in ("agents", "visible", "robot", "action", "next_agents", "next_visible", "next_robot",
                        "terminated", "truncated", "valid")}
    meta = {"query_id": query_id, "offer": int(offer), "expires_in": float(expires_in),
            "time_step": float(time_step), "labels": int(labels), "budget": int(budget)}
    return Message("preference_query", meta, arrays)


def preference_label_message(query_id: str, source_id: str, label: str, labeller: str = "") -> Message:
    """A source's label; ``labeller``: the person it authenticated, when one source serves several (web)."""
    meta = {"query_id": query_id, "source_id": source_id, "label": label}
    if labeller:
        meta["labeller"] = labeller
    return Message("preference_label", meta)


def label_ack_message(query_id: str, accepted: bool, reason: str, detail: str = "", labels: int = 0) -> Message:
    return Message("label_ack", {"query_id": query_id[:64], "accepted": bool(accepted), "reason": reason[:32],
                                 "detail": detail[:1000], "labels": int(labels)})
