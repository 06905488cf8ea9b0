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

Speed: both directions check an array table (names, dtypes, shapes, offsets) once and remember it (a
``_Layout``, keyed by the array names and shapes when encoding and by the table's exact header bytes when
decoding). A message with a known table then gets its meta checks and its value checks only, the latter
over whole runs of arrays at once (protocol.schemas.value_plan); anything that fails there, or any table
not seen before, goes through the full checks, which give the reason. The decoded arrays are views of
one structured view of the data section.

Compiled: where protocol/_fastcodec.c was built at install, a known layout's per-message work (meta checks,
meta JSON written or read, arrays copied, value checks, array views) runs in one C call per message. It only
ever accepts what the Python checks accept, and answers "not mine" for anything else (meta JSON with spaces
or escapes, an array that is not C-contiguous, any failed check), which then takes the Python path above.
tests/test_fastcodec.py holds both paths to the same bytes and the same refusals.
"""

from __future__ import annotations

import json
import json.encoder
import json.scanner
import math
import operator
import os
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from protocol import schemas as _schemas
from protocol.errors import ProtocolError

MAGIC = b"NVST"
SCHEMA_VERSION = 2  # protocol/README.md, Versions: what each version changed
PREFIX = struct.Struct("<4sHHI")
MAX_HEADER_BYTES = 1 << 20
ALIGN = 8
DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"), "float64": np.dtype("<f8"), "int8": np.dtype("i1"), "uint8": np.dtype("u1"),
    "int32": np.dtype("<i4"), "int64": np.dtype("<i8"),
}
_DTYPE_NAMES = {v: k for k, v in DTYPES.items()}  # also "=f4" etc.: equal dtypes


@dataclass
class Message:
    """A decoded (or to-be-encoded) message: its type, JSON metadata and named arrays."""

    type: str
    meta: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def _pad(n: int) -> int:
    return (-n) % ALIGN


_ZEROS = tuple(b"\0" * n for n in range(ALIGN))
_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
_scan_json = json.scanner.make_scanner(json.JSONDecoder())  # what json.loads runs, less its checks around
_ARRAYS_KEY = b',"arrays":'
_MAX_LAYOUTS = 64  # remembered layouts per direction (the cache is emptied when full)
_MAX_LAYOUT_SUFFIX = 64 * 1024  # header bytes of the array table of a remembered decoding layout


@dataclass(frozen=True)
class _Layout:
    """Where each array of a message lies, checked once: names, dtypes, shapes, offsets (checks 14-15, 21-23).

    ``arrays``: (name, shape, dtype, offset in the data section) in header order; ``end``: the data section
    must be at least this long; ``checks``: the value checks (24-25, protocol.schemas.value_plan); ``suffix``:
    the header bytes from ``,"arrays":`` to its end; ``pads``: zero padding after each array (encoding);
    ``record``: a structured dtype with one field per array, so that one view of the data section gives
    every array as a view of one of its fields (decoding).
    """

    kind: str
    max_bytes: int
    arrays: tuple[tuple[str, tuple[int, ...], np.dtype, int], ...]
    end: int
    checks: tuple
    suffix: bytes
    pads: tuple[bytes, ...]
    head: bytes  # the header's start, up to the meta object
    record: np.dtype | None
    given: tuple  # (shape, dtype) of each array in message order (encoding: the arrays it fits)
    names: tuple[str, ...]  # of the arrays, in header order
    padded: bool  # some array is followed by padding
    compiled: Any  # a protocol._fastcodec.Layout of the same checks (and arrays, to encode), or None

    @staticmethod
    def make(kind: str, arrays: list[tuple[str, tuple[int, ...], np.dtype, int]], suffix: bytes,
             given: tuple = ()) -> _Layout:
        placed = [(name, dtype, offset, math.prod(shape)) for name, shape, dtype, offset in arrays]
        end = max((offset + count * dtype.itemsize for _, dtype, offset, count in placed), default=0)
        pads = tuple(_ZEROS[_pad(count * dtype.itemsize)] for _, dtype, _, count in placed)
        head = b'{"type":' + _JSON.encode(kind).encode() + b',"meta":'
        record = None
        if end:
            try:
                record = np.dtype({"names": [a[0] for a in arrays], "formats": [(a[2], a[1]) for a in arrays],
                                   "offsets": [a[3] for a in arrays], "itemsize": end})
            except (TypeError, ValueError):  # one view per array instead
                record = None
        schema = _schemas.SCHEMAS.get(kind)  # None: not a valid message (validate() was switched off)
        checks = _schemas.value_plan(kind, placed)
        return _Layout(kind, schema.max_bytes if schema else 0, tuple(arrays), end, checks, suffix, pads, head,
                       record, given, tuple(name for name, _, _, _ in arrays), any(pads),
                       _compiled_layout(kind, checks, arrays, head, suffix))


# The compiled fast path (protocol/_fastcodec.c, built at install where a C compiler is found): the same checks
# as the Python code below, in one pass each; NAVISTAR_PURE_PYTHON_CODEC=1 switches it off.
try:
    from protocol import _fastcodec
except ImportError:  # built without a compiler: the pure-Python path
    _fastcodec = None
_COMPILED = _fastcodec is not None and os.environ.get("NAVISTAR_PURE_PYTHON_CODEC", "") != "1"
_COMPILED_TYPES = {np.dtype(name): name for name in ("float32", "float64", "int8", "uint8", "int32", "int64")}


def compiled_path() -> bool:
    """Whether the codec runs its compiled fast path (False: pure Python, same results)."""
    return _COMPILED


def use_compiled_path(enabled: bool) -> None:
    """Switch the compiled fast path on or off (for tests and benchmarks); forgets every remembered layout."""
    global _COMPILED
    if enabled and _fastcodec is None:
        raise RuntimeError("protocol._fastcodec is not built (no C compiler at install?): reinstall with gcc")
    _COMPILED = enabled
    _ENCODING.clear()
    _DECODING.clear()


def _compiled_layout(kind: str, checks: tuple, arrays, head: bytes, suffix: bytes) -> Any:
    if not _COMPILED or kind not in _schemas.SCHEMAS:
        return None
    try:
        compiled_checks = tuple((getattr(_fastcodec, _COMPILED_TYPES[dtype]), offset, count, finite, low,
                                 high.tobytes() if type(high) is np.ndarray else high)
                                for dtype, offset, count, finite, low, high in checks)
        slots = tuple((name, dtype, tuple(shape), offset) for name, shape, dtype, offset in arrays)
        return _fastcodec.Layout(_compiled_fields(kind), compiled_checks, slots, head, suffix,
                                 _schemas.SCHEMAS[kind].max_bytes, SCHEMA_VERSION)
    except (KeyError, ValueError, TypeError, OverflowError):  # a check or an array it does not handle
        return None


def _compiled_fields(kind: str) -> tuple:
    """The meta fields of ``kind`` as protocol._fastcodec takes them (KeyError: a kind of field it lacks)."""
    kinds = {int: _fastcodec.INT, float: _fastcodec.FLOAT, str: _fastcodec.STR, dict: _fastcodec.DICT,
             bool: _fastcodec.BOOL}
    fields = []
    for name, spec in _schemas.SCHEMAS[kind].meta.items():
        check = (_fastcodec.NO_CHECK if spec.check is None else
                 _fastcodec.ID_CHECK if spec.check is _schemas.is_id else _fastcodec.CALL_CHECK)
        fields.append((name, kinds[spec.kind], spec.required, spec.min, spec.max, check, spec.check))
    return tuple(fields)


_ENCODING: dict[tuple, list[_Layout]] = {}  # (type, array names in message order) -> layouts, newest first
_DECODING: dict[bytes, tuple[_Layout, ...]] = {}  # header bytes from ',"arrays":' to the end -> layout per type


def _remember(cache: dict, key: Any, value: Any) -> None:
    if key not in cache and len(cache) >= _MAX_LAYOUTS:
        cache.clear()
    cache[key] = value


def encode(message: Message) -> bytes:
    """Serialise ``message`` (validated against its schema first, so we never send what we'd reject).

    The reference encoder writes the arrays in header order: those with the same value checks (float32;
    0/1 flags; int64 >= 0; ...) next to each other, so that receivers check each group at once.
    """
    kind, meta, arrays = message.type, message.meta, message.arrays
    if type(arrays) is dict and type(meta) is dict and type(kind) is str:
        known = _ENCODING.get((kind, *arrays))
        if known is not None and known[0].compiled is not None:
            for layout in known:  # each checks meta, every array's type, dtype, shape and contiguity, the values
                frame = layout.compiled.encode(meta, arrays) if layout.compiled is not None else None
                if frame is not None:
                    return frame
        # else (also when no compiled layout took it: an array is not C-contiguous, meta holds a non-ASCII string,
        # a check failed...)
        if known is not None and set(map(type, arrays.values())) <= _NDARRAY:
            given = tuple(map(_SHAPE_DTYPE, arrays.values()))
            layout = next((layout for layout in known if layout.given == given), None)
            if layout is not None and _schemas.meta_ok(kind, meta):
                frame, data_start = _build(layout, "".join(_meta_json(meta, 0)), arrays)
                if not _schemas.values_ok(frame, data_start, layout.checks):
                    _schemas.validate(message)  # says which check failed
                return frame
    _schemas.validate(message)
    converted = {}
    for name, array in message.arrays.items():
        arr = np.ascontiguousarray(array)
        dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        converted[name] = arr.astype(dtype, copy=False)
    layout = _encoding_layout(kind, converted)
    frame, _ = _build(layout, _JSON.encode(meta), converted)
    if type(arrays) is dict and type(meta) is dict and type(kind) is str and _layout_is_valid(layout) \
            and set(map(type, arrays.values())) <= _NDARRAY and all(a.dtype in _DTYPE_NAMES for a in arrays.values()):
        known = _ENCODING.get((kind, *arrays), [])
        _remember(_ENCODING, (kind, *arrays), [layout, *known[:7]])
    return frame


_NDARRAY = {np.ndarray}
_SHAPE_DTYPE = operator.attrgetter("shape", "dtype")
# json.dumps(meta, separators=(",", ":"), allow_nan=False) without its per-call set-up or circularity check
# (meta that passed its checks holds numbers, strings and at most a dict of numbers)
_meta_json = json.encoder.c_make_encoder(None, _JSON.default, json.encoder.encode_basestring_ascii, None, ":", ",",
                                         False, False, False) if json.encoder.c_make_encoder else _JSON.iterencode


def _encoding_layout(kind: str, arrays: dict[str, np.ndarray]) -> _Layout:
    classes: dict[Any, int] = {}  # value class -> rank, in order of first appearance
    rank = {name: classes.setdefault(_schemas.value_class(kind, name, arr.dtype), len(classes))
            for name, arr in arrays.items()}
    names = sorted(arrays, key=rank.__getitem__)  # stable: message order within a class
    placed, entries, offset = [], [], 0
    for name in names:
        arr = arrays[name]
        placed.append((name, arr.shape, arr.dtype, offset))
        entries.append({"name": name, "dtype": _DTYPE_NAMES[arr.dtype], "shape": list(arr.shape), "offset": offset})
        offset += arr.nbytes + _pad(arr.nbytes)
    suffix = _ARRAYS_KEY + _JSON.encode(entries).encode() + b"}"
    given = tuple((a.shape, a.dtype) for a in arrays.values())
    return _Layout.make(kind, placed, suffix, given)


def _layout_is_valid(layout: _Layout) -> bool:
    """The layout passes every check that does not look at values (protocol.schemas.check_layout)."""
    if layout.kind not in _schemas.SCHEMAS:
        return False
    try:
        _schemas.check_layout(layout.kind, [(name, _DTYPE_NAMES[dtype], shape)
                                            for name, shape, dtype, _ in layout.arrays])
    except ProtocolError:
        return False
    return True


def _build(layout: _Layout, meta: str, arrays: dict[str, np.ndarray]) -> tuple[bytes, int]:
    """The frame of a message laid out by ``layout`` (``meta``: its JSON), and where its data section starts."""
    header = layout.head + meta.encode() + layout.suffix
    data_start = PREFIX.size + len(header) + _pad(PREFIX.size + len(header))
    parts: list[Any] = [PREFIX.pack(MAGIC, SCHEMA_VERSION, 0, len(header)), header,
                        _ZEROS[data_start - PREFIX.size - len(header)]]
    if layout.padded:
        for name, pad in zip(layout.names, layout.pads, strict=True):
            parts.append(arrays[name])
            if pad:
                parts.append(pad)
    else:  # every array a multiple of 8 bytes long
        parts += map(arrays.__getitem__, layout.names)
    try:
        return b"".join(parts), data_start
    except TypeError:  # an array that is not C-contiguous has no flat buffer
        return b"".join([p if isinstance(p, bytes) else np.ascontiguousarray(p) for p in parts]), data_start


def decode(payload: bytes | bytearray | memoryview, expected_type: str | None = None) -> Message:
    """Parse and fully validate one frame; raise :class:`ProtocolError` on anything wrong.

    The arrays are read-only views of the payload (a copy of it unless it is ``bytes``), never of a buffer the
    caller may reuse.
    """
    if type(payload) is not bytes:
        payload = bytes(memoryview(payload))
    size = len(payload)
    if size < PREFIX.size:
        raise ProtocolError("truncated", f"{size} bytes is shorter than the {PREFIX.size}-byte prefix")
    magic, version, reserved, header_len = PREFIX.unpack_from(payload, 0)
    if magic != MAGIC:
        raise ProtocolError("bad_magic", f"expected {MAGIC!r}, got {bytes(magic)!r}")
    if version != SCHEMA_VERSION:
        raise ProtocolError("version", f"schema version {version}, this build speaks {SCHEMA_VERSION}")
    if reserved != 0:
        raise ProtocolError("header", f"reserved field must be 0, got {reserved}")
    if header_len > MAX_HEADER_BYTES:
        raise ProtocolError("header", f"header length {header_len} exceeds the {MAX_HEADER_BYTES}-byte limit")
    if PREFIX.size + header_len > size:
        raise ProtocolError("header", f"header length {header_len} runs past the end of the {size}-byte frame")
    message = _decode_known_layout(payload, PREFIX.size + header_len, expected_type)
    return message if message is not None else _decode_in_full(payload, PREFIX.size + header_len, expected_type)


def _split_header(payload: bytes, header_end: int, at: int) -> dict | None:
    """The header before ``,"arrays":`` at ``at`` parsed, if the header is that plus an array table.

    If the header up to (not including) that key, closed with ``}``, is a JSON object of exactly ``type`` and
    ``meta``, and the rest is ``,"arrays":<JSON value>}``, the whole header is that object plus ``arrays``: the
    key cannot lie inside a string (the quote after the comma would end it, and a letter cannot follow), so it
    is a key of the outermost object, whose closing brace is the last byte.
    """
    if payload[header_end - 1] != 0x7D:  # "}"
        return None
    try:  # json.loads less its whitespace handling: none before or after (else the full decoder decides)
        text = payload[PREFIX.size:at].decode("utf-8") + "}"
        head, end = _scan_json(text, 0)
    except (ValueError, RecursionError, StopIteration):
        return None
    if end != len(text):
        return None
    if type(head) is not dict or len(head) != 2 or type(head.get("type")) is not str \
            or type(head.get("meta")) is not dict:
        return None
    return head


def _decode_known_layout(payload: bytes, header_end: int, expected_type: str | None) -> Message | None:
    """The message, if its array table is one already checked; None: decode it in full (also to say why not)."""
    at = payload.rfind(_ARRAYS_KEY, PREFIX.size, header_end)
    layouts = _DECODING.get(payload[at:header_end]) if at >= 0 and header_end - at <= _MAX_LAYOUT_SUFFIX else None
    if layouts is None:
        return None
    if layouts[0].compiled is not None:  # each checks its header, size and values, and reads meta's usual JSON
        for layout in layouts:
            decoded = layout.compiled.decode(payload, header_end) if layout.compiled is not None else None
            if decoded is not None:
                if expected_type is not None and layout.kind != expected_type:
                    return None
                return Message(layout.kind, *decoded)
    # else (also when no compiled layout took it: meta with whitespace or escapes, a value check failed, ...)
    head = _split_header(payload, header_end, at)
    if head is None:
        return None
    kind, meta = head["type"], head["meta"]
    layout = next((layout for layout in layouts if layout.kind == kind), None)
    if layout is None or (expected_type is not None and kind != expected_type):
        return None
    data_start = header_end + _pad(header_end)
    if not data_start + layout.end <= len(payload) <= layout.max_bytes:
        return None
    if not _schemas.meta_ok(kind, meta):
        return None
    if not (layout.compiled.values_ok(payload, data_start) if layout.compiled is not None
            else _schemas.values_ok(payload, data_start, layout.checks)):
        return None
    if layout.record is None:
        arrays = {name: np.ndarray(shape, dtype, payload, data_start + offset)
                  for name, shape, dtype, offset in layout.arrays}
    else:
        record = np.ndarray((), layout.record, payload, data_start)  # read-only: payload is bytes
        arrays = {name: record[name] for name in layout.names}
    return Message(kind, meta, arrays)


def _decode_in_full(payload: bytes, header_end: int, expected_type: str | None) -> Message:
    SCHEMAS = _schemas.SCHEMAS
    try:
        header = json.loads(payload[PREFIX.size:header_end].decode("utf-8"))
    except (ValueError, RecursionError) as err:  # also a number of more than 4300 digits
        raise ProtocolError("header", f"header is not UTF-8 JSON ({str(err)[:200]})") from None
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
    data_start = header_end + _pad(header_end)
    if data_start > len(payload):  # the padding is part of every frame, also of one without arrays
        raise ProtocolError("truncated", f"the {len(payload)}-byte frame ends inside the zero padding after the "
                                         f"header: the data section starts at byte {data_start} (a multiple of 8)")
    if len(payload) > schema.max_bytes:
        raise ProtocolError("size", f"{len(payload)} bytes exceeds the {schema.max_bytes}-byte limit of {kind!r}")
    data_len = len(payload) - data_start
    arrays = {}
    for entry in entries:
        name, arr = _read_array(payload, data_start, data_len, entry)
        if name in arrays:
            raise ProtocolError("schema", f"array {name!r} appears twice")
        arrays[name] = arr
    message = Message(kind, meta, arrays)
    _schemas.validate(message)
    _learn_layout(payload, header_end, kind, entries)
    return message


def _learn_layout(payload: bytes, header_end: int, kind: str, entries: list[dict]) -> None:
    """Remember the array table of a frame that passed every check, to check only meta and values next time."""
    at = payload.rfind(_ARRAYS_KEY, PREFIX.size, header_end)
    if at < 0 or header_end - at > _MAX_LAYOUT_SUFFIX:
        return
    head = _split_header(payload, header_end, at)
    if head is None or head["type"] != kind:
        return
    suffix = payload[at:header_end]
    try:
        table = json.loads(suffix[len(_ARRAYS_KEY):-1].decode("utf-8"))
    except (ValueError, RecursionError):
        return
    if table != entries:  # cannot happen (see _split_header); a cheap guard
        return
    layout = _Layout.make(kind, [(e["name"], tuple(e["shape"]), DTYPES[e["dtype"]], e["offset"]) for e in entries],
                          suffix)
    if _layout_is_valid(layout):
        _remember(_DECODING, suffix, (layout, *(known for known in _DECODING.get(suffix, ()) if known.kind != kind)))


def _read_array(buf: bytes, data_start: int, data_len: int, entry: Any) -> tuple[str, np.ndarray]:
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

