"""What the boat does with each mission item: the mission executor of its autopilot.

``MissionRunner.update(state)`` turns the mission and the boat's state into a motor command
and the seqs of the items reached; ``check_item`` says whether the boat can run an item,
``item_target`` where in the tank it points (``GeoOrigin`` maps latitude and longitude to
the tank's metres). No transport and no zenoh: robots.mavlink_vehicle runs it behind the
MAVLink mission protocol, swarm.app.navigate in simulation. What each item does, and the
coordinates: docs/vehicle.md.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

from robots import boat
from robots.boat import BoatLimits, BoatState, Command, Pursuit
from swarm.wire.mavlink import GLOBAL_FRAMES, LOCAL_FRAMES, MISSION_FRAME, MissionItem, mavlink

log = logging.getLogger(__name__)

EARTH_RADIUS = 6_378_137.0
"""WGS84 equatorial radius (m), for the flat-earth map around the origin."""

DEFAULT_ORIGIN = (39.9522, -75.1932)
"""Where the tank is drawn when no origin is configured (Philadelphia; any point will do)."""

NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_UNLIM = mavlink.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
POSITION_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME})
SUPPORTED_COMMANDS = POSITION_COMMANDS | {DO_CHANGE_SPEED}
"""What the boat runs; any other command is refused at upload (MAV_MISSION_UNSUPPORTED): a
mission the boat accepts is one it flies."""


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


@dataclass(frozen=True, kw_only=True)
class RunnerConfig:
    """How the boat runs a mission: where the tank is on earth, and how it drives."""

    origin: GeoOrigin = field(default_factory=GeoOrigin)
    acceptance_radius: float = boat.ACCEPTANCE_RADIUS
    """Waypoint radius (m) when an item gives none."""
    cruise_speed: float = boat.MAX_SPEED
    limits: BoatLimits = field(default_factory=BoatLimits)
    gains: Pursuit = field(default_factory=Pursuit)

    POSITIVE_FIELDS: ClassVar[tuple[str, ...]] = ("acceptance_radius", "cruise_speed")
    """The fields that must be positive numbers (a subclass adds its own)."""

    def __post_init__(self) -> None:
        for name in self.POSITIVE_FIELDS:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")


class Phase(enum.Enum):
    """Where the runner is in the current item."""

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
    if item.command not in SUPPORTED_COMMANDS:
        return mavlink.MAV_MISSION_UNSUPPORTED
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
    unsendable = item.unsendable()  # a download must give back what was accepted
    if unsendable == "x":
        return mavlink.MAV_MISSION_INVALID_PARAM5_X
    if unsendable == "y":
        return mavlink.MAV_MISSION_INVALID_PARAM6_Y
    if item.command in (NAV_WAYPOINT, NAV_LOITER_TIME):
        if not math.isnan(item.params[0]) and item.params[0] < 0:
            return mavlink.MAV_MISSION_INVALID_PARAM1
    return mavlink.MAV_MISSION_ACCEPTED


def hold_time(value: float) -> float:
    """Seconds of a hold or loiter param1: NaN is MAVLink's "unset" (no hold); +inf is a
    time like any other (the spec's only bound is >= 0), so it lasts for ever."""
    return 0.0 if math.isnan(value) else value


class MissionRunner:
    """Drives the boat through a mission: ``update(state)`` -> (command, reached seqs).

    Times are the boat's simulated clock (``state.t``). ``current`` is the item being run.
    """

    def __init__(self, config: RunnerConfig):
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
            if elapsed >= hold_time(item.params[0]) and item.autocontinue:
                self._advance(state)
                return None
            return self._steer(state, target) if target is not None else boat.DRIFT
        # Drifting: a loiter.
        duration = math.inf if item.command == NAV_LOITER_UNLIM else hold_time(item.params[0])
        if elapsed >= duration and item.autocontinue:
            self._advance(state)
            return None
        return boat.DRIFT
