"""The router's access control for a secure deployment, made from the role table.

Everything is denied unless granted (README, "Security"): anyone with a certificate of
the CA may watch the presence tokens; each process may declare its own presence and
read, write and serve its own keys ``fleet/<role>/<id>/**``; it may read (subscribe,
query) only what its role subscribes to (``swarm.wire.roles.reads``: an observer the
world's truth, the fusion the sensors and their histories, the planner the sets and its
boats' telemetry, the monitor everything, a boat nothing more); a role's entry grants
what it writes or serves beyond its keys (the world's truth, the fusion's sets and query,
the planner's missions) and what it may not write (a boat's own ``mavlink/in``); a router
may do everything. Enforcement is the router's, so a secure deployment is clients of routers
that hold the same rules.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from swarm.app.certs import Identity, unique_identities
from swarm.wire import keys, roles

# Message kinds of zenoh 1.x access control.
PUT, DELETE = "put", "delete"
SUBSCRIBE, QUERY, QUERYABLE, REPLY = "declare_subscriber", "query", "declare_queryable", "reply"
TOKEN, LIVELINESS_SUBSCRIBE, LIVELINESS_QUERY = (
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
MESSAGES = (
    PUT,
    DELETE,
    SUBSCRIBE,
    QUERY,
    QUERYABLE,
    REPLY,
    TOKEN,
    LIVELINESS_SUBSCRIBE,
    LIVELINESS_QUERY,
)
READ = (SUBSCRIBE, QUERY)
WATCH = (LIVELINESS_SUBSCRIBE, LIVELINESS_QUERY)
WRITE = (PUT, DELETE)
SERVE = (QUERYABLE, REPLY)


def own_keys(identity: Identity) -> str:
    """``fleet/<role>/<id>/**``: the keys a process owns (its robot's subtree)."""
    return f"{keys.ROOT}/{identity.role}/{identity.id}/**"


def service_grants(identity: Identity) -> dict[tuple[str, ...], tuple[str, ...]]:
    """Message kinds -> key expressions a role may write beyond its own keys (its entry in
    swarm.wire.roles; a role that is not in the table gets none)."""
    role = roles.ROLES.get(identity.role)
    if role is None:
        return {}
    if role.forwards_everything:
        return {MESSAGES: (f"{keys.ROOT}/**",)}
    grants: dict[tuple[str, ...], tuple[str, ...]] = {}
    if role.writes:
        grants[WRITE] = role.writes
    if role.serves:
        grants[SERVE] = role.serves
    return grants


def reads(identity: Identity) -> tuple[str, ...]:
    """Key expressions ``identity`` may subscribe to and query: its own keys, and what its
    role subscribes to (swarm.wire.roles.reads; a role not in the table: nothing more)."""
    role = roles.ROLES.get(identity.role)
    return (own_keys(identity), *(() if role is None else roles.reads(role)))


def access_control(identities: Iterable[Identity]) -> dict[str, Any]:
    """The router's ``access_control`` config for these identities (see the module doc)."""
    everything = f"{keys.ROOT}/**"
    rules: list[dict[str, Any]] = [
        _rule("forward", "allow", "egress", MESSAGES, [everything]),
        _rule("watch presence", "allow", "ingress", WATCH, [keys.ALL_PRESENCE]),
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies: list[dict[str, Any]] = [
        {"rules": ["forward", "watch presence"], "subjects": ["anyone"]}
    ]
    for identity in unique_identities(identities):
        name = identity.common_name
        mine = [
            _rule(f"{name}: presence", "allow", "ingress", (TOKEN,), [_presence(identity)]),
            _rule(f"{name}: own keys", "allow", "ingress", (*WRITE, *SERVE), [own_keys(identity)]),
            _rule(f"{name}: reads", "allow", "ingress", READ, list(reads(identity))),
        ]
        for i, (messages, exprs) in enumerate(service_grants(identity).items()):
            mine.append(_rule(f"{name}: service {i}", "allow", "ingress", messages, exprs))
        role = roles.ROLES.get(identity.role)
        for why, key in () if role is None else role.denied_keys(identity.id):
            mine.append(_rule(f"{name}: {why}", "deny", "ingress", WRITE, [key]))
        rules += mine
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def access_control_json5(identities: Iterable[Identity]) -> str:
    """``access_control(...)`` as text for ``swarm router --acl FILE`` (JSON is JSON5)."""
    header = "// Made by `swarm certs` (swarm/app/access.py) from the scenario's processes.\n"
    return header + json.dumps(access_control(identities), indent=2) + "\n"


def _rule(rule_id, permission, flow, messages, key_exprs) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": permission,
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def _presence(identity: Identity) -> str:
    return keys.presence_key(identity.role, identity.id)
