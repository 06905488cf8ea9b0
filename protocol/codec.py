"""Binary codec for every navistar message: a small JSON header plus raw little-endian arrays.

Frame layout (all integers little-endian)::

    offset  size  field
    0       4     magic b"NVST"
    4       2     schema version (SCHEMA_VERSION)
    6       2     reserved, must be 0
    8       4     header length H in bytes
    12      H     header: UTF-8 JSON object {"type": str, "meta": {...}, "arrays": [...]}
    12+H    pad   zero bytes up to the next multiple of 8
    D       ...   data section: each array's bytes, C order, at its 8-aligned offset from D

The padding is always there, also in a frame without arrays (a frame shorter than D is ``truncated``);
bytes of the data section outside every array (e.g. a tail) are ignored but count toward the size limit.

Each entry of ``header.arrays`` is ``{"name": str, "dtype": str, "shape": [int, ...],
"offset": int}``; dtype is one of :data:`DTYPES`. Nothing is ever unpickled:
decoding is ``json.loads`` plus ``numpy.frombuffer`` on validated offsets.
:func:`decode` checks the frame and then the message's schema
(:mod:`protocol.schemas`), raising :class:`ProtocolError` with a short reason code.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAGIC = b"NVST"
SCHEMA_VERSION = 1
PREFIX = struct.Struct("<4sHHI")
MAX_HEADER_BYTES = 1 << 20
ALIGN = 8
DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"), "float64": np.dtype("<f8"), "int8": np.dtype("i1"), "uint8": np.dtype("u1"),
    "int32": np.dtype("<i4"), "int64": np.dtype("<i8"),
}
_DTYPE_NAMES = {v: k for k, v in DTYPES.items()}


class ProtocolError(ValueError):
    """An incoming message was rejected. ``reason`` is a short machine-readable code."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class Message:
    """A decoded (or to-be-encoded) message: its type, JSON metadata and named arrays."""

    type: str
    meta: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def _pad(n: int) -> int:
    return (-n) % ALIGN


def encode(message: Message) -> bytes:
    """Serialise ``message`` (validated against its schema first, so we never send what we'd reject)."""
    from protocol.schemas import validate

    validate(message)
    entries, offset, chunks = [], 0, []
    for name, array in message.arrays.items():
        arr = np.ascontiguousarray(array)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        arr = arr.astype(dtype, copy=False)
        entries.append({"name": name, "dtype": _DTYPE_NAMES[dtype], "shape": list(arr.shape), "offset": offset})
        raw = arr.tobytes()
        chunks += [raw, b"\0" * _pad(len(raw))]
        offset += len(raw) + _pad(len(raw))
    header = json.dumps({"type": message.type, "meta": message.meta, "arrays": entries},
                        separators=(",", ":"), allow_nan=False).encode()
    prefix = PREFIX.pack(MAGIC, SCHEMA_VERSION, 0, len(header))
    return b"".join([prefix, header, b"\0" * _pad(PREFIX.size + len(header)), *chunks])


def decode(payload: bytes | bytearray | memoryview, expected_type: str | None = None) -> Message:
    """Parse and fully validate one frame; raise :class:`ProtocolError` on anything wrong."""
    from protocol.schemas import SCHEMAS, validate

    buf = memoryview(payload).cast("B")
    if len(buf) < PREFIX.size:
        raise ProtocolError("truncated", f"{len(buf)} bytes is shorter than the {PREFIX.size}-byte prefix")
    magic, version, reserved, header_len = PREFIX.unpack_from(buf, 0)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", f"expected {MAGIC!r}, got {bytes(magic)!r}")
    if version != SCHEMA_VERSION:
        raise ProtocolError("version", f"schema version {version}, this build speaks {SCHEMA_VERSION}")
    if reserved != 0:
        raise ProtocolError("header", f"reserved field must be 0, got {reserved}")
    if header_len > MAX_HEADER_BYTES:
        raise ProtocolError("header", f"header length {header_len} exceeds the {MAX_HEADER_BYTES}-byte limit")
    if PREFIX.size + header_len > len(buf):
        raise ProtocolError("header", f"header length {header_len} runs past the end of the {len(buf)}-byte frame")
    try:
        header = json.loads(bytes(buf[PREFIX.size:PREFIX.size + header_len]).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ProtocolError("header", f"header is not UTF-8 JSON ({err})") from None
    if not isinstance(header, dict) or set(header) != {"type", "meta", "arrays"}:
        raise ProtocolError("header", "header must be an object with exactly type, meta, arrays")
    kind, meta, entries = header["type"], header["meta"], header["arrays"]
    if not isinstance(kind, str) or kind not in SCHEMAS:
        raise ProtocolError("unknown_type", f"message type {kind!r} is not one of {sorted(SCHEMAS)}")
    if expected_type is not None and kind != expected_type:
        raise ProtocolError("unexpected_type", f"expected a {expected_type!r} message, got {kind!r}")
    if not isinstance(meta, dict) or not isinstance(entries, list):
        raise ProtocolError("header", "meta must be an object and arrays a list")
    schema = SCHEMAS[kind]
    data_start = PREFIX.size + header_len + _pad(PREFIX.size + header_len)
    if data_start > len(buf):  # the padding is part of every frame, also of one without arrays
        raise ProtocolError("truncated", f"the {len(buf)}-byte frame ends inside the zero padding after the header: "
                                         f"the data section starts at byte {data_start} (a multiple of 8)")
    if len(buf) > schema.max_bytes:
        raise ProtocolError("size", f"{len(buf)} bytes exceeds the {schema.max_bytes}-byte limit of {kind!r}")
    data_len = len(buf) - data_start
    arrays = {}
    for entry in entries:
        name, arr = _read_array(buf, data_start, data_len, entry)
        if name in arrays:
            raise ProtocolError("schema", f"array {name!r} appears twice")
        arrays[name] = arr
    message = Message(kind, meta, arrays)
    validate(message)
    return message


def _read_array(buf: memoryview, data_start: int, data_len: int, entry: Any) -> tuple[str, np.ndarray]:
    if not isinstance(entry, dict) or set(entry) != {"name", "dtype", "shape", "offset"}:
        raise ProtocolError("header", f"array entry must have name, dtype, shape, offset: {str(entry)[:80]}")
    name, dtype_name, shape, offset = entry["name"], entry["dtype"], entry["shape"], entry["offset"]
    if not isinstance(name, str) or not name:
        raise ProtocolError("header", f"array name must be a non-empty string, got {name!r}")
    if dtype_name not in DTYPES:
        raise ProtocolError("dtype", f"array {name!r}: dtype {dtype_name!r} not in {sorted(DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 2**31 for d in shape)):
        raise ProtocolError("shape", f"array {name!r}: shape must be <= 8 non-negative ints, got {shape!r}")
    if not isinstance(offset, int) or isinstance(offset, bool) or offset < 0 or offset % ALIGN:
        raise ProtocolError("header", f"array {name!r}: offset must be a non-negative multiple of 8, got {offset!r}")
    dtype = DTYPES[dtype_name]
    count = math.prod(shape)  # Python integers: a shape whose product overflows int64 is just "too big"
    nbytes = count * dtype.itemsize
    if nbytes >= 2**63:
        raise ProtocolError("shape", f"array {name!r}: shape {shape} holds more bytes than int64 can count")
    if offset + nbytes > data_len:
        raise ProtocolError("size", f"array {name!r}: {nbytes} bytes at offset {offset} overrun the data section")
    arr = np.frombuffer(buf, dtype=dtype, count=count, offset=data_start + offset).reshape(shape)
    return name, arr
