"""learner.data_parallel: two replicas (gloo, 2 processes on 127.0.0.1), each updating on its half of a batch,
have the gradients one learner has on the concatenated batch, and the weights after the steps."""

from __future__ import annotations

import itertools
import multiprocessing as mp
import socket

import pytest
import torch
import torch.distributions.normal as normal_module

from crowd_env import EnvConfig
from learner import LearnerConfig, SacAgent, batch_from_message
from learner.data_parallel import init_replica_group, make_replica, shard
from networks.config import EncoderConfig, StarConfig
from tests.conftest import random_experience

ENV = EnvConfig(time_limit=5.0, history_length=1)
ENCODER = EncoderConfig(kind="star", star=StarConfig(d_model=16, num_heads=2, ff_dim=32))
# max_grad_norm 0.5: the clipping acts, on the averaged gradient
LEARNER = LearnerConfig(actor_hidden=(32,), critic_hidden=(32,), batch_size=32, max_grad_norm=0.5)
BATCH, UPDATES, WORLD = 32, 2, 2


class ShardedNoise:
    """Stands in for ``torch.distributions.normal._standard_normal`` (the only randomness of an update: SAC's
    sampled next actions and actions): its n-th call returns rows ``lo:hi`` of the n-th of some noise tensors
    drawn for the whole batch, so a replica samples, for each of its transitions, what the one learner does."""

    def __init__(self, noise: list[torch.Tensor], lo: int, hi: int) -> None:
        self.noise, self.lo, self.hi, self.calls = noise, lo, hi, 0

    def __call__(self, shape, dtype=None, device=None):
        out = self.noise[self.calls][self.lo:self.hi]
        self.calls += 1
        assert tuple(shape) == tuple(out.shape), (shape, out.shape)
        return out.to(dtype=dtype, device=device).clone()


def run_updates(agent: SacAgent, batches, rank: int, world: int) -> dict:
    """``UPDATES`` updates on this rank's shards; every gradient as the optimiser step saw it, and the weights."""
    grads = []
    reduce = agent.grad_reduce

    def record(params):
        if reduce is not None:
            reduce(params)
        grads.append([p.grad.detach().clone() for p in params if p.grad is not None])

    agent.grad_reduce = record
    for batch in batches:
        agent.update(shard(batch, rank, world))
    weights = [t.detach().clone() for t in itertools.chain(agent.encoder.parameters(), agent.loss.parameters(),
                                                           agent.target_encoder.parameters())]
    return {"grads": grads, "weights": weights}


def _replica(rank: int, port: int, batches, noise, queue) -> None:
    torch.set_num_threads(1)
    per = BATCH // WORLD
    normal_module._standard_normal = ShardedNoise(noise, rank * per, (rank + 1) * per)
    init_replica_group(rank, WORLD, "127.0.0.1", port, backend="gloo", timeout_s=60)
    try:
        torch.manual_seed(rank)  # rank 1 starts from other weights: make_replica hands it rank 0's
        agent = make_replica(SacAgent(ENV, ENCODER, LEARNER))
        out = run_updates(agent, batches, rank, WORLD)
        # as arrays: a tensor would travel as a shared-memory handle that dies with this process
        queue.put((rank, {"grads": [[g.numpy() for g in phase] for phase in out["grads"]],
                          "weights": [w.numpy() for w in out["weights"]]}))
    finally:
        torch.distributed.destroy_process_group()


def test_two_replicas_gradients_equal_one_learners_on_the_concatenated_batch(monkeypatch):
    hub = random_experience(ENV, 128, seed=1)
    batches = [batch_from_message(hub.sample(BATCH)) for _ in range(UPDATES)]
    gen = torch.Generator().manual_seed(7)
    noise = [torch.randn(BATCH, 2, generator=gen) for _ in range(2 * UPDATES)]  # 2 draws per update

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("fork")  # the children inherit torch, the batches and the noise (no re-import)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_replica, args=(r, port, batches, noise, queue), daemon=True) for r in range(WORLD)]
    for p in procs:
        p.start()
    try:
        received = dict(queue.get(timeout=90) for _ in range(WORLD))
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    replicas = {r: {"grads": [[torch.from_numpy(g) for g in phase] for phase in out["grads"]],
                    "weights": [torch.from_numpy(w) for w in out["weights"]]} for r, out in received.items()}

    monkeypatch.setattr(normal_module, "_standard_normal", ShardedNoise(noise, 0, BATCH))
    torch.manual_seed(0)
    one = run_updates(SacAgent(ENV, ENCODER, LEARNER), batches, 0, 1)

    assert len(one["grads"]) == 2 * UPDATES  # critic, then actor + temperature, per update
    for r in range(WORLD):
        assert len(replicas[r]["grads"]) == len(one["grads"])
        for phase, (mine, ref) in enumerate(zip(replicas[r]["grads"], one["grads"], strict=True)):
            assert len(mine) == len(ref)
            for g, h in zip(mine, ref, strict=True):
                torch.testing.assert_close(g, h, rtol=1e-4, atol=1e-6, msg=lambda m, r=r, p=phase: f"rank {r} "
                                           f"phase {p}: {m}")
        for w, v in zip(replicas[r]["weights"], one["weights"], strict=True):
            torch.testing.assert_close(w, v, rtol=1e-4, atol=1e-5)
    # the replicas are equal to each other, not just close to the one learner
    for w, v in zip(replicas[0]["weights"], replicas[1]["weights"], strict=True):
        assert torch.equal(w, v)


def test_shard_refuses_an_uneven_split():
    batch = batch_from_message(random_experience(ENV, 16, seed=2).sample(10))
    assert shard(batch, 1, 2).batch_size[0] == 5
    with pytest.raises(ValueError, match="does not split"):
        shard(batch, 0, 3)
