"""Every kind of process of the fleet, in one table.

A role is a presence role (``fleet/presence/<role>/<id>``), the first chunk of the keys
its processes own (``fleet/<role>/<id>/**``) and the role of their certificates. Its entry
says which ``swarm`` command runs it, what it may write beyond its own keys and what it
subscribes to or queries (the router's access control is made from both: ``reads``), and,
for a sensor, what it publishes for the fusion.
The CLI, the scenario files, the certificates, the fusion and the benchmarks all read this
table; adding a robot kind is one module plus one entry here (CONTRIBUTING.md).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from swarm.wire import keys, schemas


@dataclass(frozen=True)
class Source:
    """What a sensor role publishes for the fusion: messages of type ``message`` on
    ``channel`` (whose ``{id}`` is the sensor's id, equal to the message's ``sender``
    field), served again on ``history`` (``?after=<t>``) for a fusion that resumes."""

    channel: keys.Channel
    history: keys.Channel
    message: type[schemas.ObservationBatch] | type[schemas.GliderFix]
    sender: str  # the field of ``message`` that holds the sensor's id
    label: str  # what it publishes, in the plural, for tables and reports ("fixes")

    @classmethod
    def of(
        cls,
        role: str,
        suffix: str,
        message: type[schemas.ObservationBatch] | type[schemas.GliderFix],
        what: str,
        label: str,
    ) -> Source:
        """A new sensor role's source: ``message``s on ``fleet/<role>/<id>/<suffix>`` and its
        history on ``fleet/<role>/<id>/history`` (the built-in roles' keys have this shape)."""
        schema = f"`{message.__name__}`"
        channel = keys.Channel(
            f"{role} {suffix}", f"{keys.ROOT}/{role}/{{id}}/{suffix}", what,
            f"{role} `<id>`", "fusion service", schema,
        )  # fmt: skip
        history = keys.Channel(
            f"{role} history", f"{keys.ROOT}/{role}/{{id}}/history",
            f"queryable: {role} `<id>`'s recent messages (bounded), for a restarted fusion",
            f"{role} `<id>` (queryable)", "fusion service (`get`, on resuming from a checkpoint)",
            f"`?after=<t>` -> {schema} replies",
        )  # fmt: skip
        sender = "observer" if message is schemas.ObservationBatch else "glider"
        return cls(channel, history, message, sender, label)


@dataclass(frozen=True)
class Role:
    """One kind of process. ``module`` defines ``add_arguments(parser)`` and ``run(args)``
    for ``swarm <command>``; it is imported only when that command runs."""

    name: str
    summary: str
    command: str | None = None
    module: str | None = None
    source: Source | None = None
    writes: tuple[str, ...] = ()  # key expressions beyond fleet/<role>/<id>/** it may put
    serves: tuple[str, ...] = ()  # queryables beyond its own keys
    # (why, key pattern with {id} for its own id) it may not write, whatever else allows it
    denied: tuple[tuple[str, str], ...] = ()
    forwards_everything: bool = False  # a router relays every message of the fleet
    # key expressions it subscribes to or queries beyond its own keys and the presence
    # tokens; a sensor's truth and the fusion's sources are added by ``reads``
    subscribes: tuple[str, ...] = ()
    fuses: bool = False  # subscribes to every sensor role's channel and asks its history

    def denied_keys(self, process_id: str) -> tuple[tuple[str, str], ...]:
        return tuple((why, pattern.format(id=process_id)) for why, pattern in self.denied)


OBSERVATIONS = Source(
    keys.OBSERVATIONS, keys.OBSERVER_HISTORY, schemas.ObservationBatch, "observer", "observations"
)
GLIDER_FIXES = Source(keys.GLIDER_FIX, keys.GLIDER_HISTORY, schemas.GliderFix, "glider", "fixes")

PUBLIC = (keys.FUSION_SETS_KEY, keys.FUSION_QUERY_KEY, keys.ALL_CROWD_REGIONS)
"""What the swarm makes for outside clients: the sets, their query, the crowd's regions."""

_ROLES = (
    Role(
        "router",
        "the zenoh router the swarm's processes connect to",
        command="router",
        module="swarm.app.router",
        forwards_everything=True,
    ),
    Role(
        "world",
        "simulated reality: advance particles, publish the truth",
        command="world",
        module="robots.world",
        writes=(keys.WORLD_TRUTH_KEY,),
    ),
    Role(
        "observer",
        "aerial observer: particles in a field of view",
        command="observer",
        module="robots.observer",
        source=OBSERVATIONS,
        # --adaptive: the sets for the need, the others' claims, the planner's goals
        subscribes=(keys.FUSION_SETS_KEY, keys.ALL_OBSERVER_CLAIMS, keys.ALL_MISSION_STATUS),
    ),
    Role(
        "glider",
        "underwater glider carried by the flow: position and sampled flow velocity fixes",
        command="glider",
        module="robots.glider",
        source=GLIDER_FIXES,
    ),
    Role(
        "drifter",
        "surface drifter buoy carried by the flow: GPS position fixes",
        command="drifter",
        module="robots.drifter",
        source=Source.of(
            "drifter", "fix", schemas.GliderFix, "one drifter buoy's GPS position", "drifter fixes"
        ),
    ),
    Role(
        "boat",
        "surface vehicle in the flow with a MAVLink 2 autopilot",
        command="boat",
        module="robots.boat_node",
        denied=(("not its own inbound", keys.BOAT_MAVLINK_IN.pattern),),  # the planner's
    ),
    Role(
        "fusion",
        "fuse observations and glider fixes into coherent sets",
        command="fusion",
        module="estimator.services.fusion_cli",
        writes=(keys.FUSION_SETS_KEY,),
        serves=(keys.FUSION_QUERY_KEY,),
        fuses=True,
    ),
    Role(
        "crowd",
        "live crowd regions from observations, with forgetting",
        command="crowd-live",
        module="estimator.services.crowd_live_cli",
        subscribes=(keys.ALL_OBSERVATIONS,),
    ),
    Role(
        "planner",
        "plan, upload and follow boat missions from the coherent sets",
        command="planner",
        module="planner.node",
        writes=(keys.BOAT_MAVLINK_IN.wildcard(), keys.ALL_MISSION_STATUS),
        subscribes=(keys.FUSION_SETS_KEY, keys.FUSION_QUERY_KEY, keys.ALL_BOATS_OUT),
    ),
    Role(
        "monitor",
        "the launcher's read-only client (summary, evaluation)",
        subscribes=(f"{keys.ROOT}/**",),
    ),
    Role(
        "process",
        "a scenario's extra process that names no role of its own",
        subscribes=PUBLIC,
    ),
)

ROLES: dict[str, Role] = {role.name: role for role in _ROLES}


def role(name: str) -> Role:
    """The role called ``name``; KeyError naming the known ones."""
    try:
        return ROLES[name]
    except KeyError:
        raise KeyError(f"unknown role {name!r}; known: {', '.join(ROLES)}") from None


def sources() -> Iterator[Role]:
    """The roles whose messages the fusion fuses, in table order."""
    return (r for r in ROLES.values() if r.source is not None)


def reads(role: Role) -> tuple[str, ...]:
    """Key expressions the processes of ``role`` subscribe to or query beyond their own
    keys and the presence tokens: what its certificate may read. A sensor role's process
    (robots.sensors.serve_sensor) subscribes to the world's truth; the fusion to every
    sensor role's channel, and it asks their histories when it resumes."""
    if role.forwards_everything:
        return (f"{keys.ROOT}/**",)
    found = list(role.subscribes)
    if role.source is not None:
        found.append(keys.WORLD_TRUTH_KEY)
    if role.fuses:
        for sensor in sources():
            assert sensor.source is not None
            found += [sensor.source.channel.wildcard(), sensor.source.history.wildcard()]
    return tuple(dict.fromkeys(found))


def source_roles() -> tuple[str, ...]:
    return tuple(r.name for r in sources())


def command_roles() -> Iterator[Role]:
    """The roles that a ``swarm`` command runs, in table order."""
    return (r for r in ROLES.values() if r.command is not None)


def channels() -> tuple[keys.Channel, ...]:
    """Every key layout of the swarm: swarm.wire.keys.CHANNELS, then the channels of sensor
    roles declared with ``Source.of`` (those not in keys already)."""
    known = {c.pattern for c in keys.CHANNELS}
    extra = []
    for role in sources():
        assert role.source is not None
        for channel in (role.source.channel, role.source.history):
            if channel.pattern not in known:
                known.add(channel.pattern)
                extra.append(channel)
    return (*keys.CHANNELS, *extra)


def key_table_markdown() -> str:
    """The README's table of keys (every channel, with the sensor roles' own)."""
    return keys.key_table_markdown(channels())
