"""Zenoh key expressions. Everything of one run lives under ``navistar/<run>/``."""

from __future__ import annotations

from dataclasses import dataclass

from protocol.schemas import ID_PATTERN


def check_id(kind: str, value: str) -> str:
    if not ID_PATTERN.match(value):
        raise ValueError(f"{kind}: {value!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run (``run`` and ids: 1-64 of ``A-Za-z0-9_.-``)."""

    run: str

    def __post_init__(self) -> None:
        check_id("run", self.run)

    @property
    def prefix(self) -> str:
        return f"navistar/{self.run}"

    def transitions(self, actor_id: str = "*") -> str:
        """put, message ``transitions``: actor -> replay."""
        return f"{self.prefix}/transitions/{actor_id if actor_id == '*' else check_id('actor_id', actor_id)}"

    def episodes(self, actor_id: str = "*") -> str:
        """put, message ``episodes``: actor -> anyone (supervisor, learner stats)."""
        return f"{self.prefix}/episodes/{actor_id if actor_id == '*' else check_id('actor_id', actor_id)}"

    def weights(self, model: str) -> str:
        """put, message ``weights`` (model ``policy`` or ``reward``): learner/reward model -> consumers."""
        if model not in ("policy", "reward"):
            raise ValueError(f"model: must be policy or reward, got {model!r}")
        return f"{self.prefix}/weights/{model}"

    @property
    def replay_sample(self) -> str:
        """queryable: payload ``sample_request``, reply ``sample`` or ``sample_refused``."""
        return f"{self.prefix}/replay/sample"

    def status(self, role: str = "*", id: str = "*") -> str:
        """put, message ``status``: every role, periodically."""
        return f"{self.prefix}/status/{role}/{id}"

    def alive(self, role: str = "*", id: str = "*") -> str:
        """liveliness token of a running role instance."""
        return f"{self.prefix}/alive/{role}/{id}"

    @property
    def control(self) -> str:
        """put, message ``control``: supervisor -> all roles."""
        return f"{self.prefix}/control"

    def replica_batch(self, replica_id: str = "*") -> str:
        """put, message ``replica_batch``: learner -> one data-parallel replica (its share of an update's batch)."""
        return f"{self.prefix}/replicas/batch/{replica_id if replica_id == '*' else check_id('replica_id', replica_id)}"

    def replica_gradient(self, replica_id: str = "*") -> str:
        """put, message ``gradient``: a replica -> the learner (its share's gradient of one phase)."""
        return (f"{self.prefix}/replicas/gradient/"
                f"{replica_id if replica_id == '*' else check_id('replica_id', replica_id)}")

    @property
    def replica_average(self) -> str:
        """put, message ``gradient``: learner -> replicas (the averaged gradient every replica steps with)."""
        return f"{self.prefix}/replicas/average"

    @property
    def replica_state(self) -> str:
        """put, message ``learner_state``: learner -> replicas (everything an update reads, to (re)join)."""
        return f"{self.prefix}/replicas/state"

    def prefs_query(self, source_id: str = "*") -> str:
        """queryable (reward model): payload ``query_request``, reply ``preference_query`` or ``no_query``.
        A source asks on its own ``prefs/query/<source_id>`` (the ACL lets it write no other)."""
        return f"{self.prefix}/prefs/query/{source_id if source_id == '*' else check_id('source_id', source_id)}"

    def prefs_label(self, source_id: str = "*") -> str:
        """queryable (reward model): payload ``preference_label``, reply ``label_ack`` (after a durable write).
        A source labels on its own ``prefs/label/<source_id>``: the key is its authenticated identity."""
        return f"{self.prefix}/prefs/label/{source_id if source_id == '*' else check_id('source_id', source_id)}"
