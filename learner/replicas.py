"""Data-parallel SAC over the run's Zenoh network: the learner splits each update's batch with replica processes
and steps with the average of their gradients, so k processes take the update one learner takes on the batch.

Why over Zenoh and not gloo (learner/data_parallel.py): gloo's rendezvous and sockets authenticate nobody, so any
host that reaches them could add its own "gradient" to every update; on the run's network every message comes
from a member the router authenticated, on a key its role may write (protocol/access.py), and is validated.

One update u, with members r1..rm (replicas that hold the learner's state of this learner process, its epoch):

1. the learner samples and relabels the batch of B as one learner does (the replay, its rate limit, the learned or
   exploration reward: all unchanged), keeps the first share and puts each member its share
   (``replica_batch`` on ``replicas/batch/<id>``, the relabelled reward in it);
2. each phase (critic; then actor + temperature) every member puts its flat gradient (``gradient`` on
   ``replicas/gradient/<id>``); the learner waits for them (``replica_timeout_s`` at most), averages its own and
   theirs weighted by share size, summed in the members' order, and puts the average on ``replicas/average``;
   the learner and every member step with that one vector, so they stay bit-equal;
3. a member that joins, falls behind or misses an average gets the learner's whole state (``learner_state`` on
   ``replicas/state``: weights, targets, temperature, Adam moments) before an update, at most every
   ``STATE_EVERY_S``; so do all members after PEBBLE's critic reset. A member that misses a deadline is left out
   for a while (doubling up to a minute) and its share of that update is not counted.

With no member the learner updates alone on the whole batch (the same code path as a run without replicas).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import secrets
import threading
import time
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from learner.batches import observation_tensors
from learner.flat import gradients_as_vector, write_vector_into
from protocol import Keys, Message, encode
from runtime.session import ZenohConfig

log = logging.getLogger("navistar.replicas")

STATE_EVERY_S = 1.0  # the most often a learner sends its state (joins, resyncs); a critic reset sends at once
DIGEST_EVERY = 100  # updates between the learner's state digests in a share (a member that drifted resyncs)
MAX_BACKOFF_S = 60.0  # the longest a replica that missed a deadline is left out
OPTIMISERS = ("actor_optim", "critic_optim", "alpha_optim")


class ReplicaOutOfStepError(RuntimeError):
    """A replica did not get an average in time: its state is no longer the learner's."""


# ------------------------------------------------------------------------------------------- the data
def share_sizes(batch_size: int, members: int) -> list[int]:
    """Shares of a batch of ``batch_size`` over the learner and ``members`` replicas (first shares the larger)."""
    parts = members + 1
    return [batch_size // parts + (1 if i < batch_size % parts else 0) for i in range(parts)]


def share_arrays(batch: TensorDictBase, reward: torch.Tensor, lo: int, hi: int) -> dict[str, np.ndarray]:
    """Rows ``lo:hi`` of a learner batch (learner.batches) and its relabelled reward, as ``replica_batch`` arrays."""
    nxt = batch.get("next")
    out: dict[str, np.ndarray] = {}
    for prefix, source in (("", batch), ("next_", nxt)):
        out[f"{prefix}agents"] = source.get("agents")[lo:hi].float().cpu().numpy()
        out[f"{prefix}visible"] = source.get("visible")[lo:hi].cpu().numpy().astype(np.uint8)
        out[f"{prefix}robot"] = source.get("robot")[lo:hi].float().cpu().numpy()
    terminated = nxt.get("terminated")[lo:hi].reshape(-1)
    out["action"] = batch.get("action")[lo:hi].float().cpu().numpy()
    out["reward"] = reward[lo:hi].reshape(-1).float().cpu().numpy()
    out["terminated"] = terminated.cpu().numpy().astype(np.uint8)
    out["truncated"] = (nxt.get("done")[lo:hi].reshape(-1) & ~terminated).cpu().numpy().astype(np.uint8)
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def share_from_message(message: Message) -> tuple[TensorDict, torch.Tensor]:
    """A ``replica_batch`` -> (the learner's transition TensorDict, the relabelled reward (B, 1))."""
    a = message.arrays
    size = len(a["reward"])
    reward = torch.from_numpy(np.array(a["reward"], dtype=np.float32)).reshape(size, 1)
    terminated = torch.from_numpy(np.asarray(a["terminated"]) != 0).reshape(size, 1)
    truncated = torch.from_numpy(np.asarray(a["truncated"]) != 0).reshape(size, 1)
    batch = TensorDict({**observation_tensors(a), "action": torch.from_numpy(np.array(a["action"], dtype=np.float32)),
                        "next": {**observation_tensors(a, "next_"), "reward": reward, "done": terminated | truncated,
                                 "terminated": terminated}}, batch_size=[size])
    return batch, reward


def _tensors(prefix: str, node: Any, out: dict[str, torch.Tensor]) -> None:
    if torch.is_tensor(node):
        out[prefix] = node
    elif isinstance(node, dict):
        for key, value in node.items():
            if key != "param_groups":  # the optimisers' settings: the run config's, the same everywhere
                _tensors(f"{prefix}.{key}", value, out)


def state_arrays(agent) -> dict[str, np.ndarray]:
    """Every tensor of ``agent.state_dict()`` (weights, targets, temperature, Adam moments and steps) by a dotted
    name, as float32 arrays (a ``learner_state``'s arrays)."""
    found: dict[str, torch.Tensor] = {}
    for top, value in agent.state_dict().items():
        _tensors(top, value, found)
    return {name: np.ascontiguousarray(t.detach().cpu().to(torch.float32).numpy()) for name, t in found.items()}


def load_state_arrays(agent, arrays: dict[str, np.ndarray], updates: int) -> None:
    """Make ``agent`` the learner whose :func:`state_arrays` these are, after ``updates`` updates. Raises
    ValueError (nothing loaded) if a tensor of this agent is missing, shaped otherwise, or one is unknown."""
    state = agent.state_dict()
    mine: dict[str, torch.Tensor] = {}
    for top in state:
        if top not in OPTIMISERS:
            _tensors(top, state[top], mine)
    unknown = [n for n in arrays if n not in mine and not n.startswith(tuple(f"{o}.state." for o in OPTIMISERS))]
    missing = [n for n in mine if n not in arrays]
    if unknown or missing:
        raise ValueError(f"learner_state: {len(missing)} tensors missing (e.g. {missing[:2]}), {len(unknown)} "
                         f"unknown (e.g. {unknown[:2]}): another architecture")
    for name, tensor in mine.items():  # sizes, not shapes: a 0-d tensor travels as (1,) (protocol.codec)
        if arrays[name].size != tensor.numel() or arrays[name].ndim > max(tensor.dim(), 1):
            raise ValueError(f"learner_state: {name} is {arrays[name].shape}, this agent's {tuple(tensor.shape)}")
    loaded: dict[str, Any] = {}
    for top, value in state.items():
        if top in OPTIMISERS:
            entries: dict[int, dict[str, torch.Tensor]] = {}
            for name, array in arrays.items():
                head, _, rest = name.partition(f"{top}.state.")
                if head or not rest:
                    continue
                index, _, key = rest.partition(".")
                if not index.isdigit() or key not in ("step", "exp_avg", "exp_avg_sq"):
                    raise ValueError(f"learner_state: unknown optimiser entry {name}")
                entries.setdefault(int(index), {})[key] = torch.from_numpy(np.array(array, dtype=np.float32))
            loaded[top] = {"state": entries, "param_groups": value["param_groups"]}
        elif top == "num_updates":
            loaded[top] = updates
        else:
            loaded[top] = _replace(top, value, arrays)
    agent.load_state_dict(loaded)


def _replace(prefix: str, node: Any, arrays: dict[str, np.ndarray]) -> Any:
    if torch.is_tensor(node):
        return torch.from_numpy(np.array(arrays[prefix])).to(node.dtype).reshape(node.shape)
    if not isinstance(node, dict):
        return node
    out = type(node)((k, _replace(f"{prefix}.{k}", v, arrays)) for k, v in node.items())
    if hasattr(node, "_metadata"):
        out._metadata = node._metadata  # a module state dict's version info (load_state_dict reads it)
    return out


def state_digest(agent) -> str:
    """A short hash of every tensor :func:`state_arrays` sends: equal on replicas that stayed in step."""
    digest = hashlib.sha256()
    for name, array in sorted(state_arrays(agent).items()):
        digest.update(name.encode())
        digest.update(array.tobytes())
    return digest.hexdigest()[:16]


def weighted_average(parts: list[tuple[int, torch.Tensor]]) -> torch.Tensor:
    """Σ countᵢ·gᵢ / Σ countᵢ, summed in the given order (every process gets this one vector, not its own sum)."""
    total = sum(count for count, _ in parts)
    out = torch.zeros_like(parts[0][1])
    for count, flat in parts:
        out.add_(flat, alpha=count / total)
    return out


# ------------------------------------------------------------------------------------------ the learner
class ReplicaLeader:
    """The learner's side: ``agent.share_batch`` and ``agent.grad_reduce`` of a SAC agent whose replicas join
    over ``node``'s Zenoh session (any number, any time; none: the learner alone)."""

    def __init__(self, node, agent, timeout_s: float = 10.0, state_every_s: float = STATE_EVERY_S) -> None:
        self.node, self.agent, self.keys = node, agent, node.keys
        self.timeout_s, self.state_every_s = timeout_s, state_every_s
        # This learner process: a replica holding another epoch's state (a restarted learner) must be sent ours.
        self.epoch = f"{node.id}.{secrets.token_hex(4)}"
        self.live: set[str] = set()
        self.synced: set[str] = set()  # live replicas holding this epoch's state as of the last update
        self.asking: set[str] = set()  # replicas whose status asks for the state (listening, not in step)
        self.left_out: dict[str, tuple[float, float]] = {}  # replica -> (until, backoff) after a missed deadline
        self.members: list[str] = []
        self.sharing = False
        self.shares: dict[str, int] = {}
        self.update_index, self.phase = -1, 0
        self.state_version = -1
        self.last_state_at = float("-inf")
        self.resets_sent = agent.critic_resets
        self._grads: dict[tuple[int, int], dict[str, Message]] = collections.defaultdict(dict)
        self._cond = threading.Condition()
        self.stats = {"replicas": 0.0, "replica_shares_missed": 0.0, "replica_states_sent": 0.0,
                      "replica_wait_s": 0.0, "replica_updates": 0.0}
        self._batch_pubs: dict[str, Any] = {}
        self._average = node.publisher(self.keys.replica_average)
        self._state = node.publisher(self.keys.replica_state)
        node.subscribe(self.keys.replica_gradient(), self._on_gradient)
        node.subscribe(self.keys.status("replica"), self._on_status)
        self._alive = node.session.liveliness().declare_subscriber(self.keys.alive("replica"), self._on_alive,
                                                                    history=True)
        agent.share_batch, agent.grad_reduce = self.share_batch, self.reduce

    # ------------------------------------------------------------ what arrives
    def _on_alive(self, sample) -> None:
        import zenoh

        replica = str(sample.key_expr).rpartition("/")[2]
        with self._cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(replica)
            else:
                self.live.discard(replica)
                self.synced.discard(replica)
                self.asking.discard(replica)
                self.left_out.pop(replica, None)
            self._cond.notify_all()

    def _on_status(self, sample) -> None:
        message = self.node.status_from(sample)
        if message is None:
            return
        stats, replica = message.meta.get("stats", {}), message.meta["id"]
        if stats.get("needs_state", 0.0) != 1.0:
            return
        with self._cond:
            # A replica asks once it listens (its token alone may come before its subscriptions); one in step
            # asks again only if it saw a share at or after our last state and could not use it (an older
            # status, sent before that state reached it, is no request).
            if replica not in self.synced or stats.get("seen_update", -1.0) >= self.state_version:
                self.synced.discard(replica)
                self.asking.add(replica)

    def _on_gradient(self, sample) -> None:
        message = self.node.rejections.decode(sample.payload.to_bytes(), "gradient")
        if message is None or not self.node.sender_matches_key(sample, message.meta["sender"]):
            return
        meta = message.meta
        if meta["epoch"] != self.epoch:
            return  # for a learner process before this one: nothing to do with it
        with self._cond:
            # Only this update's, from its members: anything else is late (ignored) or would pile up unread.
            if meta["update"] == self.update_index and meta["sender"] in self.members:
                self._grads[(meta["update"], meta["phase"])][meta["sender"]] = message
                self._cond.notify_all()

    # ------------------------------------------------------------ one update
    def _send_state(self, updates: int) -> None:
        self._state.put(encode(Message("learner_state", {"epoch": self.epoch, "version": updates},
                                       state_arrays(self.agent))))
        self.stats["replica_states_sent"] += 1

    def share_batch(self, batch: TensorDictBase, reward: torch.Tensor) -> tuple[TensorDictBase, torch.Tensor]:
        updates, now = self.agent.num_updates, time.monotonic()
        with self._cond:
            self.update_index, self.phase = updates, 0
            for old in [k for k in self._grads if k[0] < updates]:
                del self._grads[old]
            waiting = {r for r in (self.asking & self.live) - self.synced
                       if self.left_out.get(r, (0.0, 0.0))[0] <= now}
            reset = self.agent.critic_resets != self.resets_sent
            send = (reset or (waiting and now - self.last_state_at >= self.state_every_s)) \
                and bool(self.synced | waiting)
            if reset or send:
                self.synced |= waiting if send else set()
                self.asking -= waiting if send else set()
                self.resets_sent = self.agent.critic_resets
            if send:
                self.state_version, self.last_state_at = updates, now
            self.members = sorted(self.synced)[:batch.batch_size[0] - 1]
        if send:  # outside the lock: a big state must not hold up the Zenoh callbacks
            self._send_state(updates)
        self.stats["replicas"] = float(len(self.members))
        self.sharing = bool(self.members)  # every phase of a shared update gets an average, even if all missed
        if not self.members:
            return batch, reward
        sizes = share_sizes(batch.batch_size[0], len(self.members))
        self.shares = {self.node.id: sizes[0]}
        meta = {"epoch": self.epoch, "update": updates, "state": max(self.state_version, 0)}
        if updates % DIGEST_EVERY == 0:  # the members check that they still hold what this learner holds
            meta["digest"] = state_digest(self.agent)
        lo = sizes[0]
        for member, size in zip(self.members, sizes[1:], strict=True):
            pub = self._batch_pubs.get(member)
            if pub is None:
                pub = self._batch_pubs[member] = self.node.publisher(self.keys.replica_batch(member))
            pub.put(encode(Message("replica_batch", meta, share_arrays(batch, reward, lo, lo + size))))
            self.shares[member] = size
            lo += size
        self.stats["replica_updates"] += 1
        return batch[:sizes[0]], reward[:sizes[0]]

    def reduce(self, params: list[torch.Tensor]) -> None:
        if not self.sharing:
            return
        phase, key = self.phase, (self.update_index, self.phase)
        self.phase += 1
        grads, own = gradients_as_vector(params)
        started = time.monotonic()
        deadline = started + self.timeout_s
        with self._cond:
            while True:
                arrived = self._grads.get(key, {})
                pending = [m for m in self.members if m not in arrived and m in self.live]
                left = deadline - time.monotonic()
                if not pending or left <= 0:
                    break
                self._cond.wait(left)
            arrived = dict(self._grads.get(key, {}))
        self.stats["replica_wait_s"] += time.monotonic() - started
        parts = [(self.shares[self.node.id], own)]
        for member in list(self.members):
            message = arrived.get(member)
            flat = message.arrays["flat"] if message is not None else None
            if message is not None and (message.meta["count"] != self.shares[member] or flat.size != own.numel()):
                self.node.rejections.reject("shape", f"{member}'s gradient of update {key[0]} phase {phase}: "
                                                     f"{flat.size} values over {message.meta['count']} "
                                                     f"transitions, expected {own.numel()} over "
                                                     f"{self.shares[member]}")
                message = None
            if message is None:
                self._leave_out(member)
                continue
            parts.append((self.shares[member], torch.from_numpy(np.array(flat, dtype=np.float32)).to(own.device)))
            self.left_out.pop(member, None)
        average = weighted_average(parts)
        total = sum(count for count, _ in parts)
        self._average.put(encode(Message("gradient", {"epoch": self.epoch, "update": key[0], "phase": phase,
                                                      "sender": self.node.id, "count": total},
                                         {"flat": average.cpu().numpy()})))
        write_vector_into(grads, average)

    def _leave_out(self, member: str) -> None:
        self.stats["replica_shares_missed"] += 1
        with self._cond:
            self.members.remove(member)  # its later phases of this update are not waited for either
            self.synced.discard(member)
            gone = member not in self.live
            if not gone:  # alive but late (slow, stuck, a slow link): waiting for it every update slows them all
                backoff = min(2 * self.left_out.get(member, (0.0, self.timeout_s / 2))[1], MAX_BACKOFF_S)
                self.left_out[member] = (time.monotonic() + backoff, backoff)
        if gone:  # it died: whoever comes back under its id is a new process, sent the state when it appears
            log.warning("replica %s left during update %d", member, self.update_index)
            return
        log.warning("replica %s missed update %d (left out for %.0f s; it rejoins with the learner's state)",
                    member, self.update_index, backoff)

    def close(self) -> None:
        self._alive.undeclare()


# ------------------------------------------------------------------------------------------ a replica
class ReplicaFollower:
    """A replica's side: takes the learner's shares, sends its gradients, steps with the learner's averages."""

    def __init__(self, node, agent, timeout_s: float = 10.0) -> None:
        self.node, self.agent, self.keys = node, agent, node.keys
        self.average_timeout_s = 2 * timeout_s + 5.0  # the learner may wait timeout_s for another replica first
        self.state_wait_s = timeout_s  # for a state that goes out just before its share (a big one takes a while)
        self.loaded: tuple[str, int] = ("", -1)  # the (epoch, version) of the last state loaded
        self.epoch = ""  # the learner process whose state this replica holds ("": none yet)
        self.current: tuple[str, int] = ("", -1)
        self.phase, self.count = 0, 0
        self.needs_state, self.seen_update = True, -1
        self.updates = 0
        self._batches: collections.deque[Message] = collections.deque(maxlen=4)
        self._averages: dict[tuple[str, int, int], Message] = {}
        self._states: dict[str, Message] = {}  # epoch -> its newest learner_state
        self._cond = threading.Condition()
        self._gradient = node.publisher(self.keys.replica_gradient(node.id))
        node.subscribe(self.keys.replica_batch(node.id), self._on_batch)
        node.subscribe(self.keys.replica_average, self._on_average)
        node.subscribe(self.keys.replica_state, self._on_state)
        node.subscribe(self.keys.status("learner"), self._on_learner_status)
        self.learner_updates = -1.0  # the learner's update count, from its status: a left-out replica sees it pass
        agent.grad_reduce = self.reduce

    def _decode(self, sample, kind: str) -> Message | None:
        return self.node.rejections.decode(sample.payload.to_bytes(), kind)

    def _on_batch(self, sample) -> None:
        message = self._decode(sample, "replica_batch")
        if message is not None:
            with self._cond:
                self._batches.append(message)
                self._cond.notify_all()

    def _on_average(self, sample) -> None:
        message = self._decode(sample, "gradient")
        if message is not None:
            meta = message.meta
            with self._cond:
                self._averages[(meta["epoch"], meta["update"], meta["phase"])] = message
                for old in [k for k in self._averages if k[1] < meta["update"] - 4]:
                    del self._averages[old]
                self._cond.notify_all()

    def _on_state(self, sample) -> None:
        message = self._decode(sample, "learner_state")
        if message is not None:
            with self._cond:
                held = self._states.get(message.meta["epoch"])
                if held is None or held.meta["version"] <= message.meta["version"]:
                    self._states = {message.meta["epoch"]: message}  # an older epoch's is of no use any more
                self._cond.notify_all()

    def _on_learner_status(self, sample) -> None:
        message = self.node.status_from(sample)
        if message is not None:
            self.learner_updates = message.meta.get("stats", {}).get("updates", self.learner_updates)

    def step(self, wait_s: float = 0.5) -> bool:
        """One update if a share came (False: none, or this replica is out of step and waits for a state)."""
        with self._cond:
            if not self._batches and not self._cond.wait_for(lambda: bool(self._batches), wait_s):
                if not self.needs_state and self.learner_updates > self.agent.num_updates + 1:
                    # No share, and the learner updates on: it left this replica out (late, or its state lost).
                    self._need_state(f"the learner is at update {self.learner_updates:.0f}, this replica at "
                                     f"{self.agent.num_updates}")
                return False
            message = self._batches.popleft()
        epoch, update, state = (message.meta[k] for k in ("epoch", "update", "state"))
        self.seen_update = update
        in_step = (epoch, update) == (self.epoch, self.agent.num_updates)
        # A state sent with this very share (a replica joined or resynced, or PEBBLE reset the critic): every
        # member loads it, in step or not; the learner's state after a critic reset is not ours.
        sent_now = state == update and (epoch, state) != self.loaded
        if (sent_now or not in_step) and not self._load_state(epoch, state, update):
            self._need_state(f"a share of update {update} came while this replica is at "
                             f"{self.agent.num_updates} of {self.epoch or 'no learner'}"
                             + (" (and its state did not)" if sent_now else ""))
            return False
        digest = message.meta.get("digest")
        if digest is not None and digest != state_digest(self.agent):
            self._need_state(f"its state differs from the learner's at update {update} (digest {digest})")
            return False
        batch, reward = share_from_message(message)
        self.current, self.phase, self.count = (epoch, update), 0, batch.batch_size[0]
        try:
            self.agent.update_relabelled(batch, reward)
        except ReplicaOutOfStepError as err:
            self._need_state(str(err))
            return False
        self.needs_state = False
        self.updates += 1
        return True

    def _load_state(self, epoch: str, version: int, update: int) -> bool:
        """Load the learner's state ``version`` of ``epoch`` if it is this share's (it goes out just before)."""
        if version != update:
            return False
        with self._cond:
            self._cond.wait_for(lambda: epoch in self._states and self._states[epoch].meta["version"] >= version,
                                self.state_wait_s)
            message = self._states.get(epoch)
        if message is None or message.meta["version"] != version:
            return False
        try:
            load_state_arrays(self.agent, message.arrays, version)
        except ValueError as err:
            self.node.rejections.reject("schema", str(err))
            return False
        self.epoch, self.loaded = epoch, (epoch, version)
        log.info("replica %s: holds the learner's state at update %d (%s)", self.node.id, version, epoch)
        return True

    def _need_state(self, why: str) -> None:
        if not self.needs_state:
            log.warning("replica %s: out of step (%s); waiting for the learner's state", self.node.id, why)
        self.needs_state, self.epoch, self.loaded = True, "", ("", -1)
        self.report(force=True)

    def reduce(self, params: list[torch.Tensor]) -> None:
        epoch, update = self.current
        phase = self.phase
        self.phase += 1
        grads, own = gradients_as_vector(params)
        self._gradient.put(encode(Message("gradient", {"epoch": epoch, "update": update, "phase": phase,
                                                       "sender": self.node.id, "count": self.count},
                                          {"flat": own.cpu().numpy()})))
        key = (epoch, update, phase)
        with self._cond:
            self._cond.wait_for(lambda: key in self._averages, self.average_timeout_s)
            message = self._averages.get(key)
        if message is None:
            raise ReplicaOutOfStepError(f"no average for update {update} phase {phase} within "
                                   f"{self.average_timeout_s:.0f} s")
        flat = message.arrays["flat"]
        if flat.size != own.numel():
            self.node.rejections.reject("shape", f"an average of {flat.size} values for {own.numel()} parameters")
            raise ReplicaOutOfStepError("the learner's average has another size")
        write_vector_into(grads, torch.from_numpy(np.array(flat, dtype=np.float32)).to(own.device))

    def report(self, force: bool = False) -> None:
        self.node.report("waiting for the learner's state" if self.needs_state else "running",
                         {"updates": float(self.agent.num_updates), "replica_updates": float(self.updates),
                          "needs_state": float(self.needs_state), "seen_update": float(self.seen_update)},
                         force=force)


def run_replica(agent, keys: Keys, zenoh_cfg: ZenohConfig, node_id: str, timeout_s: float = 10.0,
                torch_threads: int = 1) -> int:
    """``navistar replica``: a data-parallel replica of the run's learner, until the supervisor's stop."""
    from runtime.node import Node

    if torch_threads:
        torch.set_num_threads(torch_threads)
    node = Node("replica", node_id, keys, zenoh_cfg)
    follower = ReplicaFollower(node, agent, timeout_s)
    follower.report(force=True)  # listening: asks the learner for its state
    log.info("replica %s: waiting for the learner's state", node_id)
    try:
        while not node.stop.is_set():
            follower.step()
            follower.report()
        # The learner's last shares may have come with the stop (its averages are out before it steps): take them.
        follower.average_timeout_s = 2.0
        while follower.step(wait_s=0.2):
            pass
    finally:
        log.info("replica %s stopped at update %d (%d shares of its own): state digest %s", node_id,
                 agent.num_updates, follower.updates, state_digest(agent))
        node.report("stopped", {"updates": float(agent.num_updates)}, force=True)
        node.close()
    return 0
