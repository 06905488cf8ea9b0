"""bench/data_parallel_projection.py: the ring all-reduce model, its fit and the projection on constructed inputs
with known answers, and one real gloo all-reduce between 2 processes on 127.0.0.1."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import data_parallel_projection as dpp


def test_ring_model_known_answers():
    assert dpp.ring_allreduce_s(1, 1e9, 1.0, 1.0) == 0.0  # one replica: nothing to reduce
    # k = 2: the whole buffer once each way's half, 2 messages: 4 MB at 1 GB/s + 2 x 10 us
    assert dpp.ring_allreduce_s(2, 4e6, 1e9, 1e-5) == pytest.approx(4e-3 + 2e-5)
    # k = 4: 2 * 3/4 of the bytes, 6 messages
    assert dpp.ring_allreduce_s(4, 4e6, 1e9, 1e-5) == pytest.approx(6e-3 + 6e-5)
    # k = 8: 2 * 7/8 of the bytes, 14 messages
    assert dpp.ring_allreduce_s(8, 4e6, 1e9, 1e-5) == pytest.approx(7e-3 + 14e-5)
    with pytest.raises(ValueError):
        dpp.ring_allreduce_s(0, 1.0, 1.0, 1.0)


def test_fit_recovers_the_link_that_made_the_measurements():
    bandwidth, latency = 2e9, 50e-6
    sizes = [(b, b / bandwidth + 2 * latency) for b in (1e3, 1e5, 1e6, 4e6)]
    bw, lat = dpp.fit_ring(2 * latency, sizes)
    assert lat == pytest.approx(latency)
    assert bw == pytest.approx(bandwidth)
    with pytest.raises(ValueError):  # every big message faster than two latencies: no bandwidth to fit
        dpp.fit_ring(1.0, sizes)


def test_projection_known_answers_and_verdict():
    grad = {128: 0.080, 64: 0.050, 32: 0.036, 16: 0.035}
    step = 0.006
    buckets = [8e5, 3e5]  # bytes of the critic's and the actor's all-reduce
    rows = dpp.project(grad, step, buckets, 128, bandwidth=1e9, latency=1e-4)
    by = {(r["scheme"], r["k"]): r for r in rows}
    assert by["same", 1]["update_s"] == pytest.approx(0.086) and by["same", 1]["comm_s"] == 0.0
    # k = 4, the same algorithm: B/4 = 32 each, two ring all-reduces of 6 messages each
    comm4 = 1.5 * 1.1e6 / 1e9 + 2 * 6 * 1e-4
    assert by["same", 4]["replica_batch"] == 32
    assert by["same", 4]["update_s"] == pytest.approx(0.036 + comm4 + 0.006)
    assert by["same", 4]["speedup_vs_1"] == pytest.approx(0.086 / (0.042 + comm4))
    assert by["same", 4]["samples_per_s"] == pytest.approx(128 / (0.042 + comm4))
    # the other algorithm keeps B per replica: never more updates/s, k times the samples per update
    assert by["larger", 4]["replica_batch"] == 128
    assert by["larger", 4]["update_s"] == pytest.approx(0.086 + comm4)
    assert by["larger", 4]["samples_per_s"] == pytest.approx(4 * 128 / (0.086 + comm4))
    assert all(by["larger", k]["speedup_vs_1"] <= 1.0 for k in dpp.REPLICAS)
    assert dpp.verdict(rows, threshold=1.5)  # 0.086 / 0.0438 = 1.96x at k = 4
    assert not dpp.verdict(rows, threshold=2.2)  # k = 8 gives 0.086 / 0.0459 = 1.87x
    # an update that costs the same at any batch gains nothing from splitting it
    flat = dpp.project(dict.fromkeys(grad, 0.08), step, buckets, 128, bandwidth=1e9, latency=1e-4)
    assert not dpp.verdict(flat, threshold=1.01)


def test_a_real_gloo_allreduce_between_two_processes_on_loopback():
    medians = dpp.measure_allreduce({"one float": [(1,)], "two tensors": [(1000,), (10,)]}, repeats=3,
                                    timeout=60)
    assert set(medians) == {"one float", "two tensors"}
    assert all(0 < s < 5 for s in medians.values())
