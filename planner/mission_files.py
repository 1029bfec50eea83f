"""Mission files: "QGC WPL 110" plain text and QGroundControl ``.plan`` JSON.

Both hold a list of MAVLink mission items, so a mission read from one can be written to
the other; numbers round-trip exactly. ``read_mission``/``write_mission`` pick the format
by extension (or content); errors are MissionFileError naming the file and the line or
item (docs/planning.md)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from swarm.wire.mavlink import GLOBAL_FRAMES, MissionItem, mavlink, renumber

WPL_HEADER = "QGC WPL 110"
WPL_EXTENSIONS = (".waypoints", ".txt", ".mission", ".wpl")
PLAN_EXTENSIONS = (".plan",)

VEHICLE_TYPE_BOAT = mavlink.MAV_TYPE_SURFACE_BOAT  # 11
FIRMWARE_GENERIC = mavlink.MAV_AUTOPILOT_GENERIC  # 0

# QGroundControl's AltitudeMode per frame: 1 relative, 2 absolute (AMSL), 4 terrain frame.
_ALTITUDE_MODES = {
    mavlink.MAV_FRAME_GLOBAL: 2,
    mavlink.MAV_FRAME_GLOBAL_INT: 2,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT: 1,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: 1,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT: 4,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: 4,
}


class MissionFileError(ValueError):
    """A mission file that cannot be read or a mission that cannot be written."""


@dataclass(frozen=True)
class Mission:
    """Mission items in order (``seq`` = index), with what a ``.plan`` adds: the planned
    home (lat, lon, alt) and the cruise speed (m/s)."""

    items: tuple[MissionItem, ...] = ()
    home: tuple[float, float, float] | None = None
    cruise_speed: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", renumber(self.items))
        if self.home is not None:
            home = tuple(float(v) for v in self.home)
            if len(home) != 3:
                raise MissionFileError(f"home must be (lat, lon, alt), got {self.home!r}")
            object.__setattr__(self, "home", home)

    def __len__(self) -> int:
        return len(self.items)


# --------------------------------------------------------------------------------------
# QGC WPL 110


def _number(value: float) -> str:
    if math.isnan(value):
        return "nan"
    if math.isfinite(value) and value == int(value) and abs(value) < 1e15:
        return str(int(value))
    return repr(float(value))


def format_wpl(mission: Mission | Sequence[MissionItem]) -> str:
    """The text of a "QGC WPL 110" file."""
    items = mission.items if isinstance(mission, Mission) else renumber(mission)
    lines = [WPL_HEADER]
    for item in items:
        fields = [
            str(item.seq),
            str(int(item.current)),
            str(item.frame),
            str(item.command),
            *(_number(p) for p in item.params),
            _number(item.x),
            _number(item.y),
            _number(item.z),
            str(int(item.autocontinue)),
        ]
        lines.append("\t".join(fields))
    return "\n".join(lines) + "\n"


def parse_wpl(text: str, source: str = "<text>") -> Mission:
    """A mission from the text of a "QGC WPL 110" file."""
    lines = text.splitlines()
    if not lines or lines[0].strip() != WPL_HEADER:
        first = lines[0].strip() if lines else ""
        raise MissionFileError(f"{source}: expected a first line {WPL_HEADER!r}, got {first!r}")
    items: list[MissionItem] = []
    for number, raw in enumerate(lines[1:], start=2):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 12:
            raise MissionFileError(
                f"{source} line {number}: expected 12 fields (index, current, frame, command, "
                f"param1..4, x, y, z, autocontinue), got {len(fields)}"
            )
        try:
            index, current, frame, command = (int(f) for f in fields[:4])
            params = tuple(float(f) for f in fields[4:8])
            x, y, z = (float(f) for f in fields[8:11])
            autocontinue = int(fields[11])
        except ValueError as exc:
            raise MissionFileError(f"{source} line {number}: {exc}") from None
        if index != len(items):
            raise MissionFileError(
                f"{source} line {number}: item index {index}, expected {len(items)} "
                "(items must be numbered from 0 in order)"
            )
        try:
            items.append(
                MissionItem(
                    index, frame, command, params, x, y, z, bool(current), bool(autocontinue)
                )
            )
        except ValueError as exc:
            raise MissionFileError(f"{source} line {number}: {exc}") from None
    return Mission(tuple(items))


# --------------------------------------------------------------------------------------
# QGroundControl .plan


def _json_number(value: float) -> float | int | None:
    if not math.isfinite(value):
        return None  # JSON has no NaN or infinity; QGroundControl writes null
    if value == int(value) and abs(value) < 1e15:
        return int(value)
    return value


def _home_for(mission: Mission) -> tuple[float, float, float]:
    if mission.home is not None:
        return mission.home
    for item in mission.items:
        if item.is_global:
            return (item.x, item.y, 0.0)
    return (0.0, 0.0, 0.0)


def plan_dict(mission: Mission, *, ground_station: str = "flowswarm") -> dict:
    """The JSON object of a ``.plan`` file."""
    items = []
    for item in mission.items:
        entry: dict = {
            "autoContinue": item.autocontinue,
            "command": item.command,
            "doJumpId": item.seq + 1,
            "frame": item.frame,
            "params": [_json_number(v) for v in (*item.params, item.x, item.y, item.z)],
            "type": "SimpleItem",
        }
        if item.frame in GLOBAL_FRAMES:
            entry["AMSLAltAboveTerrain"] = None
            entry["Altitude"] = _json_number(item.z)
            entry["AltitudeMode"] = _ALTITUDE_MODES[item.frame]
        if item.current:
            # Not part of QGroundControl's format (it never writes it); kept for round trips.
            entry["current"] = True
        items.append(entry)
    cruise = 0.2 if mission.cruise_speed is None else mission.cruise_speed
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": ground_station,
        "mission": {
            "cruiseSpeed": cruise,
            "firmwareType": FIRMWARE_GENERIC,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": cruise,
            "items": items,
            "plannedHomePosition": [_json_number(v) for v in _home_for(mission)],
            "vehicleType": VEHICLE_TYPE_BOAT,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }


def format_plan(mission: Mission | Sequence[MissionItem]) -> str:
    """The text of a QGroundControl ``.plan`` file."""
    if not isinstance(mission, Mission):
        mission = Mission(tuple(mission))
    return json.dumps(plan_dict(mission), indent=4) + "\n"


def _param(value: object, where: str, index: int) -> float:
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MissionFileError(f"{where}: params[{index}] must be a number or null, got {value!r}")
    return float(value)


def parse_plan(text: str, source: str = "<text>") -> Mission:
    """A mission from the text of a QGroundControl ``.plan`` file."""
    try:
        plan = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MissionFileError(f"{source}: not JSON ({exc})") from None
    if not isinstance(plan, dict) or plan.get("fileType") != "Plan":
        raise MissionFileError(f'{source}: not a QGroundControl plan (no "fileType": "Plan")')
    mission = plan.get("mission")
    if not isinstance(mission, dict) or not isinstance(mission.get("items", []), list):
        raise MissionFileError(f'{source}: "mission" must be an object with a list of "items"')
    items: list[MissionItem] = []
    for index, entry in enumerate(mission.get("items", [])):
        where = f"{source} item {index}"
        if not isinstance(entry, dict):
            raise MissionFileError(f"{where}: must be an object, got {type(entry).__name__}")
        kind = entry.get("type")
        if kind != "SimpleItem":
            raise MissionFileError(
                f"{where}: {kind!r} items are not supported (only SimpleItem; expand complex "
                "items such as surveys to waypoints in QGroundControl first)"
            )
        params = entry.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(f"{where}: params must be a list of 7 values")
        values = [_param(v, where, i) for i, v in enumerate(params)]
        try:
            frame, command = entry["frame"], entry["command"]
            items.append(
                MissionItem(
                    seq=len(items),
                    frame=frame,
                    command=command,
                    params=tuple(values[:4]),
                    x=values[4],
                    y=values[5],
                    z=values[6],
                    current=bool(entry.get("current", False)),
                    autocontinue=bool(entry.get("autoContinue", True)),
                )
            )
        except KeyError as exc:
            raise MissionFileError(f"{where}: missing {exc}") from None
        except ValueError as exc:
            raise MissionFileError(f"{where}: {exc}") from None
    home = mission.get("plannedHomePosition")
    if home is not None:
        if not isinstance(home, list) or len(home) != 3:
            raise MissionFileError(f"{source}: plannedHomePosition must be [lat, lon, alt]")
        home = tuple(_param(v, f"{source} plannedHomePosition", i) for i, v in enumerate(home))
    cruise = mission.get("cruiseSpeed")
    cruise = (
        float(cruise) if isinstance(cruise, int | float) and not isinstance(cruise, bool) else None
    )
    return Mission(tuple(items), home=home, cruise_speed=cruise)


# --------------------------------------------------------------------------------------
# Files


def file_format(path: str | Path, text: str | None = None) -> str:
    """``"plan"`` or ``"wpl"``: by extension, else (when ``text`` is given) by content."""
    suffix = Path(path).suffix.lower()
    if suffix in PLAN_EXTENSIONS:
        return "plan"
    if suffix in WPL_EXTENSIONS:
        return "wpl"
    if text is not None:
        stripped = text.lstrip()
        if stripped.startswith(WPL_HEADER):
            return "wpl"
        if stripped.startswith("{"):
            return "plan"
    known = ", ".join(PLAN_EXTENSIONS + WPL_EXTENSIONS)
    raise MissionFileError(f"{path}: unknown mission file type (known extensions: {known})")


def read_mission(path: str | Path) -> Mission:
    """The mission in a "QGC WPL 110" or ``.plan`` file."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionFileError(f"cannot read mission file {str(path)!r}: {exc}") from None
    if file_format(path, text) == "plan":
        return parse_plan(text, str(path))
    return parse_wpl(text, str(path))


def write_mission(path: str | Path, mission: Mission | Sequence[MissionItem]) -> None:
    """Write ``mission`` in the format of ``path``'s extension (WPL for unknown ones)."""
    try:
        kind = file_format(path)
    except MissionFileError:
        kind = "wpl"
    text = format_plan(mission) if kind == "plan" else format_wpl(mission)
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise MissionFileError(f"cannot write mission file {str(path)!r}: {exc}") from None
