"""The codec's compiled fast path (protocol/_fastcodec.c) against its pure-Python path: same frames, same verdicts.

tests/test_protocol.py runs every codec test on both paths; these tests feed both paths the same inputs, many of
them made to sit on the edge of what the compiled path handles (JSON it does not read, meta it must refuse,
values next to the bounds), and require equal results: the same bytes out, or the same refusal reason.
"""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from protocol import SCHEMA_VERSION, Message, ProtocolError, codec, decode, encode, schemas
from protocol.codec import PREFIX
from protocol.keys import check_id

pytestmark = pytest.mark.skipif(codec._fastcodec is None, reason="protocol._fastcodec is not built")


@pytest.fixture
def both():
    """Run a function on the compiled path and on the Python path (each with nothing remembered)."""
    before = codec.compiled_path()

    def run(fn):
        results = []
        for compiled in (True, False):
            codec.use_compiled_path(compiled)
            results.append(fn())
        return results

    yield run
    codec.use_compiled_path(before)


def _typed(value):
    """A value with the types of everything in it (1 and 1.0 and True compare equal in Python)."""
    if isinstance(value, dict):
        return {k: _typed(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return value.dtype.str, value.shape, value.tobytes(), value.flags.writeable
    return type(value).__name__, repr(value)


def _encoded(message: Message):
    try:
        return encode(message)
    except ProtocolError as err:
        return err.reason
    except (TypeError, ValueError) as err:  # what the Python path raises for some non-JSON meta
        return type(err).__name__


def _decoded(payload: bytes):
    try:
        message = decode(payload)
    except ProtocolError as err:
        return err.reason
    return message.type, _typed(message.meta), _typed(message.arrays)


def transitions(b=4, meta=None, seed=0, **changes) -> Message:
    rng = np.random.default_rng(seed)

    def f32(*shape):
        return rng.normal(size=shape).astype(np.float32)

    obs = {"agents": f32(b, 2, 3, 5), "visible": rng.integers(0, 2, (b, 2, 3)).astype(np.uint8), "robot": f32(b, 8)}
    arrays = {**obs, **{f"next_{k}": v.copy() for k, v in obs.items()}, "action": f32(b, 2), "reward": f32(b),
              "reward_components": f32(b, 5), "terminated": np.zeros(b, np.uint8), "truncated": np.zeros(b, np.uint8),
              "episode_id": np.arange(b, dtype=np.int64), "step": np.arange(b, dtype=np.int32),
              "policy_version": np.full(b, 3, dtype=np.int64)}
    arrays.update(changes)
    return Message("transitions", meta if meta is not None else {"actor_id": "a0", "seq": 1, "sent_at": 2.5}, arrays)


class _Int(int):
    pass


class _Str(str):
    pass


# Meta values on both sides of every kind of check: types (bool is not an int, an int is a float), bounds,
# non-finite and huge numbers, the ID pattern (a trailing newline), lengths, subclasses, JSON the compiled
# writer leaves to Python (non-ASCII, quotes, backslashes, control characters).
META_VALUES = [0, 1, -1, 7, 2**62, 2**62 + 1, 10**400, True, False, None, 0.0, -0.0, 1.5, -1e-9, 1e308, float("nan"),
               float("inf"), -float("inf"), _Int(3), "a0", "a0\n", "", "x" * 64, "x" * 65, "x" * 4097, "é", 'a"b',
               "a\\b", "a\tb", _Str("a0"), {}, {"k": 1.0}, {"k": float("nan")}, {"k": "v"}, {"k": {"n": 1}}, [1],
               (1,), b"a0"]


@pytest.mark.parametrize("kind", ["transitions", "status", "sample_refused", "weights", "preference_label",
                                  "label_ack", "sample_request", "sample"])
def test_meta_checks_and_json_agree(both, kind):
    rng = np.random.default_rng(hash(kind) % 2**32)
    valid = {
        "transitions": transitions(),
        "status": Message("status", {"role": "actor", "id": "a0", "state": "running", "stats": {"steps": 5.0}}),
        "sample_refused": Message("sample_refused", {"reason": "empty", "retry_after": 0.5}),
        "weights": Message("weights", {"version": 2, "model": "policy", "fingerprint": "abc"},
                           {"w": np.ones((2, 3), np.float32)}),
        "preference_label": Message("preference_label", {"query_id": "q1", "source_id": "s", "label": "left"}),
        "label_ack": Message("label_ack", {"query_id": "q", "accepted": True, "reason": "", "detail": "ok",
                                           "labels": 3}),
        "sample_request": Message("sample_request", {"learner_id": "l", "batch_size": 256, "after": 5}),
        "sample": Message("sample", {"replay_size": 10, "inserts": 10, "samples": 4}, transitions().arrays),
    }[kind]
    fields = [*schemas.SCHEMAS[kind].meta, "unknown"]
    cases = [dict(valid.meta)]
    for name in fields:  # each field set to each value, or left out
        for value in [*META_VALUES, "missing"]:
            meta = dict(valid.meta)
            if value == "missing":
                meta.pop(name, None)
            else:
                meta[name] = value
            cases.append(meta)
    for _ in range(200):  # and a few at once
        meta = dict(valid.meta)
        for name in rng.choice(fields, size=3):
            meta[name] = META_VALUES[int(rng.integers(len(META_VALUES)))]
        cases.append(meta)
    accepted = 0
    for meta in cases:
        message = Message(kind, meta, valid.arrays)

        def both_ways(message=message):
            encode(valid)  # the layout is remembered: the fast path (or its refusal) decides
            frame = _encoded(message)
            return frame, (_decoded(frame) if isinstance(frame, bytes) else None)

        compiled, python = both(both_ways)
        assert compiled == python, meta
        accepted += isinstance(compiled[0], bytes)
    assert 0 < accepted < len(cases)


def test_ids_with_a_trailing_newline_are_refused(both):
    """ID_PATTERN ended in "$", which also matches before a final newline: "a0\\n" passed as an actor id."""
    for result in both(lambda: _encoded(transitions(meta={"actor_id": "a0\n", "seq": 1, "sent_at": 0.0}))):
        assert result == "schema"
    def status(node_id: str) -> bytes:
        meta = {"role": "actor", "id": node_id, "state": "s"}
        return _frame_of(json.dumps({"type": "status", "meta": meta, "arrays": []}, separators=(",", ":")).encode())

    def warm_then_decode():
        assert isinstance(_decoded(status("a0")), tuple)  # twice: the second one is read with the known layout
        assert isinstance(_decoded(status("a0")), tuple)
        return _decoded(status("a0\n"))

    assert both(warm_then_decode) == ["schema", "schema"]
    with pytest.raises(ValueError, match="must be 1-64"):
        check_id("actor", "a0\n")


def _frame_of(header: bytes, data: bytes = b"") -> bytes:
    frame = struct.pack("<4sHHI", b"NVST", SCHEMA_VERSION, 0, len(header)) + header
    return frame + b"\0" * ((-len(frame)) % 8) + data


def _with_meta_text(raw: bytes, text: str) -> bytes:
    """``raw`` with its header's meta object replaced by ``text`` verbatim (any JSON, or not JSON)."""
    header_len = PREFIX.unpack_from(raw)[3]
    header = raw[PREFIX.size:PREFIX.size + header_len].decode()
    start = header.index('"meta":') + len('"meta":')
    end = header.rindex(',"arrays":')
    new = (header[:start] + text + header[end:]).encode()
    data_start = PREFIX.size + header_len + (-(PREFIX.size + header_len)) % 8
    return _frame_of(new, raw[data_start:])


NUMBERS = ["0", "-0", "7", "-7", "01", "1.", ".5", "1.0", "1e5", "1E+5", "1e-400", "1e400", "-1e400", "2.5e-3",
           "1" * 18, "1" * 19, "1" * 40, "1.5" + "0" * 40, "0x10", "+1", "-", "1e", "1e+", "NaN", "Infinity", "true",
           "null", '"7"', "1 ", " 1", "1,", "[1]"]


def test_meta_json_the_compiled_reader_skips_or_reads_decodes_alike(both):
    base = transitions()
    raw = encode(base)
    texts = [json.dumps(base.meta, separators=(",", ":")), json.dumps(base.meta), '{"actor_id":"a0","seq":1}',
             '{"seq":1,"sent_at":2.5,"actor_id":"a0"}', '{"actor_id":"a0","seq":1,"sent_at":2.5,"seq":2}',
             '{"actor_id":"\\u0061\\u0030","seq":1,"sent_at":2.5}', '{"actor_id":"a0","seq":1,"sent_at":2.5,}',
             '{"actor_id":"a0" ,"seq":1,"sent_at":2.5}', '{"actor_id":"a0","seq":1,"sent_at":2.5', '{}', '[]', '',
             '{"actor_id":"a0","seq":1,"sent_at":{"x":{"y":{"z":1}}}}', '{"actor_id":"é","seq":1,"sent_at":2.5}']
    texts += ['{"actor_id":"a0","seq":' + n + ',"sent_at":' + m + "}" for n in NUMBERS for m in ("2.5", n)]
    for text in texts:
        frame = _with_meta_text(raw, text)

        def warm_then_decode(frame=frame):
            decode(raw)
            decode(raw)  # the table is remembered: the compiled reader sees the frame first
            return _decoded(frame)

        compiled, python = both(warm_then_decode)
        assert compiled == python, text


def test_mutated_frames_decode_alike(both):
    """Random bytes changed anywhere (header, meta, arrays), frames cut short: the same verdict on both paths."""
    valid = [encode(transitions(b=3)), encode(transitions(b=8, seed=1)),
             encode(Message("status", {"role": "r", "id": "i", "state": "ok", "stats": {"x": 1.0, "y": -2}})),
             encode(Message("weights", {"version": 2, "model": "policy", "fingerprint": "f"},
                            {"a.w": np.ones((3, 5), np.float32), "b": np.zeros(7, np.float32)}))]
    rng = np.random.default_rng(3)
    frames = []
    for i in range(1200):
        raw = bytearray(valid[i % len(valid)])
        for _ in range(int(rng.integers(1, 3))):
            at = int(rng.integers(PREFIX.size, len(raw)))
            raw[at] = int(rng.choice([0, 1, 0x2C, 0x22, 0x7F, 0x80, 0xFF, int(rng.integers(0, 256))]))
        if i % 13 == 0:
            raw = raw[:int(rng.integers(PREFIX.size, len(raw)))]
        frames.append(bytes(raw))

    def decode_all():
        out = []
        for frame in frames:
            for raw in valid:
                decode(raw)
                decode(raw)
            out.append(_decoded(frame))
        return out

    compiled, python = both(decode_all)
    assert compiled == python
    assert {"ok", "non_finite", "range", "header"} <= {r if isinstance(r, str) else "ok" for r in compiled}


@pytest.mark.parametrize("dtype", ["float32", "float64", "int8", "uint8", "int32", "int64"])
def test_value_checks_agree_with_numpy_near_every_bound(dtype):
    """The compiled checks (finite, low, high, per-byte bounds) against protocol.schemas.values_ok."""
    rng = np.random.default_rng(1)
    dt = np.dtype(dtype)
    info = np.finfo(dt) if dt.kind == "f" else np.iinfo(dt)
    specials = [0, 1, 2, info.max, info.min] + ([-1] if dt.kind != "u" else []) \
        + ([np.nan, np.inf, -np.inf, info.tiny, -0.0] if dt.kind == "f" else [])
    bounds = [None, 0, 1, -1, 0.5, -0.5, 3, float(info.max), -1e30, 1e30, 2.0**63, -(2.0**63), 2.0**64]
    checked = 0
    for _ in range(300):
        count = int(rng.integers(1, 70))
        values = (rng.normal(size=count) * 2).astype(dt) if dt.kind == "f" else \
            rng.integers(-3 if dt.kind == "i" else 0, 4, count).astype(dt)
        for at in rng.integers(0, count, int(rng.integers(0, 3))):  # a few values at the edges
            values[at] = specials[int(rng.integers(len(specials)))]
        low, high = (bounds[int(rng.integers(len(bounds)))] for _ in range(2))
        finite = dt.kind == "f"
        plan = ((dt, 8, count, finite, low, high),)
        buf = b"\xaa" * 8 + values.tobytes() + b"\x55" * 8
        layout = codec._fastcodec.Layout((), ((getattr(codec._fastcodec, dtype), 8, count, finite, low, high),), (),
                                         b"", b"", 1 << 20, SCHEMA_VERSION)
        with np.errstate(invalid="ignore"):
            expected = schemas.values_ok(buf, 0, plan)
        assert layout.values_ok(buf, 0) == expected, (values, low, high)
        checked += expected
        # Out of the buffer: refused, never read.
        assert not layout.values_ok(buf[:8 + count * dt.itemsize - 1], 0)
        assert not layout.values_ok(buf, -1) and not layout.values_ok(buf, len(buf))
    assert 0 < checked < 300
    mask = rng.integers(0, 256, 64).astype(np.uint8)
    layout = codec._fastcodec.Layout((), ((codec._fastcodec.uint8, 0, 64, False, None, mask.tobytes()),), (), b"",
                                     b"", 1 << 20, SCHEMA_VERSION)
    for _ in range(100):
        data = rng.integers(0, 256, 64).astype(np.uint8)
        data = np.minimum(data, mask) if rng.random() < 0.5 else data
        assert layout.values_ok(data.tobytes(), 0) == schemas.values_ok(data.tobytes(), 0,
                                                                        ((np.dtype("u1"), 0, 64, False, None, mask),))


def test_compiled_decoder_refuses_what_it_cannot_read_safely():
    """Direct calls with bad positions or buffers: None, never a crash or a read past the frame."""
    raw = encode(transitions())
    decode(raw)
    decode(raw)
    header_end = PREFIX.size + PREFIX.unpack_from(raw)[3]
    (layout,) = codec._DECODING[raw[raw.rindex(b',"arrays":'):header_end]]
    assert layout.compiled.decode(raw, header_end) is not None
    for end in (-(2**40), -1, 0, 11, 12, header_end - 1, header_end + 1, len(raw), len(raw) + 1, 2**62):
        assert layout.compiled.decode(raw, end) is None
    assert layout.compiled.decode(raw[:header_end + 8], header_end) is None  # arrays cut off
    five = encode(transitions(b=5))  # its last array (step, int32) is 20 bytes: 4 bytes of padding follow
    decode(five)
    decode(five)
    five_end = PREFIX.size + PREFIX.unpack_from(five)[3]
    (layout5,) = codec._DECODING[five[five.rindex(b',"arrays":'):five_end]]
    assert layout5.compiled.decode(five[:-4], five_end) is not None  # the padding after the last array may go
    assert layout5.compiled.decode(five[:-5], five_end) is None
    assert layout.compiled.decode(raw + b"\0" * (64 << 20), header_end) is None  # over the size limit
    with pytest.raises(TypeError):
        layout.compiled.decode(bytearray(raw), header_end)  # views need immutable bytes
    assert codec._decode_known_layout(raw, header_end, "status") is None  # the type the caller expects


def test_encoded_frames_are_identical_and_fall_back_where_arrays_do_not_fit(both):
    base = transitions(b=5)
    variants = [base, transitions(b=5, action=np.asfortranarray(base.arrays["action"])),
                transitions(b=5, robot=np.ones((5, 16), np.float32)[:, ::2]),
                transitions(b=5, reward=np.ones(5, np.dtype(">f4"))),
                transitions(b=5, step=np.arange(5, dtype=np.int64)),
                transitions(b=5, episode_id=np.arange(5, dtype=np.longlong)),
                transitions(b=5, reward=np.ones(5, np.float32).view(np.recarray)),
                transitions(b=5, reward=[1.0] * 5), transitions(b=6), transitions(b=5, reward=np.ones(5, np.float64))]

    def encode_all():
        encode(base)
        return [_encoded(m) for m in variants]

    compiled, python = both(encode_all)
    assert compiled == python
    assert compiled[0] == compiled[1] and isinstance(compiled[0], bytes)
