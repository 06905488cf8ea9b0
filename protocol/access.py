"""Who may send what: the Zenoh access-control (ACL) rules of a run, derived from its key expressions.

A secured run's router (the supervisor) authenticates every peer by user name and
password (Zenoh's ``usrpwd`` authentication) and applies these rules with
``default_permission: deny``. A member is one role instance, ``(role, id)``, whose
Zenoh user name is :func:`username`. Every member may *read* the run (subscribe,
watch liveliness, receive puts and replies) and publish its own ``status`` and
liveliness token; what it may *write* depends on its role:

========  =====================================================================
role      may also
========  =====================================================================
actor     put ``transitions/<id>`` and ``episodes/<id>`` (its own id only)
learner   put ``weights/policy``; query ``replay/sample``; put ``replicas/batch/*``, ``replicas/average``
          and ``replicas/state`` (data-parallel replicas, learner/replicas.py)
replica   put ``replicas/gradient/<id>`` (its own id only)
replay    answer ``replay/sample``
reward    put ``weights/reward``; answer ``prefs/query/*`` and ``prefs/label/*``
source    query ``prefs/query/<id>`` and ``prefs/label/<id>`` (its own id only: teacher, humans)
========  =====================================================================

``control`` (stop) is written only by the router's own session (the supervisor),
which the rules do not restrict. Anything else, and any peer without valid
credentials, is refused by the router.
"""

from __future__ import annotations

from collections.abc import Iterable

from protocol.keys import Keys, check_id

ROLES = ("actor", "learner", "replay", "reward", "source", "replica")

# Zenoh 1.x ACL message kinds.
READ_INGRESS = ("declare_subscriber", "declare_liveliness_subscriber", "liveliness_query")
EGRESS = ("put", "delete", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
          "declare_liveliness_subscriber", "liveliness_query")


def username(role: str, node_id: str) -> str:
    """The Zenoh user name of one role instance (``role.id``)."""
    if role not in ROLES:
        raise ValueError(f"role: must be one of {', '.join(ROLES)}, got {role!r}")
    return f"{role}.{check_id('id', node_id)}"


def _rule(rule_id: str, flows: Iterable[str], messages: Iterable[str], keys: Iterable[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": list(flows), "messages": list(messages),
            "key_exprs": list(keys)}


def _writes(keys: Keys, role: str, node_id: str) -> list[tuple[tuple[str, ...], list[str]]]:
    """(ingress message kinds, key expressions) this member may send beyond status and liveliness."""
    if role == "actor":
        return [(("put",), [keys.transitions(node_id), keys.episodes(node_id)])]
    if role == "learner":
        return [(("put",), [keys.weights("policy"), keys.replica_batch(), keys.replica_average, keys.replica_state]),
                (("query",), [keys.replay_sample])]
    if role == "replica":  # its gradient on a key that names it: the key a gradient arrives on is its sender
        return [(("put",), [keys.replica_gradient(node_id)])]
    if role == "replay":
        return [(("declare_queryable", "reply"), [keys.replay_sample])]
    if role == "reward":
        return [(("put",), [keys.weights("reward")]),
                (("declare_queryable", "reply"), [keys.prefs_query(), keys.prefs_label()])]
    # A source asks and labels on keys carrying its own id, so the key a label arrives on is its sender.
    return [(("query",), [keys.prefs_query(node_id), keys.prefs_label(node_id)])]


def access_control(keys: Keys, members: Iterable[tuple[str, str]]) -> dict:
    """The router's ``access_control`` section for ``members`` ((role, id) pairs) of run ``keys.run``."""
    members = list(dict.fromkeys(members))
    everything = f"{keys.prefix}/**"
    rules = [_rule("read", ["ingress"], READ_INGRESS, [everything]),
             _rule("receive", ["egress"], EGRESS, [everything])]
    subjects, policies = [], []
    for role, node_id in members:
        user = username(role, node_id)
        own = [_rule(f"{user}/self", ["ingress"], ("put", "liveliness_token"),
                     [keys.status(role, node_id), keys.alive(role, node_id)])]
        own += [_rule(f"{user}/write{i}", ["ingress"], kinds, exprs)
                for i, (kinds, exprs) in enumerate(_writes(keys, role, node_id))]
        rules += own
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"rules": ["read", "receive", *(r["id"] for r in own)], "subjects": [user]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
