"""Mission files: "QGC WPL 110" and QGroundControl .plan round trips in frames 3, 6 and
local NED, the two formats read into the same items, and clear refusals of bad files."""

from __future__ import annotations

import json
import math

import pytest

from planner.mission_files import (
    Mission,
    MissionFileError,
    file_format,
    format_plan,
    format_wpl,
    parse_plan,
    parse_wpl,
    read_mission,
    write_mission,
)
from swarm.wire.mavlink import MissionItem, mavlink

NAN = math.nan
WAYPOINT, LOITER_TIME, CHANGE_SPEED = 16, 19, 178
GLOBAL_REL, GLOBAL_REL_INT, LOCAL_NED, MISSION_FRAME = 3, 6, 1, 2


def mission_items() -> list[MissionItem]:
    return [
        MissionItem(0, GLOBAL_REL, WAYPOINT, (0, 0.15, 0, NAN), 39.9522123, -75.1931987, 0,
                    current=True),
        MissionItem(1, GLOBAL_REL_INT, LOITER_TIME, (12.5, 0, 0.2, 0), 39.95222, -75.19318, 0),
        MissionItem(2, LOCAL_NED, WAYPOINT, (1.0, 0.1, 0, 0), 2.25, 3.5, 0, autocontinue=False),
        MissionItem(3, MISSION_FRAME, CHANGE_SPEED, (1, 0.12, -1, 0), 0, 0, 0),
    ]  # fmt: skip


def same(a: MissionItem, b: MissionItem) -> bool:
    return a.close_to(b, tolerance=1e-12)


@pytest.mark.parametrize("suffix", [".waypoints", ".txt", ".plan"])
def test_round_trip_through_a_file_is_exact(tmp_path, suffix):
    mission = Mission(tuple(mission_items()), home=(39.9522, -75.1932, 12.0), cruise_speed=0.15)
    path = tmp_path / f"m{suffix}"
    write_mission(path, mission)
    back = read_mission(path)
    assert len(back) == 4
    assert all(same(a, b) for a, b in zip(mission.items, back.items, strict=True))
    if suffix == ".plan":
        assert back.home == mission.home
        assert back.cruise_speed == 0.15


def test_both_formats_hold_the_same_items():
    items = mission_items()
    from_wpl = parse_wpl(format_wpl(items)).items
    from_plan = parse_plan(format_plan(items)).items
    assert all(same(a, b) for a, b in zip(from_wpl, from_plan, strict=True))
    # And WPL -> plan -> WPL gives back the same text.
    assert format_wpl(parse_plan(format_plan(from_wpl)).items) == format_wpl(items)


def test_wpl_text_is_the_documented_layout():
    text = format_wpl(mission_items()[:1])
    header, line = text.splitlines()
    assert header == "QGC WPL 110"
    fields = line.split("\t")
    assert fields == ["0", "1", "3", "16", "0", "0.15", "0", "nan", "39.9522123", "-75.1931987",
                      "0", "1"]  # fmt: skip


def test_reads_a_wpl_written_by_mission_planner():
    # From the MAVLink file-format page: spaces or tabs, item 0 home, float noise.
    text = (
        "QGC WPL 110\n"
        "0\t1\t0\t16\t0.149999999999999994\t0\t0\t0\t8.54800000000000004\t47.3759999999999977"
        "\t550\t1\n"
        "# a comment line\n"
        "1 0 3 16 0 0 0 0 8.548 47.376 10 1\n"
        "\n"
    )
    mission = parse_wpl(text)
    assert [item.frame for item in mission.items] == [0, 3]
    assert mission.items[0].params[0] == pytest.approx(0.15)
    assert mission.items[1].x == 8.548 and mission.items[1].current is False


def test_plan_has_qgroundcontrols_fields():
    plan = json.loads(format_plan(Mission(tuple(mission_items()))))
    assert plan["fileType"] == "Plan" and plan["version"] == 1
    assert {"geoFence", "rallyPoints", "groundStation"} <= set(plan)
    mission = plan["mission"]
    assert mission["version"] == 2
    assert mission["vehicleType"] == mavlink.MAV_TYPE_SURFACE_BOAT
    assert mission["firmwareType"] == mavlink.MAV_AUTOPILOT_GENERIC
    # No home given: the first global item stands in for it.
    assert mission["plannedHomePosition"] == [39.9522123, -75.1931987, 0]
    first, _, local, speed = mission["items"]
    assert first["type"] == "SimpleItem"
    assert first["params"] == [0, 0.15, 0, None, 39.9522123, -75.1931987, 0]
    assert first["AltitudeMode"] == 1 and first["doJumpId"] == 1
    assert first["autoContinue"] is True
    assert "Altitude" not in local and local["autoContinue"] is False
    assert speed["frame"] == MISSION_FRAME


def test_plan_null_params_read_as_nan():
    plan = json.loads(format_plan(mission_items()))
    plan["mission"]["items"][1]["params"][3] = None
    item = parse_plan(json.dumps(plan)).items[1]
    assert math.isnan(item.params[3])


def test_an_empty_mission_round_trips():
    assert len(parse_wpl(format_wpl([]))) == 0
    assert len(parse_plan(format_plan([]))) == 0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("QGC WPL 100\n", "expected a first line 'QGC WPL 110'"),
        ("", "expected a first line"),
        ("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\n", "line 2: expected 12 fields"),
        ("QGC WPL 110\n1\t0\t3\t16\t0\t0\t0\t0\t1\t2\t0\t1\n", "line 2: item index 1, expected 0"),
        ("QGC WPL 110\n0\t0\t3\tx\t0\t0\t0\t0\t1\t2\t0\t1\n", "line 2: invalid literal"),
        ("QGC WPL 110\n0\t0\t300\t16\t0\t0\t0\t0\t1\t2\t0\t1\n", "line 2: frame must be"),
    ],
    ids=["old-version", "empty", "short-line", "bad-index", "not-a-number", "bad-frame"],
)
def test_bad_wpl_files_are_refused_with_the_line(text, message):
    with pytest.raises(MissionFileError, match=message):
        parse_wpl(text, "m.waypoints")


def _plan_with(item: object) -> str:
    return json.dumps({"fileType": "Plan", "mission": {"items": [item]}})


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("{not json", "not JSON"),
        (json.dumps({"fileType": "Mission"}), "not a QGroundControl plan"),
        (_plan_with({"type": "ComplexItem", "complexItemType": "survey"}), "'ComplexItem' items"),
        (_plan_with({"type": "SimpleItem", "params": [0, 0]}), "params must be a list of 7"),
        (_plan_with({"type": "SimpleItem", "params": [0] * 7}), "item 0: missing 'frame'"),
        (
            _plan_with({"type": "SimpleItem", "frame": 3, "command": 16, "params": ["a"] * 7}),
            r"params\[0\] must be a number",
        ),
    ],
    ids=["not-json", "not-a-plan", "complex", "short-params", "no-frame", "text-param"],
)
def test_bad_plan_files_are_refused_with_the_item(text, message):
    with pytest.raises(MissionFileError, match=message):
        parse_plan(text, "m.plan")


def test_format_by_extension_then_content(tmp_path):
    assert file_format("a.plan") == "plan"
    assert file_format("a.WAYPOINTS") == "wpl"
    assert file_format("a.mission") == "wpl"
    assert file_format("a.dat", "QGC WPL 110\n") == "wpl"
    assert file_format("a.dat", ' {"fileType": "Plan"}') == "plan"
    with pytest.raises(MissionFileError, match="unknown mission file type"):
        file_format("a.dat", "hello")
    odd = tmp_path / "odd.dat"
    odd.write_text(format_wpl(mission_items()))
    assert len(read_mission(odd)) == 4
    with pytest.raises(MissionFileError, match="cannot read mission file"):
        read_mission(tmp_path / "missing.plan")


def test_items_are_renumbered_in_a_mission():
    items = [item.with_seq(7) for item in mission_items()]
    assert [item.seq for item in Mission(tuple(items)).items] == [0, 1, 2, 3]


def test_mission_items_refuse_out_of_range_fields():
    with pytest.raises(ValueError, match="frame must be an integer"):
        MissionItem(0, 256, 16)
    with pytest.raises(ValueError, match="params must be 4 numbers"):
        MissionItem(0, 3, 16, (0, 0, 0))
