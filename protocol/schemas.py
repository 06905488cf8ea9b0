"""Message schemas: which metadata fields and arrays each message type carries, and their limits.

Shapes use symbolic dimensions (``"B"``, ``"T"``, ``"A"``...) that must agree
across all arrays of one message and stay within :data:`DIM_LIMITS`. Float
arrays must be finite; arrays with a value range (flags, outcome codes) are
checked against it. protocol/README.md documents the same tables for clients
written in other languages.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol.codec import ProtocolError

ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
PARAM_NAME = re.compile(r"^[A-Za-z0-9_.]{1,200}$")
DIM_LIMITS = {"B": 1 << 16, "T": 64, "A": 201, "E": 1 << 12, "L": 1000, "P": 1 << 24}
MIB = 1 << 20


# ----------------------------------------------------------------- meta fields
@dataclass(frozen=True)
class Field:
    kind: type
    required: bool = True
    min: float | None = None
    max: float | None = None
    check: Callable[[Any], bool] | None = None
    about: str = ""

    def validate(self, name: str, value: Any) -> None:
        ok_type = ((isinstance(value, self.kind) and not (self.kind is int and isinstance(value, bool)))
                   or (self.kind is float and isinstance(value, int) and not isinstance(value, bool)))
        if not ok_type:
            raise ProtocolError("schema", f"meta.{name}: expected {self.kind.__name__}, got {type(value).__name__}")
        if self.kind in (int, float):
            if not math.isfinite(value):
                raise ProtocolError("non_finite", f"meta.{name}: {value!r}")
            if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
                raise ProtocolError("range", f"meta.{name}: {value!r} outside [{self.min}, {self.max}]")
        if self.kind is str and len(value) > 4096:
            raise ProtocolError("size", f"meta.{name}: string longer than 4096 characters")
        if self.check is not None and not self.check(value):
            raise ProtocolError("schema", f"meta.{name}: invalid value {str(value)[:80]!r} ({self.about})")


def _is_id(v: str) -> bool:
    return bool(ID_PATTERN.match(v))


def _is_float_map(v: dict) -> bool:
    return len(v) <= 128 and all(
        isinstance(k, str) and len(k) <= 64 and isinstance(x, (int, float)) and not isinstance(x, bool)
        and math.isfinite(x) for k, x in v.items()
    )


ID = Field(str, check=_is_id, about="1-64 characters of A-Z a-z 0-9 _ . -")
VERSION = Field(int, min=0, max=2**62)
STATS = Field(dict, required=False, check=_is_float_map, about="up to 128 string -> finite number entries")


# ---------------------------------------------------------------------- arrays
@dataclass(frozen=True)
class ArraySpec:
    dtypes: tuple[str, ...]
    shape: tuple[int | str, ...]
    low: float | None = None
    high: float | None = None


@dataclass(frozen=True)
class Schema:
    type: str
    meta: dict[str, Field]
    arrays: dict[str, ArraySpec] = field(default_factory=dict)
    free_arrays: bool = False  # named parameter tensors (weights): any name matching PARAM_NAME, float32
    max_bytes: int = 64 * MIB
    about: str = ""


F32 = ("float32",)
FLAG = ("uint8",)

_OBS = {
    "agents": ArraySpec(F32, ("B", "T", "A", 5)),
    "visible": ArraySpec(("uint8", "int8"), ("B", "T", "A"), 0, 1),
    "robot": ArraySpec(F32, ("B", 8)),
}
TRANSITION_ARRAYS: dict[str, ArraySpec] = {
    **_OBS,
    "action": ArraySpec(F32, ("B", 2)),
    "reward": ArraySpec(F32, ("B",)),
    "reward_components": ArraySpec(F32, ("B", 5)),
    **{f"next_{k}": v for k, v in _OBS.items()},
    "terminated": ArraySpec(FLAG, ("B",), 0, 1),
    "truncated": ArraySpec(FLAG, ("B",), 0, 1),
    "episode_id": ArraySpec(("int64",), ("B",), 0),
    "step": ArraySpec(("int32",), ("B",), 0),
    "policy_version": ArraySpec(("int64",), ("B",), 0),
}

def transition_bytes(history_length: int, num_agents: int) -> int:
    """Array bytes of one transition (T = ``history_length``, A = ``num_agents``) in a transitions/sample frame."""
    dims = {"B": 1, "T": history_length, "A": num_agents}
    total = 0
    for spec in TRANSITION_ARRAYS.values():
        count = math.prod(dims[d] if isinstance(d, str) else d for d in spec.shape)
        total += count * max(np.dtype(t).itemsize for t in spec.dtypes)
    return total


SCHEMAS: dict[str, Schema] = {
    s.type: s
    for s in [
        Schema("transitions", {"actor_id": ID, "seq": VERSION, "sent_at": Field(float, min=0)},
               TRANSITION_ARRAYS, about="a batch of B transitions from one actor"),
        Schema("sample_request", {"learner_id": ID, "batch_size": Field(int, min=1, max=DIM_LIMITS["B"])},
               max_bytes=4096, about="query payload asking the replay service for a batch"),
        Schema("sample", {"replay_size": Field(int, min=0), "inserts": Field(int, min=0),
                          "samples": Field(int, min=0)},
               TRANSITION_ARRAYS, about="reply to sample_request: B transitions drawn uniformly"),
        Schema("sample_refused", {"reason": Field(str), "retry_after": Field(float, min=0, max=60)},
               max_bytes=8192, about="reply to sample_request when the rate limiter or an empty buffer says no"),
        Schema("episodes", {"actor_id": ID}, {
            "episode_id": ArraySpec(("int64",), ("E",), 0),
            "outcome": ArraySpec(FLAG, ("E",), 1, 3),  # 1 success, 2 collision, 3 timeout
            "length": ArraySpec(("int32",), ("E",), 1),
            "nav_time": ArraySpec(F32, ("E",), 0),
            "episode_return": ArraySpec(F32, ("E",)),
            "path_length": ArraySpec(F32, ("E",), 0),
            "min_separation": ArraySpec(F32, ("E",)),
            "discomfort_steps": ArraySpec(("int32",), ("E",), 0),
            "discomfort_separation_sum": ArraySpec(F32, ("E",), 0),
            "policy_version": ArraySpec(("int64",), ("E",), 0),
        }, max_bytes=MIB, about="summaries of episodes an actor finished"),
        Schema("weights", {"version": VERSION, "model": Field(str, check=lambda v: v in ("policy", "reward"),
                                                               about="policy or reward"),
                           "fingerprint": Field(str, check=lambda v: len(v) <= 128, about="architecture hash")},
               free_arrays=True, max_bytes=512 * MIB, about="a full set of named float32 parameters"),
        Schema("status", {"role": ID, "id": ID, "state": Field(str, check=lambda v: len(v) <= 32, about="<= 32"),
                          "stats": STATS}, max_bytes=64 * 1024, about="periodic status and counters of a role"),
        Schema("control", {"command": Field(str, check=lambda v: v in ("stop",), about="stop")},
               max_bytes=4096, about="supervisor commands"),
    ]
}


# ------------------------------------------------------------ preference learning
# Preference sources (scripted teacher, terminal labeller, any remote program) pull queries from the reward
# model's ``prefs/query`` queryable and submit labels to its ``prefs/label`` queryable (protocol/README.md).
PREF_LABELS = ("left", "right", "equal", "skip")
_SEGMENT_OBS = {
    "agents": ArraySpec(F32, (2, "L", "T", "A", 5)),
    "visible": ArraySpec(("uint8", "int8"), (2, "L", "T", "A"), 0, 1),
    "robot": ArraySpec(F32, (2, "L", 8)),
}
PREFERENCE_QUERY_ARRAYS: dict[str, ArraySpec] = {
    **_SEGMENT_OBS,
    "action": ArraySpec(F32, (2, "L", 2)),
    **{f"next_{k}": v for k, v in _SEGMENT_OBS.items()},
    "terminated": ArraySpec(FLAG, (2, "L"), 0, 1),
    "truncated": ArraySpec(FLAG, (2, "L"), 0, 1),
    "valid": ArraySpec(FLAG, (2, "L"), 0, 1),
}
SCHEMAS.update({
    s.type: s
    for s in [
        Schema("query_request", {"source_id": ID}, max_bytes=4096,
               about="query payload: a preference source asks the reward model for a pair to label"),
        Schema("preference_query", {
            "query_id": ID, "offer": Field(int, min=1, max=1000), "expires_in": Field(float, min=0, max=86400),
            "time_step": Field(float, min=1e-6, max=60), "labels": Field(int, min=0),
            "budget": Field(int, min=0)}, PREFERENCE_QUERY_ARRAYS,
               about="reply to query_request: two segments (left = index 0, right = index 1) to compare"),
        Schema("no_query", {"reason": Field(str), "retry_after": Field(float, min=0, max=60)}, max_bytes=8192,
               about="reply to query_request when no query is available"),
        Schema("preference_label", {
            "query_id": ID, "source_id": ID,
            "label": Field(str, check=lambda v: v in PREF_LABELS, about="left, right, equal or skip")},
               max_bytes=4096, about="query payload: a source's answer to a preference_query"),
        Schema("label_ack", {
            "query_id": Field(str, check=lambda v: len(v) <= 64, about="<= 64 characters"),
            "accepted": Field(bool), "reason": Field(str, check=lambda v: len(v) <= 32, about="<= 32"),
            "detail": Field(str), "labels": Field(int, min=0)},
               max_bytes=8192, about="reply to preference_label, sent after the label is durably stored"),
    ]
})


def validate(message) -> None:
    """Check ``message`` (a protocol.codec.Message) against its schema; raise ProtocolError."""
    schema = SCHEMAS.get(message.type)
    if schema is None:
        raise ProtocolError("unknown_type", f"message type {message.type!r} is not one of {sorted(SCHEMAS)}")
    _validate_meta(schema, message.meta)
    if schema.free_arrays:
        _validate_free_arrays(message.arrays)
    else:
        _validate_arrays(schema, message.arrays)


def max_transitions(kind: str, history_length: int, num_agents: int) -> int:
    """The most transitions one ``kind`` frame ("transitions" or "sample") may carry for these shapes."""
    schema = SCHEMAS[kind]
    header_slack = 64 * 1024  # header (JSON metadata, array table) and alignment padding, generously
    by_size = (schema.max_bytes - header_slack) // transition_bytes(history_length, num_agents)
    return int(min(DIM_LIMITS["B"], by_size))


def _validate_meta(schema: Schema, meta: dict) -> None:
    unknown = sorted(set(meta) - set(schema.meta))
    if unknown:
        raise ProtocolError("schema", f"{schema.type}: unknown meta field {unknown[0]!r}")
    for name, spec in schema.meta.items():
        if name not in meta:
            if spec.required:
                raise ProtocolError("schema", f"{schema.type}: missing meta field {name!r}")
            continue
        spec.validate(name, meta[name])


def _validate_arrays(schema: Schema, arrays: dict[str, np.ndarray]) -> None:
    missing = sorted(set(schema.arrays) - set(arrays))
    extra = sorted(set(arrays) - set(schema.arrays))
    if missing or extra:
        raise ProtocolError("schema", f"{schema.type}: missing arrays {missing}, unexpected arrays {extra}")
    dims: dict[str, int] = {}
    for name, spec in schema.arrays.items():
        arr = np.asarray(arrays[name])
        if arr.dtype.name not in spec.dtypes:
            raise ProtocolError("dtype", f"{schema.type}.{name}: dtype {arr.dtype.name}, expected {spec.dtypes}")
        if arr.ndim != len(spec.shape):
            raise ProtocolError("shape", f"{schema.type}.{name}: shape {arr.shape}, expected {spec.shape}")
        for size, want in zip(arr.shape, spec.shape, strict=True):
            if isinstance(want, int):
                if size != want:
                    raise ProtocolError("shape", f"{schema.type}.{name}: shape {arr.shape}, expected {spec.shape}")
            elif dims.setdefault(want, size) != size:
                raise ProtocolError("shape", f"{schema.type}.{name}: dimension {want}={size} disagrees with "
                                             f"{dims[want]} in another array")
            elif not 1 <= size <= DIM_LIMITS[want]:
                raise ProtocolError("shape", f"{schema.type}.{name}: dimension {want}={size} outside "
                                             f"[1, {DIM_LIMITS[want]}]")
        _check_values(f"{schema.type}.{name}", arr, spec.low, spec.high)


def _validate_free_arrays(arrays: dict[str, np.ndarray]) -> None:
    if not arrays or len(arrays) > 4096:
        raise ProtocolError("schema", f"weights: expected 1..4096 named arrays, got {len(arrays)}")
    for name, arr in arrays.items():
        if not PARAM_NAME.match(name):
            raise ProtocolError("schema", f"weights: bad parameter name {name[:80]!r}")
        arr = np.asarray(arr)
        if arr.dtype.name != "float32":
            raise ProtocolError("dtype", f"weights.{name}: dtype {arr.dtype.name}, expected float32")
        if arr.size > DIM_LIMITS["P"]:
            raise ProtocolError("size", f"weights.{name}: {arr.size} values exceed {DIM_LIMITS['P']}")
        _check_values(f"weights.{name}", arr, None, None)


def _check_values(where: str, arr: np.ndarray, low: float | None, high: float | None) -> None:
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ProtocolError("non_finite", f"{where}: contains NaN or infinity")
    if arr.size and low is not None and arr.min() < low:
        raise ProtocolError("range", f"{where}: value {arr.min()} below {low}")
    if arr.size and high is not None and arr.max() > high:
        raise ProtocolError("range", f"{where}: value {arr.max()} above {high}")
