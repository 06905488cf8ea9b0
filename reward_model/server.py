"""The reward-model service over Zenoh.

* subscribes ``transitions/*`` (the actors' stream, the same messages the replay service stores);
* queryable ``prefs/query/*``: a ``query_request`` gets a ``preference_query`` or ``no_query``;
* queryable ``prefs/label/*``: a ``preference_label`` gets a ``label_ack`` once the label is on disk. The last
  part of the key is the sender's source id (the ACL lets a source write only its own): a request naming
  another source is refused (reason ``key``), so a label is stored under the identity that authenticated;
* publishes ``weights/reward`` after every training round (and re-publishes the newest every few
  seconds so a learner that joins or restarts late gets it);
* reports ``status`` as role ``reward`` with labels, version, held-out accuracy, queries.

Callbacks only touch in-memory queues and SQLite; training runs in :meth:`serve`'s loop.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import zenoh

from protocol import Message
from reward_model.service import RewardModel
from runtime.interfaces import WeightsSink
from runtime.node import Node
from runtime.transport import ZenohWeightsSink

log = logging.getLogger("navistar.reward_model")


class RewardModelLoop:
    """The reward model's own work, placement-free: feedback rounds, training, publishing ``weights/reward``
    (and re-publishing the newest every few seconds, so a learner that joins or restarts late gets it)."""

    def __init__(self, model: RewardModel, weights: WeightsSink, report: Callable[[str, dict[str, float]], None],
                 republish_every_s: float = 5.0) -> None:
        self.model, self.weights, self.report = model, weights, report
        self.republish_every_s = republish_every_s
        self._last_publish = float("-inf")
        self._last_agreement = time.monotonic()

    def step(self) -> bool:
        """Round, training, publication, status; True if it trained."""
        self._republish_if_due()  # first: a restarted service serves its stored version before it trains
        self.model.maybe_start_round()
        weights = self.model.maybe_train()
        now = time.monotonic()
        if weights is not None:
            self.weights.publish(weights)
            self._last_publish = self._last_agreement = now
            agreement = self.model.measure_teacher_agreement()  # the new version's, once it is out
            log.info("reward model v%d: teacher agreement %.3f", self.model.version, agreement)
        elif now - self._last_agreement >= self.model.cfg.agreement_every_s:
            self.model.measure_teacher_agreement()  # the policy moved on since: same r̂, newer segments
            self._last_agreement = now
        self.report("running", self.model.stats())
        return weights is not None

    def _republish_if_due(self) -> None:
        now = time.monotonic()
        if self.model.latest_weights is not None and now - self._last_publish >= self.republish_every_s:
            self.weights.publish(self.model.latest_weights)
            self._last_publish = now


class RewardModelServer:
    """Serves a :class:`RewardModel` over Zenoh, on the node it is given (:class:`RewardModelLoop` does the work)."""

    def __init__(self, model: RewardModel, node: Node, republish_every_s: float = 5.0) -> None:
        self.model, self.node, self.num_agents = model, node, model.num_agents
        keys = node.keys
        self.node.subscribe(keys.transitions(), self._on_transitions)
        # The run's env steps are the replay's inserts: a reward model that joined late or restarted must not
        # wait for steps it never saw (the learner waits for its first reward, which pauses the actors).
        self.node.subscribe(keys.status("replay", "*"), self._on_replay_status)
        self.loop = RewardModelLoop(self.model, ZenohWeightsSink(self.node, "reward"), self.node.report,
                                    republish_every_s)
        self.node.serve(keys.prefs_query(), self._answer_query_request, keyed=self._answer_query_request)
        self.node.serve(keys.prefs_label(), self._answer_label, keyed=self._answer_label)

    def _on_transitions(self, sample: zenoh.Sample) -> None:
        message = self.node.rejections.decode(sample.payload.to_bytes(), "transitions")
        if message is None or not self.node.sender_matches_key(sample, message.meta["actor_id"]):
            return
        if message.arrays["agents"].shape[2] != self.num_agents:
            self.node.rejections.reject("shape", f"transitions with {message.arrays['agents'].shape[2]} agents, "
                                                 f"this run has {self.num_agents}")
            return
        self.model.add_transitions(message.arrays, message.meta["actor_id"])

    def _on_replay_status(self, sample: zenoh.Sample) -> None:
        message = self.node.status_from(sample)
        if message is not None:
            self.model.observe_run_steps(int(message.meta.get("stats", {}).get("inserts", 0)))

    def _answer_query_request(self, payload: bytes, key: str = "") -> Message:
        request = self.node.rejections.decode(payload, "query_request")
        if request is None:
            return self.node.bad_request("no_query")
        sender = key.rpartition("/")[2]
        if sender != request.meta["source_id"]:
            detail = f"a query_request naming source {request.meta['source_id']!r} arrived on {key}"
            self.node.rejections.reject("key", detail)
            return Message("no_query", {"reason": f"refused: key: {detail}"[:512], "retry_after": 1.0})
        return self.model.next_query(sender)

    def _answer_label(self, payload: bytes, key: str = "") -> Message:
        ack = self.model.submit_label(payload, sender=key.rpartition("/")[2])
        if not ack.meta["accepted"]:
            self.node.rejections.reject(ack.meta["reason"], ack.meta["detail"])
        return ack

    def step(self) -> bool:
        """One pass of the service loop (:class:`RewardModelLoop`). True if it trained."""
        return self.loop.step()

    def serve(self, until: float | None = None) -> None:
        """Run until the supervisor's stop (or ``until``, monotonic seconds)."""
        try:
            while not self.node.stop.is_set() and (until is None or time.monotonic() < until):
                if not self.step():
                    self.node.stop.wait(0.1)
        finally:
            self.close()

    def close(self) -> None:
        self.node.report("stopped", self.model.stats(), force=True)
        self.node.stop_serving()
        self.model.store.close()
        self.node.close()
