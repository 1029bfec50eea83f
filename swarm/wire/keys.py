"""Key expressions of the swarm, built and parsed in this one module.

Every key starts with ``fleet/`` and puts a robot or process id in a chunk of its own
(``fleet/<kind>/<id>/...``): access-control rules can then grant a robot its own keys
with one wildcard, and a subscriber to ``fleet/observer/*/observations`` hears every
observer. Publishers use concrete keys, subscribers wildcards.

Nothing here imports zenoh, so the schemas and offline tools can use it for free.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "fleet"

# Long enough for "observer-north-03" or a hostname, short enough for a table column.
MAX_ID_LENGTH = 64

# Characters with a meaning in key expressions or selectors. Whitespace and control
# characters are refused as well: zenoh accepts them, but they make ids that cannot be
# typed into an access-control file or told apart in `swarm ps`.
_FORBIDDEN = frozenset("/*?#$")
_PLACEHOLDER = re.compile(r"^\{(\w+)\}$")


class KeyExprError(ValueError):
    """An id or key expression that does not fit the swarm's key layout."""


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it can be one chunk of a key, else raise KeyExprError.

    An id is a non-empty string of at most MAX_ID_LENGTH printable, non-space
    characters, without ``/ * ? # $`` and not starting with ``@`` (zenoh matches such
    chunks only literally, so a wildcard subscriber would not hear them).
    """
    if not isinstance(value, str):
        raise KeyExprError(f"{what} must be a string, got {type(value).__name__}")
    if not value:
        raise KeyExprError(f"{what} must not be empty")
    if len(value) > MAX_ID_LENGTH:
        raise KeyExprError(f"{what} is {len(value)} characters long, at most {MAX_ID_LENGTH}")
    if value.startswith("@"):
        raise KeyExprError(f"{what} {value!r} must not start with '@'")
    bad = sorted({c for c in value if c in _FORBIDDEN or not c.isprintable() or c.isspace()})
    if bad:
        raise KeyExprError(f"{what} {value!r} holds forbidden characters {bad!r}")
    return value


@dataclass(frozen=True)
class Channel:
    """One key layout of the swarm: how to build it, subscribe to it, parse it, document it.

    ``pattern`` is a key whose ``{name}`` chunks are ids, e.g.
    ``fleet/observer/{id}/observations``.
    """

    name: str
    pattern: str
    what: str
    publishers: str
    subscribers: str
    schema: str

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the id chunks, in order."""
        return tuple(
            m.group(1) for chunk in self.pattern.split("/") if (m := _PLACEHOLDER.match(chunk))
        )

    def key(self, **ids: str) -> str:
        """The concrete key for these ids (each validated)."""
        if set(ids) != set(self.fields):
            raise KeyExprError(f"{self.name} key needs ids {list(self.fields)}, got {sorted(ids)}")
        return "/".join(self._chunk(chunk, ids) for chunk in self.pattern.split("/"))

    def wildcard(self, **ids: str) -> str:
        """A subscription key: the given ids fixed, every other id chunk ``*``."""
        unknown = set(ids) - set(self.fields)
        if unknown:
            raise KeyExprError(f"{self.name} key has no ids {sorted(unknown)}")
        return "/".join(self._chunk(chunk, ids, default="*") for chunk in self.pattern.split("/"))

    def parse(self, key: object) -> dict[str, str]:
        """The ids of a concrete key of this channel (a str or a zenoh KeyExpr)."""
        text = str(key)
        chunks, expected = text.split("/"), self.pattern.split("/")
        if len(chunks) != len(expected):
            raise KeyExprError(f"{text!r} is not a {self.name} key ({self.pattern})")
        ids: dict[str, str] = {}
        for chunk, want in zip(chunks, expected, strict=True):
            m = _PLACEHOLDER.match(want)
            if m is None:
                if chunk != want:
                    raise KeyExprError(f"{text!r} is not a {self.name} key ({self.pattern})")
            else:
                ids[m.group(1)] = validate_id(chunk, f"{m.group(1)} in {text!r}")
        return ids

    def matches(self, key: object) -> bool:
        """True if ``key`` is a concrete key of this channel."""
        try:
            self.parse(key)
        except KeyExprError:
            return False
        return True

    def _chunk(self, chunk: str, ids: dict[str, str], default: str | None = None) -> str:
        m = _PLACEHOLDER.match(chunk)
        if m is None:
            return chunk
        name = m.group(1)
        if name not in ids and default is not None:
            return default
        return validate_id(ids[name], f"{self.name} {name}")


WORLD_TRUTH = Channel(
    name="world truth",
    pattern=f"{ROOT}/world/truth",
    what="ground-truth particle positions (simulation only, never fused)",
    publishers="world simulator",
    subscribers="simulated observers and gliders (their sensing), evaluation",
    schema="`WorldTruth`",
)
OBSERVATIONS = Channel(
    name="observations",
    pattern=f"{ROOT}/observer/{{id}}/observations",
    what="particles seen by one aerial observer",
    publishers="observer `<id>`",
    subscribers="fusion service",
    schema="`ObservationBatch`",
)
GLIDER_FIX = Channel(
    name="glider fix",
    pattern=f"{ROOT}/glider/{{id}}/fix",
    what="one glider's position and sampled flow velocity",
    publishers="glider `<id>`",
    subscribers="fusion service",
    schema="`GliderFix`",
)
OBSERVER_HISTORY = Channel(
    name="observer history",
    pattern=f"{ROOT}/observer/{{id}}/history",
    what="queryable: observer `<id>`'s recent batches (bounded), for a restarted fusion",
    publishers="observer `<id>` (queryable)",
    subscribers="fusion service (`get`, on resuming from a checkpoint)",
    schema="`?after=<t>` -> `ObservationBatch` replies",
)
GLIDER_HISTORY = Channel(
    name="glider history",
    pattern=f"{ROOT}/glider/{{id}}/history",
    what="queryable: glider `<id>`'s recent fixes (bounded), for a restarted fusion",
    publishers="glider `<id>` (queryable)",
    subscribers="fusion service (`get`, on resuming from a checkpoint)",
    schema="`?after=<t>` -> `GliderFix` replies",
)
FUSION_SETS = Channel(
    name="coherent sets",
    pattern=f"{ROOT}/fusion/sets",
    what="latest coherent sets (public, plain msgpack map)",
    publishers="fusion service",
    subscribers="planner, adaptive observers, monitoring, outside clients",
    schema="`CoherentSets`",
)
FUSION_QUERY = Channel(
    name="sets query",
    pattern=f"{ROOT}/fusion/query",
    what="queryable: latest sets, or labels at given points",
    publishers="fusion service (queryable)",
    subscribers="planner, tools (`get`)",
    schema="`SetsQuery` -> `SetsReply`",
)
BOAT_MAVLINK_IN = Channel(
    name="boat mavlink in",
    pattern=f"{ROOT}/boat/{{id}}/mavlink/in",
    what="MAVLink frames to boat `<id>` (missions)",
    publishers="planner",
    subscribers="boat `<id>`",
    schema="raw MAVLink v2 bytes",
)
BOAT_MAVLINK_OUT = Channel(
    name="boat mavlink out",
    pattern=f"{ROOT}/boat/{{id}}/mavlink/out",
    what="MAVLink frames from boat `<id>` (acks, telemetry)",
    publishers="boat `<id>`",
    subscribers="planner",
    schema="raw MAVLink v2 bytes",
)
MISSION_STATUS = Channel(
    name="mission status",
    pattern=f"{ROOT}/planner/{{id}}/status",
    what="the planner's view of boat `<id>`'s mission: state, track, energy, outcome",
    publishers="planner",
    subscribers="launcher (summary, figure), adaptive observers (the goal), tools",
    schema="`MissionStatus`",
)
OBSERVER_CLAIM = Channel(
    name="observer claim",
    pattern=f"{ROOT}/observer/{{id}}/claim",
    what="where adaptive observer `<id>` is going to look: its target and rectangle",
    publishers="observer `<id>` (`--adaptive`)",
    subscribers="the other adaptive observers",
    schema="`ObserverClaim`",
)
CROWD_REGIONS = Channel(
    name="crowd regions",
    pattern=f"{ROOT}/crowd/{{id}}/regions",
    what="a crowd's coherent sets as regions (entry, exit, waiting, other), with forgetting",
    publishers="crowd service `<id>` (`swarm crowd-live`)",
    subscribers="monitoring, planner, outside clients",
    schema="`CrowdRegions`",
)
PRESENCE = Channel(
    name="presence",
    pattern=f"{ROOT}/presence/{{role}}/{{id}}",
    what="liveliness token of each running process",
    publishers="every process (router, world, observers, gliders, fusion, planner, boats)",
    subscribers="`swarm ps`, router log, launcher (liveliness)",
    schema="liveliness token, no payload",
)

CHANNELS: tuple[Channel, ...] = (
    WORLD_TRUTH,
    OBSERVATIONS,
    GLIDER_FIX,
    OBSERVER_HISTORY,
    GLIDER_HISTORY,
    FUSION_SETS,
    FUSION_QUERY,
    BOAT_MAVLINK_IN,
    BOAT_MAVLINK_OUT,
    MISSION_STATUS,
    OBSERVER_CLAIM,
    CROWD_REGIONS,
    PRESENCE,
)

# Fixed keys.
WORLD_TRUTH_KEY = WORLD_TRUTH.key()
FUSION_SETS_KEY = FUSION_SETS.key()
FUSION_QUERY_KEY = FUSION_QUERY.key()

# Subscriptions.
ALL_OBSERVATIONS = OBSERVATIONS.wildcard()  # fleet/observer/*/observations
ALL_GLIDER_FIXES = GLIDER_FIX.wildcard()  # fleet/glider/*/fix
ALL_BOATS_OUT = BOAT_MAVLINK_OUT.wildcard()  # fleet/boat/*/mavlink/out
ALL_OBSERVER_HISTORY = OBSERVER_HISTORY.wildcard()  # fleet/observer/*/history
ALL_GLIDER_HISTORY = GLIDER_HISTORY.wildcard()  # fleet/glider/*/history
ALL_MISSION_STATUS = MISSION_STATUS.wildcard()  # fleet/planner/*/status
ALL_CROWD_REGIONS = CROWD_REGIONS.wildcard()  # fleet/crowd/*/regions
ALL_OBSERVER_CLAIMS = OBSERVER_CLAIM.wildcard()  # fleet/observer/*/claim
ALL_PRESENCE = f"{ROOT}/presence/**"


def observations_key(observer_id: str) -> str:
    """``fleet/observer/<id>/observations``."""
    return OBSERVATIONS.key(id=observer_id)


def glider_fix_key(glider_id: str) -> str:
    """``fleet/glider/<id>/fix``."""
    return GLIDER_FIX.key(id=glider_id)


def observer_history_key(observer_id: str) -> str:
    """``fleet/observer/<id>/history``: the observer's history queryable. Query
    ``<key>?after=<world time>`` (swarm.wire.history.AFTER_PARAMETER): one reply per batch, as
    published, oldest first; an error reply says the history no longer reaches back."""
    return OBSERVER_HISTORY.key(id=observer_id)


def glider_history_key(glider_id: str) -> str:
    """``fleet/glider/<id>/history``: the glider's history queryable (as the observer's)."""
    return GLIDER_HISTORY.key(id=glider_id)


def boat_mavlink_in_key(boat_id: str) -> str:
    """``fleet/boat/<id>/mavlink/in``: frames to the boat."""
    return BOAT_MAVLINK_IN.key(id=boat_id)


def boat_mavlink_out_key(boat_id: str) -> str:
    """``fleet/boat/<id>/mavlink/out``: frames from the boat."""
    return BOAT_MAVLINK_OUT.key(id=boat_id)


def mission_status_key(boat_id: str) -> str:
    """``fleet/planner/<id>/status``: the planner's status of boat ``<id>``'s mission."""
    return MISSION_STATUS.key(id=boat_id)


def observer_claim_key(observer_id: str) -> str:
    """``fleet/observer/<id>/claim``: where adaptive observer ``<id>`` is going to look."""
    return OBSERVER_CLAIM.key(id=observer_id)


def observer_from_claim_key(key: object) -> str:
    """The observer id of a claim key."""
    return OBSERVER_CLAIM.parse(key)["id"]


def crowd_regions_key(service_id: str) -> str:
    """``fleet/crowd/<id>/regions``: the regions published by crowd service ``<id>``."""
    return CROWD_REGIONS.key(id=service_id)


def presence_key(role: str, process_id: str) -> str:
    """``fleet/presence/<role>/<id>``: a process's liveliness token."""
    return PRESENCE.key(role=role, id=process_id)


def presence_wildcard(role: str | None = None) -> str:
    """Liveliness subscription for every process, or every process of one role."""
    return ALL_PRESENCE if role is None else PRESENCE.wildcard(role=role)


def observer_from_key(key: object) -> str:
    """The observer id of an observations key."""
    return OBSERVATIONS.parse(key)["id"]


def glider_from_key(key: object) -> str:
    """The glider id of a glider fix key."""
    return GLIDER_FIX.parse(key)["id"]


def boat_from_key(key: object) -> str:
    """The boat id of a ``mavlink/in`` or ``mavlink/out`` key."""
    for channel in (BOAT_MAVLINK_IN, BOAT_MAVLINK_OUT):
        if channel.matches(key):
            return channel.parse(key)["id"]
    raise KeyExprError(f"{str(key)!r} is not a boat mavlink key")


def presence_from_key(key: object) -> tuple[str, str]:
    """``(role, id)`` of a presence token's key."""
    ids = PRESENCE.parse(key)
    return ids["role"], ids["id"]


def key_table_markdown(channels: tuple[Channel, ...] = CHANNELS) -> str:
    """The README's table of keys, made from the channels so it cannot drift from the code
    (swarm.wire.roles.channels() adds those of a sensor role declared there)."""
    rows = [
        "| Key | What | Published by | Subscribed by | Schema |",
        "| --- | --- | --- | --- | --- |",
    ]
    for channel in channels:
        key = channel.pattern.replace("{", "<").replace("}", ">")
        rows.append(
            f"| `{key}` | {channel.what} | {channel.publishers} | {channel.subscribers} "
            f"| {channel.schema} |"
        )
    return "\n".join(rows) + "\n"
