"""Following one boat's mission from its MAVLink telemetry: the planner's pure core.

``TelemetryReader`` folds a boat's messages (positions, mission progress and its energy
accounting) into its latest ``Telemetry``. ``MissionSupervisor`` judges the mission as it
is flown, the way swarm.app.navigate.execute does in simulation: reached, failed, or time
to end a drift (the planner then sends MISSION_SET_CURRENT). Which message feeds what, and
the rules: docs/ground.md.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.strategy import EscapeRule, mission_positions
from robots import boat
from robots.boat import BoatState
from swarm.wire.mavlink import Message, MissionItem, mavlink
from swarm.wire.schemas import MissionStatus

__all__ = ["MissionSupervisor", "Telemetry", "TelemetryReader"]

NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME


@dataclass(frozen=True)
class Telemetry:
    """A boat's latest report: simulated time ``t`` (s), position and ground velocity
    (tank frame, m and m/s), heading (rad, counter-clockwise from +x), its energy
    accounting, the mission's current item and state (None until heard), and the items
    reported reached since the mission was uploaded."""

    t: float
    x: float
    y: float
    vx: float
    vy: float
    heading: float
    effort: float
    motor_s: float
    current: int | None = None
    mission_state: int | None = None
    reached: frozenset[int] = frozenset()

    @property
    def position(self) -> tuple[float, float]:
        return (self.x, self.y)

    def boat_state(self) -> BoatState:
        return BoatState(self.x, self.y, self.heading, self.t, self.vx, self.vy)


class TelemetryReader:
    """Folds one boat's MAVLink messages into Telemetry (docs/ground.md)."""

    def __init__(self, system: int | None = None):
        self.system = system
        self.latest: Telemetry | None = None
        self.reached: set[int] = set()
        self._position: tuple[float, float, float, float] | None = None
        self._heading = 0.0
        self._named: dict[str, float] = {}
        self._current: int | None = None
        self._mission_state: int | None = None

    def forget_mission(self) -> None:
        """A new mission was uploaded: items reached so far belong to the old one."""
        self.reached.clear()

    def feed(self, msg: Message) -> Telemetry | None:
        """Take one message; a new Telemetry when it completed a report, else None."""
        if self.system is not None and msg.get_srcSystem() != self.system:
            return None
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            self._position = (msg.y, msg.x, msg.vy, msg.vx)
        elif kind == "GLOBAL_POSITION_INT" and msg.hdg != 65535:
            self._heading = boat.wrap_angle(math.pi / 2 - math.radians(msg.hdg / 100))
        elif kind == "MISSION_CURRENT":
            self._current, self._mission_state = int(msg.seq), int(msg.mission_state)
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.add(int(msg.seq))
        elif kind == "NAMED_VALUE_FLOAT":
            name = msg.name.rstrip("\x00") if isinstance(msg.name, str) else ""
            if math.isfinite(msg.value):
                self._named[name] = float(msg.value)
            if name == "sim_t" and self._position is not None:
                x, y, vx, vy = self._position
                self.latest = Telemetry(
                    t=self._named["sim_t"],
                    x=x,
                    y=y,
                    vx=vx,
                    vy=vy,
                    heading=self._heading,
                    effort=self._named.get("effort", 0.0),
                    motor_s=self._named.get("motor_s", 0.0),
                    current=self._current,
                    mission_state=self._mission_state,
                    reached=frozenset(self.reached),
                )
                return self.latest
        return None


class MissionSupervisor:
    """Judges one boat's mission from its telemetry (docs/ground.md)."""

    def __init__(
        self,
        boat_id: str,
        planner: str,
        goal: tuple[float, float],
        *,
        radius: float = 0.2,
        deadline: float = 300.0,
        escape: EscapeRule | None = None,
        track_spacing: float = 0.5,
        max_track: int = 4000,
    ):
        self.boat_id, self.planner, self.goal = boat_id, planner, goal
        self.radius, self.deadline, self.escape = radius, deadline, escape
        self.track_spacing, self.max_track = track_spacing, max_track
        self.mission: tuple[MissionItem, ...] = ()
        self.state = "waiting"
        self.detail = ""
        self.start: tuple[float, float] | None = None
        self.latest: Telemetry | None = None
        self._origin: Telemetry | None = None  # the first telemetry of the current boot
        self._carried = (0.0, 0.0, 0.0)  # time, effort, motor-on spent in earlier boots
        self._track: list[tuple[float, float]] = []
        self._track_t = -math.inf
        self._escape_sent_for: int | None = None

    # ------------------------------------------------------------------ inputs

    def begin(self, mission: Sequence[MissionItem], telemetry: Telemetry) -> None:
        """The mission was uploaded; ``telemetry`` is the boat as it starts it. Called
        again after a boat came back, the new mission continues the same account."""
        if self._origin is None:
            self._origin = telemetry
        self.mission = tuple(mission)
        self._escape_sent_for = None
        if self.start is None:
            self.start = telemetry.position
        self.state = "running"
        self.observe(telemetry)

    def _rebase_if_restarted(self, telemetry: Telemetry) -> None:
        """A boat whose clock or counters went back has restarted: what it had spent up
        to its last report is carried over, and counting starts again from ``telemetry``."""
        last = self.latest
        if last is not None and (
            telemetry.t < last.t
            or telemetry.effort < last.effort
            or telemetry.motor_s < last.motor_s
        ):
            self._carried = self._totals(last)
            self._origin = telemetry

    def lost(self, why: str) -> None:
        """The boat left the fleet (its presence is gone): wait for it to return."""
        if not self.final:
            self.state, self.detail = "lost", why

    def observe(self, telemetry: Telemetry) -> int | None:
        """Take one telemetry report; the item to jump to now (escape), or None."""
        if self._origin is not None:
            self._rebase_if_restarted(telemetry)
        self.latest = telemetry
        if telemetry.t - self._track_t >= self.track_spacing:
            self._track_t = telemetry.t
            self._track.append(telemetry.position)
            if len(self._track) > self.max_track:
                self._track = self._track[:1] + self._track[2::2]
        if self.state != "running":
            return None
        elapsed = self._totals(telemetry)[0]
        if math.dist(telemetry.position, self.goal) <= self.radius:
            self._finish("reached", f"within {self.radius:g} m of the goal")
        elif elapsed >= self.deadline:
            self._finish("failed", f"not at the goal after {self.deadline:g} s")
        elif telemetry.mission_state == mavlink.MISSION_STATE_COMPLETE and telemetry.current == (
            len(self.mission) - 1
        ):
            gap = math.dist(telemetry.position, self.goal)
            self._finish("failed", f"mission complete {gap:.2f} m from the goal")
        else:
            return self._escape_item(telemetry)
        return None

    def _escape_item(self, telemetry: Telemetry) -> int | None:
        current = telemetry.current
        if (
            self.escape is None
            or current is None
            or not 0 <= current < len(self.mission) - 1
            or self.mission[current].command != NAV_LOITER_TIME
            or current not in telemetry.reached
            or self._escape_sent_for == current
        ):
            return None
        if not self.escape.should_escape(telemetry.boat_state(), self.goal):
            return None
        self._escape_sent_for = current
        return current + 1

    def _finish(self, state: str, detail: str) -> None:
        self.state, self.detail = state, detail

    def _totals(self, telemetry: Telemetry) -> tuple[float, float, float]:
        origin = self._origin or telemetry
        return (
            self._carried[0] + telemetry.t - origin.t,
            self._carried[1] + telemetry.effort - origin.effort,
            self._carried[2] + telemetry.motor_s - origin.motor_s,
        )

    # ------------------------------------------------------------------ outputs

    @property
    def final(self) -> bool:
        return self.state in ("reached", "failed")

    def give_up(self, why: str) -> None:
        """End the mission as failed (the planner is stopping, or the boat never came)."""
        if not self.final:
            self._finish("failed", why)

    def status(self, stamp: float | None = None) -> MissionStatus:
        latest = self.latest
        time_s, effort, motor_s = self._totals(latest) if latest is not None else (0.0,) * 3
        waypoints = np.array(mission_positions(self.mission)).reshape(-1, 2)
        return MissionStatus(
            boat=self.boat_id,
            planner=self.planner,
            state=self.state,
            t=latest.t if latest is not None else 0.0,
            stamp=time.time() if stamp is None else stamp,
            start=self.start or (latest.position if latest else (0.0, 0.0)),
            goal=self.goal,
            waypoints=waypoints,
            track=np.array(self._track).reshape(-1, 2),
            time_s=time_s,
            effort=effort,
            motor_s=motor_s,
            detail=self.detail,
        )
