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

from protocol.errors import ProtocolError

# \Z, not $: "$" also matches before a final newline, so "a1\n" would pass
ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]{1,64}\Z")
PARAM_NAME = re.compile(r"^[A-Za-z0-9_.]{1,200}\Z")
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
        kind = self.kind
        if type(value) is not kind:  # the exact type passes at once; otherwise subclasses, and ints for floats
            ok_type = ((isinstance(value, kind) and not (kind is int and isinstance(value, bool)))
                       or (kind is float and isinstance(value, int) and not isinstance(value, bool)))
            if not ok_type:
                raise ProtocolError("schema", f"meta.{name}: expected {kind.__name__}, got {type(value).__name__}")
        if kind is int or kind is float:
            if kind is float and not _finite_float(value):  # an int is finite, but as a float it may not be
                raise ProtocolError("non_finite", f"meta.{name}: {str(value)[:80]}")
            if (self.min is not None and value < self.min) or (self.max is not None and value > self.max):
                raise ProtocolError("range", f"meta.{name}: {str(value)[:80]} outside [{self.min}, {self.max}]")
        elif kind is str and len(value) > 4096:
            raise ProtocolError("size", f"meta.{name}: string longer than 4096 characters")
        if self.check is not None and not self.check(value):
            raise ProtocolError("schema", f"meta.{name}: invalid value {str(value)[:80]!r} ({self.about})")


def is_id(v: str) -> bool:
    return bool(ID_PATTERN.match(v))


def _finite_float(x: int | float) -> bool:
    """``x`` is finite as a float64: an integer beyond ~1.8e308 is not (``math.isfinite`` raises OverflowError)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _is_float_map(v: dict) -> bool:
    return len(v) <= 128 and all(
        isinstance(k, str) and len(k) <= 64 and isinstance(x, (int, float)) and not isinstance(x, bool)
        and _finite_float(x) for k, x in v.items()
    )


ID = Field(str, check=is_id, about="1-64 characters of A-Z a-z 0-9 _ . -")
VERSION = Field(int, min=0, max=2**62)
STATS = Field(dict, required=False, check=_is_float_map, about="up to 128 string -> finite number entries")
# A replay status acknowledges at most this many actors (acked/<actor_id>, ids of at most MAX_ACKED_ID characters),
# within the 128 entries of its stats; an actor left out cannot tell its messages are stored.
MAX_ACKED, MAX_ACKED_ID = 100, 58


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

# A data-parallel replica's share of one update (learner -> replica): what the update reads, with the reward the
# learner relabelled (the learned or exploration reward, scaled: the replica relabels nothing).
SHARE_ARRAYS: dict[str, ArraySpec] = {
    **_OBS,
    "action": ArraySpec(F32, ("B", 2)),
    "reward": ArraySpec(F32, ("B",)),
    **{f"next_{k}": v for k, v in _OBS.items()},
    "terminated": ArraySpec(FLAG, ("B",), 0, 1),
    "truncated": ArraySpec(FLAG, ("B",), 0, 1),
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
        Schema("sample_request", {"learner_id": ID, "batch_size": Field(int, min=1, max=DIM_LIMITS["B"]),
                                  # on-policy (PPO): the transitions of insert numbers >= `after` (0-based) whose
                                  # policy_version >= `min_version`, in insertion order, instead of a uniform draw
                                  "after": Field(int, required=False, min=0, max=2**62),
                                  "min_version": Field(int, required=False, min=0, max=2**62)},
               max_bytes=4096, about="query payload asking the replay service for a batch"),
        Schema("sample", {"replay_size": Field(int, min=0), "inserts": Field(int, min=0),
                          "samples": Field(int, min=0), "episodes": Field(int, required=False, min=0),
                          # on-policy replies: the insert number the scan reached (the next request's `after`)
                          "cursor": Field(int, required=False, min=0)},
               TRANSITION_ARRAYS, about="reply to sample_request: B transitions drawn uniformly (or the recent "
                                        "ones asked for)"),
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

# ---------------------------------------------------------- data-parallel replicas (learner <-> replicas)
SCHEMAS.update({
    s.type: s
    for s in [
        Schema("replica_batch", {"epoch": ID, "update": VERSION, "state": VERSION,
                                 "digest": Field(str, required=False, check=lambda v: len(v) <= 64,
                                                 about="<= 64 characters")},
               SHARE_ARRAYS, about="learner -> one replica: its share of update `update`'s batch; `epoch` names "
                                   "the learner process, `state` the update of the newest learner_state"),
        Schema("gradient", {"epoch": ID, "update": VERSION, "phase": Field(int, min=0, max=1), "sender": ID,
                            "count": Field(int, min=1, max=DIM_LIMITS["B"])},
               {"flat": ArraySpec(F32, ("P",))}, max_bytes=128 * MIB,
               about="one gradient phase (0 critic, 1 actor + temperature) as one flat float32 vector: a "
                     "replica's on its `count` transitions, or the learner's average over `count`"),
        Schema("learner_state", {"epoch": ID, "version": VERSION}, free_arrays=True, max_bytes=512 * MIB,
               about="learner -> replicas: every tensor an update reads (weights, targets, temperature, optimiser "
                     "moments) after `version` updates"),
    ]
})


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
            "label": Field(str, check=lambda v: v in PREF_LABELS, about="left, right, equal or skip"),
            "labeller": Field(str, required=False, check=is_id,
                              about="the person behind a source serving several (a web labeller's login)")},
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
        _validate_free_arrays(schema.type, message.arrays)
    else:
        _validate_arrays(schema, message.arrays)


def max_transitions(kind: str, history_length: int, num_agents: int) -> int:
    """The most transitions one ``kind`` frame ("transitions" or "sample") may carry for these shapes."""
    schema = SCHEMAS[kind]
    header_slack = 64 * 1024  # header (JSON metadata, array table) and alignment padding, generously
    by_size = (schema.max_bytes - header_slack) // transition_bytes(history_length, num_agents)
    return int(min(DIM_LIMITS["B"], by_size))


def _validate_meta(schema: Schema, meta: dict) -> None:
    fields = schema.meta
    if not meta.keys() <= fields.keys():
        unknown = sorted(set(meta) - set(fields))
        raise ProtocolError("schema", f"{schema.type}: unknown meta field {unknown[0]!r}")
    for name, spec in fields.items():
        value = meta.get(name, _MISSING)
        if value is _MISSING:
            if spec.required:
                raise ProtocolError("schema", f"{schema.type}: missing meta field {name!r}")
            continue
        spec.validate(name, value)


_MISSING = object()
# dtype -> its name, as ``dtype.name`` gives it (a numpy property that costs microseconds each time)
_DTYPE_NAMES = {np.dtype(t): np.dtype(t).name for t in ("<f4", "<f8", "i1", "u1", "<i4", "<i8", ">f4", ">f8", ">i4",
                                                          ">i8")}


def _dtype_name(dtype: np.dtype) -> str:
    name = _DTYPE_NAMES.get(dtype)
    return dtype.name if name is None else name


def _validate_arrays(schema: Schema, arrays: dict[str, np.ndarray]) -> None:
    if arrays.keys() != schema.arrays.keys():
        missing = sorted(set(schema.arrays) - set(arrays))
        extra = sorted(set(arrays) - set(schema.arrays))
        raise ProtocolError("schema", f"{schema.type}: missing arrays {missing}, unexpected arrays {extra}")
    dims: dict[str, int] = {}
    for name, spec in schema.arrays.items():
        arr = np.asarray(arrays[name])
        _check_structure(schema.type, name, spec, _dtype_name(arr.dtype), arr.shape, dims)
        _check_values(f"{schema.type}.{name}", arr, spec.low, spec.high)


def _check_structure(kind: str, name: str, spec: ArraySpec, dtype_name: str, shape: tuple[int, ...],
                     dims: dict[str, int]) -> None:
    """Checks 22 and 23 of one array (dtype; rank, fixed sizes, symbolic dimensions, recorded in ``dims``)."""
    if dtype_name not in spec.dtypes:
        raise ProtocolError("dtype", f"{kind}.{name}: dtype {dtype_name}, expected {spec.dtypes}")
    if len(shape) != len(spec.shape):
        raise ProtocolError("shape", f"{kind}.{name}: shape {shape}, expected {spec.shape}")
    for size, want in zip(shape, spec.shape, strict=True):
        if isinstance(want, int):
            if size != want:
                raise ProtocolError("shape", f"{kind}.{name}: shape {shape}, expected {spec.shape}")
        elif dims.setdefault(want, size) != size:
            raise ProtocolError("shape", f"{kind}.{name}: dimension {want}={size} disagrees with "
                                         f"{dims[want]} in another array")
        elif not 1 <= size <= DIM_LIMITS[want]:
            raise ProtocolError("shape", f"{kind}.{name}: dimension {want}={size} outside "
                                         f"[1, {DIM_LIMITS[want]}]")


def _validate_free_arrays(kind: str, arrays: dict[str, np.ndarray]) -> None:
    _check_free_count(kind, arrays)
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        _check_free_structure(kind, name, _dtype_name(arr.dtype), arr.size)
        _check_values(f"{kind}.{name}", arr, None, None)


def _check_free_count(kind: str, arrays: dict) -> None:
    if not arrays or len(arrays) > 4096:
        raise ProtocolError("schema", f"{kind}: expected 1..4096 named arrays, got {len(arrays)}")


def _check_free_structure(kind: str, name: str, dtype_name: str, size: int) -> None:
    if not PARAM_NAME.match(name):
        raise ProtocolError("schema", f"{kind}: bad parameter name {name[:80]!r}")
    if dtype_name != "float32":
        raise ProtocolError("dtype", f"{kind}.{name}: dtype {dtype_name}, expected float32")
    if size > DIM_LIMITS["P"]:
        raise ProtocolError("size", f"{kind}.{name}: {size} values exceed {DIM_LIMITS['P']}")


def _check_values(where: str, arr: np.ndarray, low: float | None, high: float | None) -> None:
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ProtocolError("non_finite", f"{where}: contains NaN or infinity")
    if arr.size and low is not None and arr.min() < low:
        raise ProtocolError("range", f"{where}: value {arr.min()} below {low}")
    if arr.size and high is not None and arr.max() > high:
        raise ProtocolError("range", f"{where}: value {arr.max()} above {high}")


# ------------------------------------------------------- the same checks, split for protocol.codec's fast path
# The codec validates a message's array layout (names, dtypes, shapes: everything but the values) once per layout
# and remembers it; per message it then runs the meta checks and the value checks below. Each returns False
# instead of raising: the codec then runs validate() (or its full decoder), which raises with the exact reason.
# (view dtype, offset in the data section, count, finite?, low, high: a number, or a uint8 array of bounds per byte)
ValueCheck = tuple[np.dtype, int, int, bool, "float | None", "float | np.ndarray | None"]
_CHECK_CHUNK = 1 << 20  # values per check: bounds the temporary of np.isfinite
_MAX_MASK = 1 << 20  # bytes of a per-byte bound (one per remembered layout)


def meta_ok(kind: str, meta: dict) -> bool:
    """Checks 16-20 of ``meta`` for message type ``kind`` pass (False: validate() would raise, or maybe not)."""
    try:
        _validate_meta(SCHEMAS[kind], meta)
    except ProtocolError:
        return False
    return True


def check_layout(kind: str, arrays: list[tuple[str, str, tuple[int, ...]]]) -> None:
    """Checks 15 and 21-23 (``weights``: their count, name, dtype and size checks) of a layout.

    ``arrays`` holds (name, dtype name, shape) per array, in message order. Raises ProtocolError (the
    checks that also look at values come in another order in validate(): use this only to accept).
    """
    schema = SCHEMAS[kind]
    names = [name for name, _, _ in arrays]
    if len(set(names)) != len(names):
        raise ProtocolError("schema", f"{kind}: an array name appears twice")
    if schema.free_arrays:
        _check_free_count(kind, dict.fromkeys(names))
        for name, dtype_name, shape in arrays:
            _check_free_structure(kind, name, dtype_name, math.prod(shape))
        return
    given = {name: (dtype_name, shape) for name, dtype_name, shape in arrays}
    if given.keys() != schema.arrays.keys():
        raise ProtocolError("schema", f"{kind}: not the schema's arrays")
    dims: dict[str, int] = {}
    for name, spec in schema.arrays.items():
        _check_structure(kind, name, spec, *given[name], dims)


def value_class(kind: str, name: str, dtype: np.dtype) -> tuple | None:
    """What checks 24-25 do to array ``name`` of this dtype: arrays of one class can be checked as one run."""
    schema = SCHEMAS.get(kind)
    if schema is None or not (schema.free_arrays or name in schema.arrays):
        return None  # not in a valid message: no checks to group it with
    low, high = (None, None) if schema.free_arrays else (schema.arrays[name].low, schema.arrays[name].high)
    if dtype.kind == "i" and dtype.itemsize == 1 and low is not None and low >= 0 and high is not None \
            and high <= 127:
        dtype = np.dtype("u1")  # int8 in [low, high] <=> its bytes as uint8 in [low, high] (negatives are >= 128)
    if dtype.kind == "u" and low is not None and low <= 0:
        low = None  # unsigned: always >= 0
    finite = dtype.kind == "f"
    if not finite and low is None and high is None:
        return None
    return dtype, finite, low, high


def value_plan(kind: str, placed: list[tuple[str, np.dtype, int, int]]) -> tuple[ValueCheck, ...]:
    """Checks 24-25 over a frame's data section, for arrays placed as (name, dtype, offset, count).

    Arrays of one class that touch or overlap (or lie < 8 bytes apart where zero bytes would pass the check)
    are checked as one run: a run passes only if each of its arrays would pass. A run may also cover padding
    between arrays, so a frame can fail it and still be valid: the caller then runs the full checks.
    """
    groups: dict[tuple, list[tuple[int, int]]] = {}
    for name, dtype, offset, count in placed:
        cls = value_class(kind, name, dtype) if count else None
        if cls is not None:
            groups.setdefault(cls, []).append((offset, offset + count * dtype.itemsize))
    plan: list[ValueCheck] = list(_bytewise_checks(groups))
    for (dtype, finite, low, high), spans in groups.items():
        zero_ok = (low is None or low <= 0) and (high is None or high >= 0)
        runs: list[list[int]] = []
        for start, end in sorted(spans):
            if runs and (start <= runs[-1][1] or (zero_ok and start - runs[-1][1] < 8)):
                runs[-1][1] = max(runs[-1][1], end)
            else:
                runs.append([start, end])
        step = _CHECK_CHUNK * dtype.itemsize
        for start, end in runs:  # offsets are multiples of 8, so every run is whole values of dtype
            for at in range(start, end, step):
                plan.append((dtype, at, (min(end, at + step) - at) // dtype.itemsize, finite, low, high))
    return tuple(plan)


def _bytewise_checks(groups: dict[tuple, list[tuple[int, int]]]) -> list[ValueCheck]:
    """Take from ``groups`` the integer checks that are a bound on each byte, as one check of a byte range.

    Little-endian data: a one-byte value <= ``high`` is its byte <= ``high``; a wider signed value >= 0 is its
    last byte <= 0x7F. One comparison with a per-byte bound (0xFF where nothing is checked: padding, other
    arrays) then checks flags and non-negative counters together, exactly.
    """
    picked = []  # (class, {byte position in a value: its bound})
    for cls in groups:
        dtype, _, low, high = cls
        if dtype.kind == "u" and dtype.itemsize == 1 and low is None and high is not None and 0 <= high < 255:
            picked.append((cls, {0: int(high)}))
        elif dtype.kind == "i" and dtype.itemsize > 1 and low == 0 and high is None:
            picked.append((cls, {dtype.itemsize - 1: 0x7F}))
    spans = [(span, cls[0].itemsize, bound) for cls, bound in picked for span in groups[cls]]
    if len(spans) < 2:
        return []
    start, end = min(s for (s, _), _, _ in spans), max(e for (_, e), _, _ in spans)
    if end - start > min(_MAX_MASK, 2 * sum(e - s for (s, e), _, _ in spans) + 4096):  # far apart, or huge
        return []
    mask = np.full(end - start, 0xFF, np.uint8)
    for (s, e), itemsize, bound in spans:
        for position, limit in bound.items():
            view = mask[s - start + position:e - start:itemsize]
            np.minimum(view, limit, out=view)
    for cls, _ in picked:
        del groups[cls]
    mask.flags.writeable = False
    return [(np.dtype("u1"), start, end - start, False, None, mask)]


def values_ok(buf: bytes, base: int, plan: tuple[ValueCheck, ...]) -> bool:
    """``plan`` (from value_plan) passes on the data section of ``buf`` that starts at ``base``."""
    for dtype, offset, count, finite, low, high in plan:
        values = np.frombuffer(buf, dtype, count, base + offset)
        if finite and not np.isfinite(values).all():
            return False
        if low is not None and values.min() < low:
            return False
        if high is not None:
            if type(high) is np.ndarray:  # a bound per byte
                if np.greater(values, high).any():
                    return False
            elif values.max() > high:
                return False
    return True
