"""MAVLink 2 for the whole project: import pymavlink through this module, and only this one.

pymavlink picks its wire protocol when it is first imported: without the environment
variable ``MAVLINK20`` it speaks MAVLink 1 (no ``mission_type`` field, no signing), and
its UDP links switch dialect module on the fly when the first MAVLink 2 byte arrives,
which would change the message classes under running code. So this module sets
``MAVLINK20=1`` before importing pymavlink and re-selects the dialect if some other import
got there first. The dialect defaults to ``common`` (the mission protocol is all in it,
and it is smaller to import than pymavlink's default ``all``); an explicit
``MAVLINK_DIALECT`` in the environment is respected.

It also holds what the vehicle and the ground station share: ``MissionItem`` (one
mission item in natural units, with its conversion to and from MISSION_ITEM_INT and the
older MISSION_ITEM) and the frame sets. Signing is in swarm.wire.signing, byte links
(``Codec``, ``connect``) in swarm.wire.links.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

os.environ["MAVLINK20"] = "1"
os.environ.setdefault("MAVLINK_DIALECT", "common")

from pymavlink import mavutil  # only now: the environment above must be set first

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # imported elsewhere before us
    mavutil.set_dialect(os.environ["MAVLINK_DIALECT"])

__all__ = [
    "GLOBAL_FRAMES",
    "LOCAL_FRAMES",
    "MISSION_FRAME",
    "Message",
    "MissionItem",
    "mavlink",
    "mavutil",
]

if TYPE_CHECKING:  # the type checker reads the default dialect; at run time it is chosen
    from pymavlink.dialects.v20 import common as mavlink
    from pymavlink.dialects.v20.common import MAVLink_message as Message
else:
    mavlink = mavutil.mavlink
    """The dialect module (message classes and enums), MAVLink 2."""

    Message = mavlink.MAVLink_message

# Frames whose x/y are latitude/longitude (degrees; x 1e7 in MISSION_ITEM_INT). 3 is
# MAV_FRAME_GLOBAL_RELATIVE_ALT, 6 the deprecated GLOBAL_RELATIVE_ALT_INT that older
# ground stations still send; altitude means nothing to a surface boat.
GLOBAL_FRAMES = frozenset(
    {
        mavlink.MAV_FRAME_GLOBAL,  # 0
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,  # 3
        mavlink.MAV_FRAME_GLOBAL_INT,  # 5
        mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,  # 6
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,  # 10
        mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,  # 11
    }
)
# Frames whose x/y are metres north/east of the vehicle's local origin (x 1e4 in
# MISSION_ITEM_INT).
LOCAL_FRAMES = frozenset({mavlink.MAV_FRAME_LOCAL_NED})  # 1
# Items without a position (DO_ commands, delays): x/y are plain params 5 and 6.
MISSION_FRAME = mavlink.MAV_FRAME_MISSION  # 2

LATLON_SCALE = 1e7
LOCAL_SCALE = 1e4

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


def default_system_id(boat_id: str) -> int:
    """The MAVLink system id of a boat: its id if that is a number in 1..254, else 1."""
    try:
        number = int(boat_id)
    except ValueError:
        return 1
    return number if 1 <= number <= 254 else 1


def enum_name(enum: str, value: int) -> str:
    """``MAV_MISSION_ACCEPTED`` for (``"MAV_MISSION_RESULT"``, 0); the number if unknown."""
    entry = mavlink.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else f"{enum}({value})"


def addressed_to(msg: Message, system: int, component: int) -> bool:
    """Whether ``msg`` is for ``system``/``component``, by MAVLink's routing rule: a target
    of 0, or no target field at all (a broadcast message), means everyone."""
    return getattr(msg, "target_system", 0) in (0, system) and getattr(
        msg, "target_component", 0
    ) in (0, component)


def mission_result_name(result: int) -> str:
    """``MAV_MISSION_ACCEPTED`` for 0: a MISSION_ACK's result, for log lines and errors."""
    return enum_name("MAV_MISSION_RESULT", result)


def message_name(message_id: int) -> str:
    """``MISSION_COUNT`` for 44."""
    cls = mavlink.mavlink_map.get(message_id)
    return cls.msgname if cls is not None else f"message {message_id}"


def from_float32(value: float) -> float:
    """The shortest decimal that a float32 from the wire stands for, as a float.

    Params travel as float32: 0.15 arrives as 0.15000000596046448. Reading it back as
    0.15 keeps files written after a download the same as the files uploaded.
    """
    return float(str(np.float32(value)))


def _scale(frame: int) -> float:
    if frame in GLOBAL_FRAMES:
        return LATLON_SCALE
    if frame in LOCAL_FRAMES:
        return LOCAL_SCALE
    return 1.0


def _to_int32(value: float, scale: float, name: str) -> int:
    if not math.isfinite(value):
        # MISSION_ITEM_INT cannot carry NaN in x/y; 0 is what ground stations send.
        return 0
    scaled = round(value * scale)
    if not INT32_MIN <= scaled <= INT32_MAX:
        raise ValueError(f"{name} = {value} does not fit MISSION_ITEM_INT (x {scale:g})")
    return int(scaled)


@dataclass(frozen=True)
class MissionItem:
    """One mission item, in natural units: x/y are degrees in global frames, metres north
    and east of the origin in MAV_FRAME_LOCAL_NED, and plain params 5/6 otherwise.

    ``seq`` is the item's index in its mission. ``params`` are param1..param4 (NaN for
    "unset", as QGroundControl writes null).
    """

    seq: int
    frame: int
    command: int
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    current: bool = False
    autocontinue: bool = True

    def __post_init__(self) -> None:
        for name, value, low, high in (
            ("seq", self.seq, 0, 65535),
            ("frame", self.frame, 0, 255),
            ("command", self.command, 0, 65535),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        params = tuple(float(p) for p in self.params)
        if len(params) != 4:
            raise ValueError(f"params must be 4 numbers (param1..param4), got {len(params)}")
        object.__setattr__(self, "params", params)
        for name in ("x", "y", "z"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "current", bool(self.current))
        object.__setattr__(self, "autocontinue", bool(self.autocontinue))

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    @property
    def is_local(self) -> bool:
        return self.frame in LOCAL_FRAMES

    def with_seq(self, seq: int) -> MissionItem:
        return MissionItem(
            seq, self.frame, self.command, self.params, self.x, self.y, self.z,
            self.current, self.autocontinue,
        )  # fmt: skip

    def unsendable(self) -> str | None:
        """``"x"`` or ``"y"`` if that coordinate cannot travel back as MISSION_ITEM_INT
        (scaled, it overflows int32: local x = 3e38 m); None if the item can be sent."""
        scale = _scale(self.frame)
        for name in ("x", "y"):
            try:
                _to_int32(getattr(self, name), scale, name)
            except ValueError:
                return name
        return None

    def to_message_int(
        self, target_system: int = 0, target_component: int = 0
    ) -> mavlink.MAVLink_mission_item_int_message:
        """This item as MISSION_ITEM_INT (x/y scaled and rounded to integers)."""
        scale = _scale(self.frame)
        return mavlink.MAVLink_mission_item_int_message(
            target_system,
            target_component,
            self.seq,
            self.frame,
            self.command,
            int(self.current),
            int(self.autocontinue),
            *self.params,
            _to_int32(self.x, scale, "x"),
            _to_int32(self.y, scale, "y"),
            self.z,
            mavlink.MAV_MISSION_TYPE_MISSION,
        )

    def to_message_float(
        self, target_system: int = 0, target_component: int = 0
    ) -> mavlink.MAVLink_mission_item_message:
        """This item as the deprecated MISSION_ITEM (floats), for MISSION_REQUEST."""
        return mavlink.MAVLink_mission_item_message(
            target_system,
            target_component,
            self.seq,
            self.frame,
            self.command,
            int(self.current),
            int(self.autocontinue),
            *self.params,
            self.x,
            self.y,
            self.z,
            mavlink.MAV_MISSION_TYPE_MISSION,
        )

    @classmethod
    def from_message(cls, msg: Message) -> MissionItem:
        """From MISSION_ITEM_INT (x/y unscaled) or MISSION_ITEM; float32 fields are read
        as the shortest decimal they stand for (``from_float32``)."""
        if isinstance(msg, mavlink.MAVLink_mission_item_int_message):
            scale = _scale(msg.frame)
            x, y = msg.x / scale, msg.y / scale
        elif isinstance(msg, mavlink.MAVLink_mission_item_message):
            x, y = from_float32(msg.x), from_float32(msg.y)
        else:
            raise ValueError(f"not a mission item: {msg.get_type()}")
        p1, p2, p3, p4 = (from_float32(p) for p in (msg.param1, msg.param2, msg.param3, msg.param4))
        return cls(
            seq=msg.seq,
            frame=msg.frame,
            command=msg.command,
            params=(p1, p2, p3, p4),
            x=x,
            y=y,
            z=from_float32(msg.z),
            current=bool(msg.current),
            autocontinue=bool(msg.autocontinue),
        )

    def close_to(self, other: MissionItem, tolerance: float = 1.5e-7) -> bool:
        """Same item up to ``tolerance`` in x/y (degrees or metres) and 1e-6 elsewhere.

        Integer transport rounds x/y (MAVProxy truncates): 1e-7 degree, 1e-4 m.
        """
        if (self.seq, self.frame, self.command, self.current, self.autocontinue) != (
            other.seq, other.frame, other.command, other.current, other.autocontinue,
        ):  # fmt: skip
            return False
        tol_xy = tolerance if self.is_global else max(tolerance, 1.5 / LOCAL_SCALE)
        pairs = [(a, b, 1e-6) for a, b in zip(self.params, other.params, strict=True)]
        pairs += [(self.x, other.x, tol_xy), (self.y, other.y, tol_xy), (self.z, other.z, 1e-6)]
        for a, b, tol in pairs:
            if math.isnan(a) and math.isnan(b):
                continue
            if not abs(a - b) <= tol:
                return False
        return True


def renumber(items: Iterable[MissionItem]) -> tuple[MissionItem, ...]:
    """The items with ``seq`` = their index."""
    return tuple(item if item.seq == i else item.with_seq(i) for i, item in enumerate(items))
