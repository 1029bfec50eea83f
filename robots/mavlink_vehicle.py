"""The boat's autopilot as MAVLink sees it: a state machine from messages to messages.

Nothing here touches a socket or zenoh: ``MavlinkVehicle.handle(msg, now, link)`` takes one
decoded pymavlink message and returns what to send back, ``poll(now)`` runs the protocol's
timers, and ``update(now, state)`` runs the mission on the boat's state and returns the
motor command plus the periodic telemetry. The process (robots.boat_node) only moves bytes.
Each reply is an ``Outbound(message, link)``: ``link`` is the opaque name of the link the
request came in on (replies go back there), None for telemetry sent on every link.

The mission protocol (vehicle side, https://mavlink.io/en/services/mission.html):

- Upload: MISSION_COUNT -> MISSION_REQUEST_INT for each seq -> MISSION_ITEM_INT (or the
  older MISSION_ITEM) -> MISSION_ACK. An item not answered within ``item_timeout`` is
  requested again, up to ``max_retries`` times, then the upload is cancelled
  (MAV_MISSION_OPERATION_CANCELLED); so is one that heard no item for
  (``max_retries`` + 1) x ``item_timeout`` s. The defaults (1 s, 15) wait as long as the
  ground side's (planner.ground: 1 s, 15 re-sends), so on a lossy link the vehicle does
  not give up an upload the ground station would still have finished. Items come in
  order: an item with another seq than the one requested is refused (not stored) and the
  requested one asked for again. The new mission replaces the old one only once complete
  and valid: a cancelled, timed-out or refused upload leaves the old mission running,
  never a half-written one. If the final ACK is lost and the ground station sends the
  last item again (within ``ack_memory``), the ACK is sent again. A second
  ground station's MISSION_COUNT during an upload is denied (MAV_MISSION_DENIED); the same
  one's restarts the upload. MISSION_COUNT 0 clears the mission.
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT (or
  MISSION_REQUEST) -> MISSION_ITEM_INT (or MISSION_ITEM), from a snapshot taken at the list
  request. No final ACK is awaited (MAVProxy sends none); a request out of range gets
  MISSION_ACK MAV_MISSION_INVALID_SEQUENCE.
- MISSION_CLEAR_ALL -> MISSION_ACK; MISSION_SET_CURRENT -> MISSION_CURRENT (an invalid seq
  gets a STATUSTEXT and the unchanged MISSION_CURRENT); COMMAND_LONG
  MAV_CMD_DO_SET_MISSION_CURRENT and MAV_CMD_MISSION_START -> COMMAND_ACK (other commands:
  MAV_RESULT_UNSUPPORTED). Only the mission type MISSION is kept: fence and rally uploads are
  refused (MAV_MISSION_UNSUPPORTED), their downloads are empty.
- Signing: with ``VehicleConfig.signing_key`` only MAVLink 2 frames signed with that key
  are obeyed; unsigned, wrongly signed, replayed and stale frames are counted in
  ``rejections`` by reason and ignored (swarm.wire.signing.Verifier, which checks the
  signature before the timestamp). The process signs what the vehicle sends.
- Telemetry: HEARTBEAT at 1 Hz (MAV_TYPE_SURFACE_BOAT, MAV_AUTOPILOT_GENERIC, component
  1), HOME_POSITION with it, MISSION_CURRENT at 1 Hz and on every change,
  MISSION_ITEM_REACHED, LOCAL_POSITION_NED and GLOBAL_POSITION_INT at 4 Hz.

Coordinates. The tank's x runs east and y north, from a geodetic origin (``GeoOrigin``,
flat-earth: ample over a few km) at the tank's (0, 0) corner; local NED is then x = north
= tank y, y = east = tank x. Mission items in the global frames (0, 3, 5, 6, 10, 11:
lat/lon) and MAV_FRAME_LOCAL_NED (1: metres, x 1e4 in MISSION_ITEM_INT) are accepted;
DO_ commands may use MAV_FRAME_MISSION (2).

What the boat does with each item (``MissionRunner``; a "drift" is motors off):

- MAV_CMD_NAV_WAYPOINT (16): drive to x/y until within param2 m (0: the configured
  acceptance radius, 0.15 m), then keep steering at it for param1 s (hold).
- MAV_CMD_NAV_LOITER_TIME (19): drive to x/y (within param3 m when > 0, else the acceptance
  radius), then DRIFT with the motors off for param1 s. This is how a mission expresses the
  planner's drift legs; latitude and longitude both 0 in a global frame mean "drift from
  where you are" (ArduPilot's convention for "here").
- MAV_CMD_NAV_LOITER_UNLIM (17): drive there, then drift for ever (the mission stays there).
- MAV_CMD_DO_CHANGE_SPEED (178): param2 m/s becomes the cruise speed (-1 or 0: back to the
  default); no motion.
- Anything else is stored, downloaded and skipped when run (logged once per item).
  An item with autocontinue 0 is held (waypoint) or drifted (loiter) until MISSION_SET_CURRENT.
After the last item the motors are off and MISSION_CURRENT says MISSION_STATE_COMPLETE.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

from robots import boat
from robots.boat import BoatLimits, BoatState, Command, Pursuit
from swarm.wire.mavlink import (
    GLOBAL_FRAMES,
    LOCAL_FRAMES,
    MISSION_FRAME,
    Message,
    MissionItem,
    enum_name,
    mavlink,
)
from swarm.wire.rejects import RejectCounter
from swarm.wire.signing import SigningKey, Verifier

log = logging.getLogger(__name__)

EARTH_RADIUS = 6_378_137.0
"""WGS84 equatorial radius (m), for the flat-earth map around the origin."""

DEFAULT_ORIGIN = (39.9522, -75.1932)
"""Where the tank is drawn when no origin is configured (Philadelphia; any point will do)."""

MISSION = mavlink.MAV_MISSION_TYPE_MISSION
ALL_TYPES = mavlink.MAV_MISSION_TYPE_ALL

NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_UNLIM = mavlink.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
POSITION_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME})


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic point (degrees, metres) of the tank's (0, 0) corner."""

    lat: float = DEFAULT_ORIGIN[0]
    lon: float = DEFAULT_ORIGIN[1]
    alt: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat) and -89.0 <= self.lat <= 89.0):
            raise ValueError(f"origin latitude must be within [-89, 89] degrees, got {self.lat}")
        if not (math.isfinite(self.lon) and -180.0 <= self.lon <= 180.0):
            raise ValueError(f"origin longitude must be within [-180, 180] degrees, got {self.lon}")
        if not math.isfinite(self.alt):
            raise ValueError(f"origin altitude must be finite, got {self.alt}")

    def to_global(self, east: float, north: float) -> tuple[float, float]:
        """(lat, lon) in degrees of a point ``east``, ``north`` metres from the origin."""
        lat = self.lat + math.degrees(north / EARTH_RADIUS)
        lon = self.lon + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(self.lat))))
        return lat, lon

    def to_local(self, lat: float, lon: float) -> tuple[float, float]:
        """(east, north) in metres from the origin of a point at ``lat``, ``lon`` degrees."""
        north = math.radians(lat - self.lat) * EARTH_RADIUS
        east = math.radians(lon - self.lon) * EARTH_RADIUS * math.cos(math.radians(self.lat))
        return east, north


@dataclass(frozen=True)
class Outbound:
    """A message to send: on ``link`` (the one a request came in on), or on every link."""

    message: Message
    link: Hashable | None = None


@dataclass(frozen=True)
class VehicleConfig:
    """Identity, geometry and protocol timing of the vehicle."""

    system_id: int = 1
    component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    acceptance_radius: float = boat.ACCEPTANCE_RADIUS
    cruise_speed: float = boat.MAX_SPEED
    limits: BoatLimits = field(default_factory=BoatLimits)
    gains: Pursuit = field(default_factory=Pursuit)
    item_timeout: float = 1.0
    """Seconds before an upload item is requested again."""
    max_retries: int = 15
    """Re-requests of one item before the upload is given up."""
    max_items: int = 1000
    heartbeat_period: float = 1.0
    mission_current_period: float = 1.0
    position_period: float = 0.25
    ack_memory: float = 60.0
    """Seconds after an upload during which a repeat of its last item gets the ACK again
    (longer than the ground side's whole budget for that ACK: 16 tries of 1 s)."""
    download_memory: float = 60.0
    signing_key: SigningKey | None = field(default=None, repr=False)
    """With a key, only MAVLink 2 frames signed with it are obeyed (swarm.wire.signing);
    None (the default) accepts every frame, as before."""

    def __post_init__(self) -> None:
        for name in ("system_id", "component_id"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
                raise ValueError(f"{name} must be an integer in [1, 255], got {value!r}")
        for name in (
            "acceptance_radius",
            "cruise_speed",
            "item_timeout",
            "heartbeat_period",
            "mission_current_period",
            "position_period",
            "ack_memory",
            "download_memory",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"max_retries must be a non-negative integer, got {self.max_retries}")
        if not isinstance(self.max_items, int) or not 1 <= self.max_items <= 65535:
            raise ValueError(f"max_items must be an integer in [1, 65535], got {self.max_items}")
        if self.signing_key is not None and not isinstance(self.signing_key, SigningKey):
            raise TypeError(f"signing_key must be a SigningKey, got {self.signing_key!r}")


# --------------------------------------------------------------------------------------
# Running a mission.


class Phase(enum.Enum):
    EMPTY = "no mission"
    GOING = "going"
    HOLDING = "holding"
    DRIFTING = "drifting"
    COMPLETE = "complete"


def item_target(item: MissionItem, origin: GeoOrigin) -> tuple[float, float] | None:
    """The tank position (x east, y north) an item points at; None for "here" / no position."""
    if item.frame in GLOBAL_FRAMES:
        if item.x == 0.0 and item.y == 0.0:
            return None
        return origin.to_local(item.x, item.y)
    if item.frame in LOCAL_FRAMES:
        return (item.y, item.x)  # NED: x north, y east
    return None


def check_item(item: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED, or the MAV_MISSION_RESULT refusing ``item`` at upload."""
    if item.command in POSITION_COMMANDS:
        if item.frame not in GLOBAL_FRAMES | LOCAL_FRAMES:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    elif item.frame not in GLOBAL_FRAMES | LOCAL_FRAMES | {MISSION_FRAME}:
        return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    if item.frame in GLOBAL_FRAMES:
        if not (math.isfinite(item.x) and -90.0 <= item.x <= 90.0):
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not (math.isfinite(item.y) and -180.0 <= item.y <= 180.0):
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    elif item.frame in LOCAL_FRAMES:
        if not math.isfinite(item.x):
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not math.isfinite(item.y):
            return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME):
        if math.isfinite(item.params[0]) and item.params[0] < 0:
            return mavlink.MAV_MISSION_INVALID_PARAM1
    return mavlink.MAV_MISSION_ACCEPTED


class MissionRunner:
    """Drives the boat through a mission: ``update(state)`` -> (command, reached seqs).

    Times are the boat's simulated clock (``state.t``). ``current`` is the item being run.
    """

    def __init__(self, config: VehicleConfig):
        self.config = config
        self.mission: tuple[MissionItem, ...] = ()
        self.current = 0
        self.phase = Phase.EMPTY
        self.cruise_speed = config.cruise_speed
        self._since: float | None = None  # when the hold or drift began
        self._leg_start: tuple[float, float] | None = None
        self._skipped_logged: set[int] = set()

    @property
    def mission_state(self) -> int:
        if self.phase is Phase.EMPTY:
            return mavlink.MISSION_STATE_NO_MISSION
        if self.phase is Phase.COMPLETE:
            return mavlink.MISSION_STATE_COMPLETE
        return mavlink.MISSION_STATE_ACTIVE

    @property
    def motors_on(self) -> bool:
        return self.phase in (Phase.GOING, Phase.HOLDING)

    def load(self, mission: Sequence[MissionItem]) -> None:
        """Run ``mission`` from its first item (an empty one stops the boat)."""
        self.mission = tuple(mission)
        self.cruise_speed = self.config.cruise_speed
        self._skipped_logged.clear()
        self.jump(0)

    def jump(self, seq: int) -> None:
        """Run item ``seq`` now (0 <= seq < len(mission))."""
        if not self.mission:
            self.current, self.phase = 0, Phase.EMPTY
            return
        if not 0 <= seq < len(self.mission):
            raise ValueError(f"seq {seq} is outside the mission (0..{len(self.mission) - 1})")
        self.current, self.phase = seq, Phase.GOING
        self._since, self._leg_start = None, None

    def _advance(self, state: BoatState) -> None:
        if self.current + 1 >= len(self.mission):
            self.phase = Phase.COMPLETE
            return
        self.current += 1
        self.phase = Phase.GOING
        self._since, self._leg_start = None, state.position

    def _radius(self, item: MissionItem) -> float:
        index = 2 if item.command == NAV_LOITER_TIME else 1
        value = item.params[index]
        if math.isfinite(value) and value > 0:
            return value
        return self.config.acceptance_radius

    def _steer(self, state: BoatState, target: tuple[float, float]) -> Command:
        return boat.pursue(
            state,
            target,
            previous=self._leg_start,
            speed=self.cruise_speed,
            limits=self.config.limits,
            gains=self.config.gains,
        )

    def update(self, state: BoatState) -> tuple[Command, list[int]]:
        """The command for now, and the seqs of the items reached since the last call."""
        reached: list[int] = []
        # Instant items (speed changes, skipped ones) fall through to the next item at once;
        # one pass per item at most.
        for _ in range(len(self.mission) + 1):
            if self.phase in (Phase.EMPTY, Phase.COMPLETE):
                return boat.DRIFT, reached
            item = self.mission[self.current]
            if self._leg_start is None:
                self._leg_start = state.position
            command = self._run_item(item, state, reached)
            if command is not None:
                return command, reached
        return boat.DRIFT, reached

    def _run_item(self, item: MissionItem, state: BoatState, reached: list[int]) -> Command | None:
        """The command for ``item``, or None when it is done and the next one runs."""
        if item.command == DO_CHANGE_SPEED:
            speed = item.params[1]
            self.cruise_speed = (
                min(speed, self.config.limits.max_speed)
                if math.isfinite(speed) and speed > 0
                else self.config.cruise_speed
            )
            self._advance(state)
            return None
        if item.command not in POSITION_COMMANDS:
            if item.seq not in self._skipped_logged:
                self._skipped_logged.add(item.seq)
                log.warning(
                    "mission item %d: command %d is not supported, skipped", item.seq, item.command
                )
            self._advance(state)
            return None
        target = item_target(item, self.config.origin)
        if self.phase is Phase.GOING:
            if target is not None and boat.distance(state, target) > self._radius(item):
                return self._steer(state, target)
            reached.append(item.seq)
            self._since = state.t
            self.phase = Phase.HOLDING if item.command == NAV_WAYPOINT else Phase.DRIFTING
        elapsed = state.t - (self._since if self._since is not None else state.t)
        if self.phase is Phase.HOLDING:
            hold = item.params[0] if math.isfinite(item.params[0]) else 0.0
            if elapsed >= hold and item.autocontinue:
                self._advance(state)
                return None
            return self._steer(state, target) if target is not None else boat.DRIFT
        # Drifting: a loiter.
        duration = math.inf if item.command == NAV_LOITER_UNLIM else item.params[0]
        if not math.isfinite(duration) and item.command != NAV_LOITER_UNLIM:
            duration = 0.0
        if elapsed >= duration and item.autocontinue:
            self._advance(state)
            return None
        return boat.DRIFT


# --------------------------------------------------------------------------------------
# The protocol.


@dataclass
class _Upload:
    partner: tuple[int, int]
    link: Hashable | None
    count: int
    started: float
    deadline: float
    items: list[MissionItem] = field(default_factory=list)
    retries: int = 0
    heard: float = -math.inf  # the last item (new or repeated) from the partner

    def __post_init__(self) -> None:
        self.heard = max(self.heard, self.started)


@dataclass
class _Snapshot:
    mission: tuple[MissionItem, ...]
    taken: float


class _Every:
    """Due once per ``period`` s of ``now``; missed periods are skipped, not bunched."""

    def __init__(self, period: float):
        self.period = period
        self.next: float | None = None

    def due(self, now: float) -> bool:
        if self.next is None or now >= self.next:
            if self.next is None or now - self.next > self.period:
                self.next = now + self.period
            else:
                self.next += self.period
            return True
        return False


class MavlinkVehicle:
    """The vehicle side of MAVLink for one boat (see the module docstring).

    ``now`` is any monotonic clock in seconds (the node passes time.monotonic()); the
    mission itself runs on the boat's simulated time (``BoatState.t``).
    """

    def __init__(self, config: VehicleConfig | None = None, *, boot_time: float = 0.0):
        self.config = config if config is not None else VehicleConfig()
        self.boot_time = boot_time
        self.runner = MissionRunner(self.config)
        self.rejections = RejectCounter(log, "rejected MAVLink message")
        self.uploads_completed = 0
        self._upload: _Upload | None = None
        self._completed: tuple[tuple[int, int], int, float] | None = None  # partner, count, t
        self._snapshots: dict[tuple[int, int], _Snapshot] = {}
        self._heartbeat = _Every(self.config.heartbeat_period)
        self._mission_current = _Every(self.config.mission_current_period)
        self._position = _Every(self.config.position_period)
        self._announce_current = False
        self.verifier: Verifier | None = None
        if self.config.signing_key is not None:
            self.verifier = Verifier(self.config.signing_key)

    # ----------------------------------------------------------------------------------
    # State.

    @property
    def mission(self) -> tuple[MissionItem, ...]:
        """The mission held and run (never a partial upload)."""
        return self.runner.mission

    @property
    def current(self) -> int:
        return self.runner.current

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    # ----------------------------------------------------------------------------------
    # Incoming.

    def handle(self, msg: Message, now: float, link: Hashable | None = None) -> list[Outbound]:
        """React to one decoded message that came in on ``link``.

        With a signing key, a message whose frame is not signed with it (or is a replay) is
        counted in ``rejections`` under the reason (swarm.wire.signing.REASONS) and ignored.
        """
        kind = msg.get_type()
        if self.verifier is not None:
            try:
                reason = self.verifier.check(msg)
            except Exception as exc:  # a message without its frame: it cannot be checked
                reason = f"unverifiable ({exc.__class__.__name__})"
            if reason is not None:
                self.rejections.reject(
                    reason, f"{kind} from {msg.get_srcSystem()}/{msg.get_srcComponent()}"
                )
                return []
        handler = self._HANDLERS.get(kind)
        if handler is None:
            return []
        if not self._for_me(msg):
            return []
        try:
            return handler(self, msg, now, link)
        except Exception as exc:  # a message no check foresaw must not stop the boat
            log.debug("handling %s failed", kind, exc_info=True)
            self.rejections.reject("error", f"{kind}: {exc!r}")
            return []

    def _for_me(self, msg: Message) -> bool:
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return system in (0, self.config.system_id) and component in (
            0,
            self.config.component_id,
        )

    @staticmethod
    def _partner(msg: Message) -> tuple[int, int]:
        return (msg.get_srcSystem(), msg.get_srcComponent())

    def _ack(
        self, partner: tuple[int, int], link: Hashable | None, result: int, mission_type: int
    ) -> Outbound:
        return Outbound(
            mavlink.MAVLink_mission_ack_message(partner[0], partner[1], result, mission_type),
            link,
        )

    def _request(self, upload: _Upload) -> Outbound:
        seq = len(upload.items)
        return Outbound(
            mavlink.MAVLink_mission_request_int_message(
                upload.partner[0], upload.partner[1], seq, MISSION
            ),
            upload.link,
        )

    def _on_count(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type != MISSION:
            self.rejections.reject("mission type", f"upload of mission type {mission_type}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if self._upload is not None and self._upload.partner != partner:
            self.rejections.reject(
                "busy", f"upload from {partner} during one from {self._upload.partner}"
            )
            return [self._ack(partner, link, mavlink.MAV_MISSION_DENIED, MISSION)]
        if self._upload is not None:
            log.info("upload restarted by %s with %d items", partner, msg.count)
        self._upload = None
        if msg.count > self.config.max_items:
            self.rejections.reject("no space", f"{msg.count} items > {self.config.max_items}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_NO_SPACE, MISSION)]
        if msg.count == 0:
            self._commit((), partner, now)
            return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]
        self._upload = _Upload(partner, link, msg.count, now, now + self.config.item_timeout)
        log.info("upload of %d items from system %d started", msg.count, partner[0])
        return [self._request(self._upload)]

    def _on_item(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        if getattr(msg, "mission_type", MISSION) != MISSION:
            self.rejections.reject("mission type", f"item of mission type {msg.mission_type}")
            return []
        upload = self._upload
        if upload is None or upload.partner != partner:
            done = self._completed
            if (
                done is not None
                and done[0] == partner
                and msg.seq == done[1] - 1
                and now - done[2] <= self.config.ack_memory
            ):
                # Our final ACK was lost and the ground station sent its last item again.
                return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]
            self.rejections.reject("unexpected item", f"item {msg.seq} outside an upload")
            return []
        expected = len(upload.items)
        if msg.seq != expected:
            why = "repeated item" if msg.seq < expected else "out-of-sequence item"
            self.rejections.reject(why, f"item {msg.seq} while expecting {expected}")
            upload.deadline = now + self.config.item_timeout
            upload.heard = now
            return [self._request(upload)]
        try:
            item = MissionItem.from_message(msg)
        except ValueError as exc:
            result = mavlink.MAV_MISSION_INVALID
            reason = str(exc)
        else:
            result = check_item(item)
            reason = mavlink_result_name(result)
        if result != mavlink.MAV_MISSION_ACCEPTED:
            self.rejections.reject("invalid item", f"item {msg.seq}: {reason}")
            self._upload = None
            log.warning(
                "upload from system %d refused at item %d (%s); the old mission stays",
                partner[0],
                msg.seq,
                reason,
            )
            return [self._ack(partner, link, result, MISSION)]
        upload.items.append(item)
        upload.retries = 0
        upload.deadline = now + self.config.item_timeout
        upload.heard = now
        if len(upload.items) < upload.count:
            return [self._request(upload)]
        self._upload = None
        self._commit(tuple(upload.items), partner, now)
        log.info(
            "mission of %d items uploaded by system %d in %.2f s",
            upload.count,
            partner[0],
            now - upload.started,
        )
        return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, MISSION)]

    def _commit(self, items: tuple[MissionItem, ...], partner: tuple[int, int], now: float) -> None:
        self.runner.load(items)
        self._completed = (partner, len(items), now)
        self.uploads_completed += 1
        self._announce_current = True

    def _on_request_list(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        count = 0
        if mission_type == MISSION:
            self._snapshots[partner] = _Snapshot(self.mission, now)
            count = len(self.mission)
        self._forget_snapshots(now)
        return [
            Outbound(
                mavlink.MAVLink_mission_count_message(partner[0], partner[1], count, mission_type),
                link,
            )
        ]

    def _forget_snapshots(self, now: float) -> None:
        for partner, snapshot in list(self._snapshots.items()):
            if now - snapshot.taken > self.config.download_memory:
                del self._snapshots[partner]

    def _on_request(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type != MISSION:
            self.rejections.reject("mission type", f"request of mission type {mission_type}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        snapshot = self._snapshots.get(partner)
        mission = snapshot.mission if snapshot is not None else self.mission
        if not 0 <= msg.seq < len(mission):
            self.rejections.reject("bad request", f"item {msg.seq} of {len(mission)}")
            return [self._ack(partner, link, mavlink.MAV_MISSION_INVALID_SEQUENCE, MISSION)]
        item = mission[msg.seq]
        if msg.get_type() == "MISSION_REQUEST_INT":
            reply = item.to_message_int(partner[0], partner[1])
        else:
            reply = item.to_message_float(partner[0], partner[1])
        return [Outbound(reply, link)]

    def _on_ack(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        upload = self._upload
        if upload is not None and upload.partner == partner:
            log.warning(
                "upload cancelled by system %d (%s); the old mission stays",
                partner[0],
                mavlink_result_name(msg.type),
            )
            self._upload = None
        else:
            self._snapshots.pop(partner, None)  # the end of a download
        return []

    def _on_clear_all(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        mission_type = getattr(msg, "mission_type", MISSION)
        if mission_type in (MISSION, ALL_TYPES):
            if self._upload is not None:
                log.info(
                    "upload from system %d abandoned: mission cleared", self._upload.partner[0]
                )
                self._upload = None
            self.runner.load(())
            self._completed = None
            self._announce_current = True
            log.info("mission cleared by system %d", partner[0])
        return [self._ack(partner, link, mavlink.MAV_MISSION_ACCEPTED, mission_type)]

    def _set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.mission):
            return False
        self.runner.jump(seq)
        self._announce_current = True
        log.info("current mission item set to %d", seq)
        return True

    def _on_set_current(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        if self._set_current(msg.seq):
            return [Outbound(self._mission_current_message(), None)]
        self.rejections.reject("bad set current", f"seq {msg.seq} of {len(self.mission)}")
        text = f"set current {msg.seq}: mission has {len(self.mission)} items"
        return [
            Outbound(
                mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_ERROR, text.encode()),
                link,
            ),
            Outbound(self._mission_current_message(), link),
        ]

    def _on_command(self, msg: Message, now: float, link: Hashable | None) -> list[Outbound]:
        partner = self._partner(msg)
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if msg.command in (mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, mavlink.MAV_CMD_MISSION_START):
            seq = msg.param1
            if msg.command == mavlink.MAV_CMD_MISSION_START and not seq:
                seq = 0
            ok = math.isfinite(seq) and seq == int(seq) and self._set_current(int(seq))
            result = mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED
        ack = mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, partner[0], partner[1])
        return [Outbound(ack, link)]

    _HANDLERS: ClassVar[dict[str, Callable[..., list[Outbound]]]] = {
        "MISSION_COUNT": _on_count,
        "MISSION_ITEM_INT": _on_item,
        "MISSION_ITEM": _on_item,
        "MISSION_REQUEST_LIST": _on_request_list,
        "MISSION_REQUEST_INT": _on_request,
        "MISSION_REQUEST": _on_request,
        "MISSION_ACK": _on_ack,
        "MISSION_CLEAR_ALL": _on_clear_all,
        "MISSION_SET_CURRENT": _on_set_current,
        "COMMAND_LONG": _on_command,
    }

    # ----------------------------------------------------------------------------------
    # Timers.

    def poll(self, now: float) -> list[Outbound]:
        """Re-request an unanswered upload item, or give the upload up: after max_retries
        re-requests, or after (max_retries + 1) * item_timeout s without any item from the
        ground station (however few times ``poll`` ran meanwhile, e.g. after a stall)."""
        upload = self._upload
        if upload is None:
            return []
        patience = (self.config.max_retries + 1) * self.config.item_timeout
        silent_too_long = now - upload.heard >= patience
        if now < upload.deadline and not silent_too_long:
            return []
        seq = len(upload.items)
        if upload.retries >= self.config.max_retries or silent_too_long:
            self._upload = None
            self.rejections.reject(
                "upload timeout",
                f"no item {seq} from system {upload.partner[0]} after "
                f"{upload.retries + 1} requests and {now - upload.heard:.1f} s",
            )
            log.warning(
                "upload from system %d given up at item %d of %d; the old mission stays",
                upload.partner[0],
                seq,
                upload.count,
            )
            return [
                self._ack(
                    upload.partner, upload.link, mavlink.MAV_MISSION_OPERATION_CANCELLED, MISSION
                )
            ]
        upload.retries += 1
        upload.deadline = now + self.config.item_timeout
        log.debug("re-requesting item %d (retry %d)", seq, upload.retries)
        return [self._request(upload)]

    # ----------------------------------------------------------------------------------
    # Running and reporting.

    def time_boot_ms(self, now: float) -> int:
        """MAVLink's time_boot_ms at monotonic time ``now`` (wraps at 2^32)."""
        return max(0, int((now - self.boot_time) * 1000)) & 0xFFFFFFFF

    def _mission_current_message(self) -> Message:
        return mavlink.MAVLink_mission_current_message(
            self.runner.current, len(self.mission), self.runner.mission_state, 0
        )

    def heartbeat(self) -> Message:
        running = self.runner.motors_on
        base_mode = mavlink.MAV_MODE_FLAG_AUTO_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if running else 0
        )
        status = mavlink.MAV_STATE_ACTIVE if running else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_GENERIC, base_mode, 0, status, 3
        )

    def home_position(self) -> Message:
        origin = self.config.origin
        return mavlink.MAVLink_home_position_message(
            round(origin.lat * 1e7),
            round(origin.lon * 1e7),
            round(origin.alt * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def positions(self, now: float, state: BoatState) -> list[Message]:
        """LOCAL_POSITION_NED and GLOBAL_POSITION_INT of ``state``."""
        ms = self.time_boot_ms(now)
        origin = self.config.origin
        lat, lon = origin.to_global(state.x, state.y)
        yaw = math.degrees(math.pi / 2 - state.heading) % 360.0  # compass: clockwise from north
        hdg = round(yaw * 100) % 36000

        def cm(v: float) -> int:
            return max(-32768, min(32767, round(v * 100)))

        return [
            mavlink.MAVLink_local_position_ned_message(
                ms, state.y, state.x, 0.0, state.vy, state.vx, 0.0
            ),
            mavlink.MAVLink_global_position_int_message(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                round(origin.alt * 1000),
                0,
                cm(state.vy),
                cm(state.vx),
                0,
                hdg,
            ),
        ]

    def update(self, now: float, state: BoatState) -> tuple[Command, list[Outbound]]:
        """Run the mission on ``state``: the motor command, and the telemetry due now."""
        before = self.runner.current, self.runner.phase
        command, reached = self.runner.update(state)
        out = [Outbound(mavlink.MAVLink_mission_item_reached_message(seq), None) for seq in reached]
        for seq in reached:
            log.info("mission item %d reached at (%.2f, %.2f)", seq, state.x, state.y)
        completed = self.runner.phase is Phase.COMPLETE and before[1] is not Phase.COMPLETE
        changed = completed or self.runner.current != before[0]
        if completed:
            log.info("mission complete: motors off")
        if self._heartbeat.due(now):
            out.append(Outbound(self.heartbeat(), None))
            out.append(Outbound(self.home_position(), None))
        if self._mission_current.due(now) or changed or self._announce_current:
            self._announce_current = False
            out.append(Outbound(self._mission_current_message(), None))
        if self._position.due(now):
            out.extend(Outbound(m, None) for m in self.positions(now, state))
        return command, out


def mavlink_result_name(result: int) -> str:
    """``MAV_MISSION_ACCEPTED`` for 0."""
    return enum_name("MAV_MISSION_RESULT", result)
