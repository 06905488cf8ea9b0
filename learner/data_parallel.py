"""Data-parallel SAC: k replicas of one SAC learner, each updating on its B/k share of a batch of B, that average
their gradients (a ``torch.distributed`` all-reduce: gloo on a CPU, NCCL on GPUs) before every optimiser step.

Every replica starts from rank 0's weights and takes the same averaged step, so the replicas stay equal and each
takes the update one learner takes on the concatenated batch (SAC's losses are means over the batch; the
gradient clipping reads the averaged gradient): the same algorithm, its gradient work split k ways. An update
all-reduces twice, in the order SAC needs: the critic's gradients (Q heads + encoder) before the critic step,
then the actor's and the temperature's (the actor loss reads the Q heads that step changed) as one bucket.
What it buys was projected before it was built (bench/data_parallel_projection.py, docs/learner.md,
"Data-parallel SAC").

Use: every replica process calls :func:`init_replica_group`, builds its ``SacAgent`` as usual, calls
:func:`make_replica` on it, then ``agent.update(its_shard)`` per update (:func:`shard` cuts one from a batch of
B; a replica may as well sample B/k from the replay itself). The per-shard statistics ``update`` returns are the
replica's own (losses on its shard); weights and checkpoints are rank 0's to publish.
"""

from __future__ import annotations

import itertools
import os
from datetime import timedelta

import torch
import torch.distributed as dist
from tensordict import TensorDictBase

from learner.flat import gradients_as_vector, write_vector_into


def init_replica_group(rank: int, world: int, address: str, port: int, backend: str | None = None,
                       timeout_s: float = 60.0) -> None:
    """Join the replicas' process group: tcp:// rendezvous at ``address:port`` (rank 0 listens there).
    ``backend``: gloo (CPU) or nccl (CUDA); None picks nccl where torch sees a GPU, else gloo. On loopback
    (``127.0.0.1``) gloo's sockets stay on the loopback interface."""
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend == "gloo" and address in ("127.0.0.1", "localhost"):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")
    dist.init_process_group(backend, init_method=f"tcp://{address}:{port}", rank=rank, world_size=world,
                            timeout=timedelta(seconds=timeout_s))


class GradientAverager:
    """``agent.grad_reduce``: the mean over the replicas of the given parameters' gradients, in place, as one
    flat all-reduce (one message per phase instead of one per parameter tensor)."""

    def __init__(self, group: dist.ProcessGroup | None = None) -> None:
        self.group = group
        self.world = dist.get_world_size(group)

    def __call__(self, params: list[torch.Tensor]) -> None:
        # Every replica runs the same graph, so the same parameters have a gradient everywhere.
        grads, flat = gradients_as_vector(params)
        if not grads or self.world == 1:
            return
        dist.all_reduce(flat, op=dist.ReduceOp.SUM, group=self.group)
        flat.div_(self.world)
        write_vector_into(grads, flat)


@torch.no_grad()
def make_replica(agent, group: dist.ProcessGroup | None = None):
    """Make ``agent`` (a freshly built ``SacAgent``) one replica: rank 0's weights, target weights, temperature
    and buffers everywhere, and its updates' gradients averaged across the group. Returns the agent."""
    src = dist.get_global_rank(group, 0) if group is not None else 0
    modules = (agent.encoder, agent.target_encoder, agent.loss)
    for tensor in itertools.chain.from_iterable(itertools.chain(m.parameters(), m.buffers()) for m in modules):
        dist.broadcast(tensor.data, src=src, group=group)
    agent.grad_reduce = GradientAverager(group)
    return agent


def shard(batch: TensorDictBase, rank: int, world: int) -> TensorDictBase:
    """Replica ``rank``'s contiguous share of ``batch`` (its size must divide by ``world``)."""
    size = batch.batch_size[0]
    if size % world:
        raise ValueError(f"a batch of {size} does not split into {world} equal shares")
    per = size // world
    return batch[rank * per:(rank + 1) * per]
