"""Codec round trips, schema validation and fuzzing of the decoder."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from protocol import SCHEMA_VERSION, Keys, Message, ProtocolError, RejectionCounter, decode, encode
from protocol.codec import PREFIX
from runtime.session import ZenohConfig
from tests.conftest import transitions


@pytest.fixture(autouse=True, params=["compiled", "python"])
def codec_path(request):
    """Every test here runs on the codec's compiled fast path and on its pure-Python path."""
    from protocol import codec

    if request.param == "compiled" and codec._fastcodec is None:
        pytest.skip("protocol._fastcodec is not built (tests/test_fastcodec.py says why)")
    before = codec.compiled_path()
    codec.use_compiled_path(request.param == "compiled")
    yield request.param
    codec.use_compiled_path(before)





def weights() -> Message:
    return Message("weights", {"version": 2, "model": "policy", "fingerprint": "abc"},
                   {"encoder.w": np.ones((3, 4), np.float32), "head.b": np.zeros(2, np.float32)})


def test_round_trip_preserves_everything():
    for message in (transitions(), weights(),
                    Message("status", {"role": "actor", "id": "a1", "state": "running", "stats": {"steps": 5.0}}),
                    Message("sample_request", {"learner_id": "l0", "batch_size": 256})):
        back = decode(encode(message))
        assert back.type == message.type and back.meta == message.meta
        assert set(back.arrays) == set(message.arrays)
        for name, arr in message.arrays.items():
            assert back.arrays[name].dtype == arr.dtype and np.array_equal(back.arrays[name], arr)


def test_frame_starts_with_magic_and_version():
    raw = encode(weights())
    magic, version, reserved, header_len = PREFIX.unpack_from(raw)
    assert (magic, version, reserved) == (b"NVST", SCHEMA_VERSION, 0)
    header = json.loads(raw[PREFIX.size:PREFIX.size + header_len])
    assert header["type"] == "weights" and all(e["offset"] % 8 == 0 for e in header["arrays"])


def _with(message: Message, **arrays) -> Message:
    return Message(message.type, dict(message.meta), {**message.arrays, **arrays})


def _reencode_header(raw: bytes, mutate) -> bytes:
    _, version, reserved, header_len = PREFIX.unpack_from(raw)
    header = json.loads(raw[PREFIX.size:PREFIX.size + header_len])
    mutate(header)
    new_header = json.dumps(header).encode()
    pad = (-(PREFIX.size + len(new_header))) % 8
    data_start = PREFIX.size + header_len + (-(PREFIX.size + header_len)) % 8
    return PREFIX.pack(b"NVST", version, reserved, len(new_header)) + new_header + b"\0" * pad + raw[data_start:]


@pytest.mark.parametrize(
    ("build", "reason"),
    [
        (lambda: b"NV", "truncated"),
        (lambda: b"XXXX" + encode(weights())[4:], "bad_magic"),
        (lambda: struct.pack("<4sHHI", b"NVST", SCHEMA_VERSION + 1, 0, 0), "version"),
        (lambda: struct.pack("<4sHHI", b"NVST", SCHEMA_VERSION, 0, 5) + b"{nope", "header"),
        (lambda: _reencode_header(encode(weights()), lambda h: h.update(type="gossip")), "unknown_type"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["arrays"].pop()), "schema"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["arrays"][0].update(dtype="float16")), "dtype"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["arrays"][0].update(shape=[4, 3, 6, 50])),
         "size"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["meta"].update(seq="7")), "schema"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["meta"].update(actor_id="../../etc")), "schema"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["meta"].update(extra=1)), "schema"),
        (lambda: _reencode_header(encode(transitions()), lambda h: h["arrays"][0].update(offset=3)), "header"),
        # A shape whose element count overflows int64 (was a ValueError traceback in every role).
        (lambda: _reencode_header(encode(transitions()), lambda h: h["arrays"][0].update(shape=[2**31 - 1] * 8)),
         "shape"),
    ],
)
def test_bad_frames_rejected_with_reason(build, reason):
    with pytest.raises(ProtocolError) as info:
        decode(build())
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("mutation", "reason"),
    [
        ({"reward": np.array([0, np.nan, 0, 0], np.float32)}, "non_finite"),
        ({"action": np.full((4, 2), np.inf, np.float32)}, "non_finite"),
        ({"terminated": np.array([0, 2, 0, 0], np.uint8)}, "range"),
        ({"action": np.zeros((4, 2), np.float64)}, "dtype"),
        ({"action": np.zeros((5, 2), np.float32)}, "shape"),
        ({"robot": np.zeros((4, 9), np.float32)}, "shape"),
    ],
)
def test_invalid_content_rejected_on_encode_and_decode(mutation, reason):
    decode(encode(transitions()))  # both directions know this layout: the checks of a known one run below
    bad = _with(transitions(), **mutation)
    with pytest.raises(ProtocolError) as info:
        encode(bad)
    assert info.value.reason == reason
    # A foreign client could still send it: build the frame without our encoder's checks.
    import protocol.schemas as schemas

    real = schemas.validate
    try:
        schemas.validate = lambda m: None
        raw = encode(bad)
    finally:
        schemas.validate = real
    with pytest.raises(ProtocolError) as info:
        decode(raw)
    assert info.value.reason == reason


def test_weights_reject_bad_names_and_nan():
    with pytest.raises(ProtocolError, match="parameter name"):
        encode(Message("weights", {"version": 1, "model": "policy", "fingerprint": ""},
                       {"a b": np.ones(1, np.float32)}))
    with pytest.raises(ProtocolError) as info:
        encode(Message("weights", {"version": 1, "model": "policy", "fingerprint": ""},
                       {"w": np.array([np.nan], np.float32)}))
    assert info.value.reason == "non_finite"


def test_expected_type_enforced():
    with pytest.raises(ProtocolError) as info:
        decode(encode(weights()), expected_type="transitions")
    assert info.value.reason == "unexpected_type"


def test_fuzz_random_and_mutated_payloads_never_crash():
    rng = np.random.default_rng(1234)
    valid = [encode(transitions(b=2, t=2, a=3)), encode(weights()),
             encode(Message("status", {"role": "r", "id": "i", "state": "ok"}))]
    counter = RejectionCounter("fuzz")
    for i in range(3000):
        if i % 3 == 0:
            payload = rng.bytes(int(rng.integers(0, 400)))
        else:
            raw = bytearray(valid[i % len(valid)])
            for _ in range(int(rng.integers(1, 8))):
                pos = int(rng.integers(0, len(raw)))
                raw[pos] = int(rng.integers(0, 256))
            if i % 7 == 0:
                raw = raw[: int(rng.integers(0, len(raw)))]
            payload = bytes(raw)
        counter.decode(payload)  # must never raise
    assert counter.rejected > 0 and counter.rejected + counter.accepted == 3000
    assert set(counter.counts) <= {"truncated", "bad_magic", "version", "header", "unknown_type", "unexpected_type",
                                   "schema", "dtype", "shape", "size", "non_finite", "range"}


def test_keys_and_ids():
    keys = Keys("run-1")
    assert keys.transitions("a0") == "navistar/run-1/transitions/a0"
    assert keys.transitions() == "navistar/run-1/transitions/*"
    with pytest.raises(ValueError, match="run"):
        Keys("bad/run")
    with pytest.raises(ValueError, match="actor_id"):
        keys.transitions("a/b")


def test_zenoh_config_validation():
    from runtime.config import ConfigError

    with pytest.raises(ConfigError, match="connect"):
        ZenohConfig(connect=("127.0.0.1:7447",))
    with pytest.raises(ConfigError, match="connect"):
        ZenohConfig(mode="client")
    assert ZenohConfig(connect=("tcp/127.0.0.1:7447",)).to_zenoh() is not None


def _frame(header: dict, data: bytes = b"", pad: bool = True, reserved: int = 0,
           header_len: int | None = None) -> bytes:
    """A frame built by hand, as a client in another language would write it."""
    raw = json.dumps(header).encode()
    prefix = struct.pack("<4sHHI", b"NVST", SCHEMA_VERSION, reserved, len(raw) if header_len is None else header_len)
    return prefix + raw + (b"\0" * ((-(PREFIX.size + len(raw))) % 8) if pad else b"") + data


STOP = {"type": "control", "meta": {"command": "stop"}, "arrays": []}


def test_padding_is_required_even_without_arrays():
    assert (PREFIX.size + len(json.dumps(STOP))) % 8  # this header needs padding
    assert decode(_frame(STOP)).meta == {"command": "stop"}
    with pytest.raises(ProtocolError) as info:
        decode(_frame(STOP, pad=False))
    # Was reason "size" with "... exceeds the 4096-byte limit", for a frame far below it.
    assert info.value.reason == "truncated"
    assert "padding" in info.value.detail and "limit" not in info.value.detail


def test_trailing_bytes_after_the_data_section_are_ignored_within_the_size_limit():
    assert decode(_frame(STOP, b"\0" * 64)).meta == {"command": "stop"}
    w = weights()
    assert np.array_equal(decode(encode(w) + b"tail").arrays["encoder.w"], w.arrays["encoder.w"])
    with pytest.raises(ProtocolError) as info:
        decode(_frame(STOP, b"\0" * 4096))  # control frames are limited to 4 KiB, tail included
    assert info.value.reason == "size"


@pytest.mark.parametrize(
    ("frame", "reason", "detail"),
    [
        (lambda: _frame(STOP, reserved=1), "header", "reserved"),
        # A header length pointing past the end of the frame is a bad header, not a truncated frame.
        (lambda: _frame(STOP, header_len=len(json.dumps(STOP)) + 100), "header", "past the end"),
        (lambda: _frame(STOP, header_len=(1 << 20) + 1), "header", "limit"),
        (lambda: _frame(STOP)[:PREFIX.size - 1], "truncated", "prefix"),
    ],
)
def test_prefix_checks_reason_codes(frame, reason, detail):
    with pytest.raises(ProtocolError) as info:
        decode(frame())
    assert info.value.reason == reason and detail in info.value.detail
    assert str(info.value) == f"{reason}: {info.value.detail}"


def test_documented_example_frame_and_fingerprint():
    """protocol/README.md spells out a control frame byte by byte and the fingerprint recipe."""
    import hashlib

    from protocol.messages import fingerprint

    raw = encode(Message("control", {"command": "stop"}))
    header = b'{"type":"control","meta":{"command":"stop"},"arrays":[]}'
    assert raw == bytes.fromhex("4e5653540200000038000000") + header + b"\0" * 4 and len(raw) == 72
    text = "encoder.w:3x4;head.b:2"
    assert fingerprint({"head.b": (2,), "encoder.w": (3, 4)}) == hashlib.sha256(text.encode()).hexdigest()[:32]
    assert fingerprint({"s": ()}) == hashlib.sha256(b"s:").hexdigest()[:32]


# ------------------------------------------------------------------ the decoder's remembered layouts
# decode() checks the array table of a frame once and remembers it (protocol.codec._DECODING); later frames with
# the same table get only the meta and value checks. These tests compare that path with the full one.
from protocol import codec  # noqa: E402


def _full_decode(payload):
    """decode() with nothing remembered: every check from the start."""
    codec._DECODING.clear()
    return _outcome(payload)


def _outcome(payload):
    try:
        message = decode(payload)
    except ProtocolError as err:
        return err.reason
    return message.type, message.meta, {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in message.arrays.items()}


def _placed(raw: bytes) -> tuple[int, dict[str, dict]]:
    """Where the data section starts and each array entry of the header, by name."""
    header_len = PREFIX.unpack_from(raw)[3]
    header = json.loads(raw[PREFIX.size:PREFIX.size + header_len])
    return PREFIX.size + header_len + (-(PREFIX.size + header_len)) % 8, {e["name"]: e for e in header["arrays"]}


def _warm(raw: bytes) -> None:
    decode(raw)
    decode(raw)
    assert codec._decode_known_layout(raw, PREFIX.size + PREFIX.unpack_from(raw)[3], None) is not None


def _bad_values(entry: dict) -> list[tuple[bytes, str]]:
    dtype = entry["dtype"]
    if dtype.startswith("float"):
        return [(np.array([v], dtype).tobytes(), "non_finite") for v in (np.nan, np.inf, -np.inf)]
    if dtype in ("uint8", "int8"):  # flags: 0 or 1
        return [(np.array([v], dtype).tobytes(), "range") for v in ((2, 255) if dtype == "uint8" else (2, -1))]
    return [(np.array([-1], dtype).tobytes(), "range")]  # episode_id, step, policy_version >= 0


@pytest.mark.parametrize("visible", [np.uint8, np.int8])
@pytest.mark.parametrize("b", [1, 5, 8])
def test_a_bad_value_anywhere_is_caught_with_a_known_layout(visible, b):
    base = transitions(b=b, t=3, a=6)
    base = _with(base, visible=base.arrays["visible"].astype(visible))
    raw = encode(base)
    data_start, entries = _placed(raw)
    for name, entry in entries.items():
        itemsize = np.dtype(entry["dtype"]).itemsize
        count = int(np.prod(entry["shape"]))
        for index in sorted({0, count // 2, count - 1}):
            at = data_start + entry["offset"] + index * itemsize
            for value, reason in _bad_values(entry):
                bad = raw[:at] + value + raw[at + itemsize:]
                _warm(raw)
                with pytest.raises(ProtocolError) as info:
                    decode(bad)
                assert info.value.reason == reason, (name, index, value)
                assert _full_decode(bad) == reason


def test_arrays_overrunning_the_frame_are_caught_with_a_known_layout():
    raw = encode(transitions(b=5))
    _warm(raw)
    data_start, entries = _placed(raw)
    end = data_start + max(e["offset"] + int(np.prod(e["shape"])) * np.dtype(e["dtype"]).itemsize
                           for e in entries.values())
    assert decode(raw[:end]).meta  # the padding after the last array may go
    for length in (end - 1, end - 8, data_start + 1, data_start):
        with pytest.raises(ProtocolError) as info:
            decode(raw[:length])
        assert info.value.reason == "size"
    with pytest.raises(ProtocolError) as info:  # frame ends inside the padding after the header
        decode(raw[:data_start - 1])
    assert info.value.reason == "truncated"


def test_padding_and_gaps_between_arrays_are_not_checked():
    """B = 5: 20-byte float arrays, 5-byte flags: the encoder pads them to 8 with zeros; other senders may not."""
    message = transitions(b=5)
    raw = bytearray(encode(message))
    data_start, entries = _placed(bytes(raw))
    nan = np.array([np.nan], np.float32).tobytes()
    for entry in entries.values():
        nbytes = int(np.prod(entry["shape"])) * np.dtype(entry["dtype"]).itemsize
        end = data_start + entry["offset"] + nbytes
        gap = (-nbytes) % 8
        if gap >= 4:
            raw[end:end + 4] = nan
        elif gap:
            raw[end:end + gap] = b"\xff" * gap
    raw = bytes(raw)
    assert raw != encode(message)
    _warm(encode(message))
    for _ in range(2):
        back = decode(raw)
        for name, arr in message.arrays.items():
            assert np.array_equal(back.arrays[name], arr)
    assert _full_decode(raw) == _outcome(raw)


def test_known_layout_and_full_decoder_agree_on_mutated_frames():
    rng = np.random.default_rng(7)
    valid = [encode(transitions(b=3, t=2, a=3)), encode(transitions(b=8, t=2, a=3)), encode(weights()),
             encode(Message("status", {"role": "r", "id": "i", "state": "ok", "stats": {"x": 1.0}})),
             encode(Message("episodes", {"actor_id": "a"}, {
                 "episode_id": np.arange(3, dtype=np.int64), "outcome": np.array([1, 2, 3], np.uint8),
                 "length": np.array([1, 5, 9], np.int32), "nav_time": np.ones(3, np.float32),
                 "episode_return": np.zeros(3, np.float32), "path_length": np.ones(3, np.float32),
                 "min_separation": np.ones(3, np.float32), "discomfort_steps": np.zeros(3, np.int32),
                 "discomfort_separation_sum": np.zeros(3, np.float32),
                 "policy_version": np.zeros(3, np.int64)}))]
    seen = set()
    for i in range(1500):
        raw = bytearray(valid[i % len(valid)])
        data_start = _placed(bytes(raw))[0]
        for _ in range(int(rng.integers(1, 4))):  # mostly the data section, sometimes the header
            lo = PREFIX.size if rng.random() < 0.2 or data_start >= len(raw) else data_start
            raw[int(rng.integers(lo, len(raw)))] = int(rng.integers(0, 256))
        if i % 11 == 0 and data_start < len(raw):
            raw = raw[:int(rng.integers(data_start, len(raw)))]
        payload = bytes(raw)
        _warm(valid[i % len(valid)])
        warm = _outcome(payload)
        assert _full_decode(payload) == warm, i
        seen.add(warm if isinstance(warm, str) else "ok")
    assert {"ok", "non_finite", "range"} <= seen


def test_split_of_the_header_is_not_fooled_by_arrays_keys_elsewhere():
    tricky = ',"arrays":[]}'
    for message in (Message("sample_refused", {"reason": tricky, "retry_after": 1.0}),
                    Message("status", {"role": "r", "id": "i", "state": "ok", "stats": {"a": 1.0, "arrays": 2.0}})):
        raw = encode(message)
        for _ in range(3):
            assert decode(raw).meta == message.meta
    # A foreign header: "arrays" before "meta", whose stats hold an "arrays" key last.
    header = {"type": "status", "arrays": [], "meta": {"role": "r", "id": "i", "state": "s",
                                                       "stats": {"a": 1, "arrays": 2}}}
    for _ in range(3):
        assert decode(_frame(header)).meta == header["meta"]
    # The same array table as a checked frame, but one that is not the outer object's: still the full checks.
    raw = encode(transitions())
    _warm(raw)
    header_len = PREFIX.unpack_from(raw)[3]
    text = raw[PREFIX.size:PREFIX.size + header_len].decode()
    at = text.rindex(',"arrays":')
    nested = (text[:at - 1] + ',"x":{"y":0' + text[at:]).encode()  # as if meta held the table: not JSON
    frame = PREFIX.pack(b"NVST", SCHEMA_VERSION, 0, len(nested)) + nested
    frame += b"\0" * ((-len(frame)) % 8) + raw[_placed(raw)[0]:]
    with pytest.raises(ProtocolError) as info:
        decode(frame)
    assert info.value.reason == "header"


def test_foreign_array_order_and_overlaps_decode_alike():
    message = transitions(b=4)
    arrays = {k: np.ascontiguousarray(v) for k, v in message.arrays.items()}
    entries, data, offset = [], b"", 0
    arrays["truncated"] = arrays["terminated"]  # valid flags too: let it share terminated's bytes
    for name in reversed(list(arrays)):  # the reverse of our encoder's order
        if name == "truncated":
            continue
        raw = arrays[name].tobytes()
        entries.append({"name": name, "dtype": arrays[name].dtype.name, "shape": list(arrays[name].shape),
                        "offset": offset})
        if name == "terminated":
            entries.append({"name": "truncated", "dtype": "uint8", "shape": [4], "offset": offset})
        data += raw + b"\0" * ((-len(raw)) % 8)
        offset += len(raw) + (-len(raw)) % 8
    frame = _frame({"type": "transitions", "meta": message.meta, "arrays": entries}, data)
    first = decode(frame)
    for _ in range(2):
        again = decode(frame)
        for name, arr in arrays.items():
            assert np.array_equal(again.arrays[name], arr) and np.array_equal(first.arrays[name], arr)
    assert _full_decode(frame) == _outcome(frame)


def test_decoded_arrays_are_read_only_and_never_alias_a_mutable_buffer():
    raw = encode(transitions())
    for _ in range(2):  # the full decoder, then the known layout
        buf = bytearray(raw)
        back = decode(buf)
        before = {k: v.copy() for k, v in back.arrays.items()}
        buf[:] = b"\xff" * len(buf)
        for name, arr in back.arrays.items():
            assert not arr.flags.writeable and np.array_equal(arr, before[name])


def test_layouts_are_not_learnt_from_unchecked_frames():
    bad = _with(transitions(), action=np.zeros((4, 2), np.float64))
    import protocol.schemas as schemas

    real = schemas.validate
    try:
        schemas.validate = lambda m: None
        raw = encode(bad)
        encode(bad)
        decode(raw)
    finally:
        schemas.validate = real
    for attempt in (lambda: encode(bad), lambda: decode(raw)):
        with pytest.raises(ProtocolError) as info:
            attempt()
        assert info.value.reason == "dtype"


def test_non_contiguous_arrays_encode_like_contiguous_ones():
    message = transitions(b=4)
    encode(message)
    strided = dict(message.arrays)
    strided["agents"] = np.asfortranarray(message.arrays["agents"])
    strided["robot"] = np.concatenate([message.arrays["robot"]] * 2, axis=1)[:, :8]
    assert not strided["agents"].flags.c_contiguous and not strided["robot"].flags.c_contiguous
    assert encode(Message(message.type, message.meta, strided)) == encode(message)


def test_encoder_writes_arrays_of_one_check_together():
    raw = encode(transitions(b=32))
    _, entries = _placed(raw)
    order = [e["dtype"] for e in sorted(entries.values(), key=lambda e: e["offset"])]
    assert order == ["float32"] * 7 + ["uint8"] * 4 + ["int64"] * 2 + ["int32"]
    _warm(raw)
    (layout,) = codec._DECODING[raw[raw.rindex(b',"arrays":'):PREFIX.size + PREFIX.unpack_from(raw)[3]]]
    assert len(layout.checks) == 2  # one finiteness check of all floats, one per-byte bound for flags and ints


@pytest.mark.parametrize(
    ("header", "reason"),
    [
        # An integer beyond what a float holds: was an OverflowError traceback (math.isfinite), not a rejection.
        ('{"type":"sample_request","meta":{"learner_id":"l","batch_size":1' + "0" * 400 + '},"arrays":[]}', "range"),
        ('{"type":"transitions","meta":{"actor_id":"a","seq":0,"sent_at":1' + "0" * 400 + '},"arrays":[]}',
         "non_finite"),
        ('{"type":"status","meta":{"role":"r","id":"i","state":"s","stats":{"x":1' + "0" * 400 + '}},"arrays":[]}',
         "schema"),
        # More digits than Python converts (4300): was a ValueError traceback from json.loads.
        ('{"type":"sample_request","meta":{"learner_id":"l","batch_size":1' + "0" * 5000 + '},"arrays":[]}',
         "header"),
    ],
)
def test_huge_numbers_in_meta_are_rejected(header, reason):
    raw = header.encode()
    frame = struct.pack("<4sHHI", b"NVST", SCHEMA_VERSION, 0, len(raw)) + raw
    frame += b"\0" * ((-len(frame)) % 8)
    for _ in range(2):
        with pytest.raises(ProtocolError) as info:
            decode(frame)
        assert info.value.reason == reason
