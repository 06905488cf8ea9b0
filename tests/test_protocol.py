"""Codec round trips, schema validation and fuzzing of the decoder."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from protocol import SCHEMA_VERSION, Keys, Message, ProtocolError, RejectionCounter, ZenohConfig, decode, encode
from protocol.codec import PREFIX


def transitions(b=4, t=3, a=6, seed=0) -> Message:
    rng = np.random.default_rng(seed)

    def f32(*shape):
        return rng.normal(size=shape).astype(np.float32)

    obs = {"agents": f32(b, t, a, 5), "visible": rng.integers(0, 2, (b, t, a)).astype(np.uint8), "robot": f32(b, 8)}
    arrays = {
        **obs, **{f"next_{k}": v.copy() for k, v in obs.items()},
        "action": f32(b, 2), "reward": f32(b), "reward_components": f32(b, 5),
        "terminated": rng.integers(0, 2, b).astype(np.uint8), "truncated": np.zeros(b, np.uint8),
        "episode_id": np.arange(b, dtype=np.int64), "step": np.arange(b, dtype=np.int32),
        "policy_version": np.full(b, 3, dtype=np.int64),
    }
    return Message("transitions", {"actor_id": "actor-0", "seq": 7, "sent_at": 1.5}, arrays)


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
    from navistar.config import ConfigError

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
    assert raw == bytes.fromhex("4e5653540100000038000000") + header + b"\0" * 4 and len(raw) == 72
    text = "encoder.w:3x4;head.b:2"
    assert fingerprint({"head.b": (2,), "encoder.w": (3, 4)}) == hashlib.sha256(text.encode()).hexdigest()[:32]
    assert fingerprint({"s": ()}) == hashlib.sha256(b"s:").hexdigest()[:32]
