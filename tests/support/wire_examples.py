"""Deterministic example messages of every kind that crosses a process boundary.

The bytes these encode to were written to ``tests/wire/fixtures/*.hex`` before the house was
restructured (``python tests/support/wire_examples.py --write``, run from ``tests/``);
``tests/wire/test_wire_fixtures.py`` checks that today's code still produces exactly those
bytes, so outside clients (any msgpack reader, any MAVLink ground station) see no change.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[1] / "wire" / "fixtures"
NAN = float("nan")


def _schemas():
    from swarm.wire import schemas as S

    return S


def sets_example(**overrides):
    """A small CoherentSets with a NaN row and two sources; ``overrides`` replace fields."""
    fields = dict(
        t=12.5,
        step=40,
        ids=[10, 11, 12, 13],
        labels=[0, 0, 1, 1],
        eigenvalues=[1.0, 0.93],
        n_sets=2,
        n_observed=3,
        stamp=1_700_000_000.25,
        source_stamps={"observer/o1": 1_700_000_000.1, "glider/g1": 1_700_000_000.0},
        positions=[[0.0, 1.0], [NAN, NAN], [2.0, 0.5], [1.0, 1.0]],
    )
    return _schemas().CoherentSets(**{**fields, **overrides})


def message_examples() -> dict[str, bytes]:
    """name -> encoded bytes of every message kind (several variants each)."""
    S = _schemas()
    rng = np.random.default_rng(7)
    ids = np.arange(50, dtype=np.int64) * 3
    positions = rng.uniform(0.0, 2.0, size=(50, 2))
    out = {
        "world_truth": S.WorldTruth(t=1.5, step=3, ids=ids, positions=positions),
        "world_truth_empty": S.WorldTruth(t=0.0, step=0, ids=[], positions=np.zeros((0, 2))),
        "observation_batch": S.ObservationBatch(
            observer="o1",
            seq=7,
            t=1.5,
            stamp=1_700_000_000.5,
            ids=ids[::2],
            positions=positions[::2],
            field_of_view=(0.0, 2.0, 0.0, 1.0),
        ),
        "glider_fix": S.GliderFix(
            glider="g1", seq=0, t=0.0, stamp=1.0, position=(1.0, 0.5), velocity=(0.1, -0.2)
        ),
        "glider_fix_no_velocity": S.GliderFix(
            glider="g-2", seq=12, t=3.25, stamp=2.5, position=(0.25, 0.75), velocity=(NAN, NAN)
        ),
        "coherent_sets": sets_example(),
        "coherent_sets_no_positions": sets_example(positions=None, source_stamps={}),
        "sets_query": S.SetsQuery(points=[[0.5, 0.5], [1.5, 0.25]]),
        "sets_query_empty": S.SetsQuery(),
        "sets_reply": S.SetsReply(sets=sets_example(), labels=[1, 0]),
        "sets_reply_none": S.SetsReply(sets=None),
        "mission_status": S.MissionStatus(
            boat="1",
            planner="coherent",
            state="running",
            t=12.0,
            stamp=1_700_000_001.0,
            start=(0.5, 0.3),
            goal=(4.0, 0.3),
            waypoints=[[1.0, 1.0], [2.0, 1.5], [4.0, 0.3]],
            track=[[0.5, 0.3], [0.6, 0.35]],
            time_s=11.5,
            effort=0.021,
            motor_s=1.7,
            detail="drifting",
        ),
        "mission_status_plain": S.MissionStatus(
            boat="b2",
            planner="unaware",
            state="failed",
            t=300.0,
            stamp=5.0,
            start=(0.0, 0.0),
            goal=(1.0, 1.0),
            waypoints=np.zeros((0, 2)),
            track=np.zeros((0, 2)),
            time_s=300.0,
            effort=12.0,
            motor_s=300.0,
        ),
        "crowd_regions": S.CrowdRegions(
            source="hotel",
            seq=3,
            t=20.4,
            window_start=0.0,
            step=51,
            stamp=1_700_000_002.0,
            n_sets=3,
            ids=[4, 8, 15, 16, 23, 42],
            labels=[0, 1, 2, 0, 1, 2],
            eigenvalues=[1.0, 0.8, 0.6],
            regions=(
                S.CrowdRegion(label=0, kind="entry", size=2, polygon=[[0, 0], [1, 0], [1, 1]]),
                S.CrowdRegion(label=2, kind="waiting", size=2, polygon=[[2.5, -1.0]]),
            ),
        ),
    }
    return {name: message.to_bytes() for name, message in out.items()}


def mavlink_examples() -> dict[str, bytes]:
    """name -> MAVLink 2 frames as our Codec encodes them (mission items, acks, telemetry)."""
    from swarm.wire.links import Codec
    from swarm.wire.mavlink import MissionItem, mavlink

    codec = Codec(system=1, component=1)
    waypoint = MissionItem(
        seq=1,
        frame=mavlink.MAV_FRAME_LOCAL_NED,
        command=mavlink.MAV_CMD_NAV_WAYPOINT,
        params=(0.0, 0.15, 0.0, NAN),
        x=1.25,
        y=-0.5,
        z=0.0,
    )
    global_item = MissionItem(
        seq=0,
        frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        command=mavlink.MAV_CMD_NAV_LOITER_TIME,
        params=(12.0, 0.0, 0.0, 0.0),
        x=39.9522,
        y=-75.1932,
        z=0.0,
        current=True,
    )
    frames = {
        "mission_item_int": waypoint.to_message_int(1, 1),
        "mission_item_float": waypoint.to_message_float(1, 1),
        "mission_item_global": global_item.to_message_int(255, 190),
        "mission_count": mavlink.MAVLink_mission_count_message(1, 1, 3, 0),
        "mission_ack": mavlink.MAVLink_mission_ack_message(255, 190, 0, 0),
        "heartbeat": mavlink.MAVLink_heartbeat_message(11, 0, 0, 0, 4, 3),
        "named_value_float": mavlink.MAVLink_named_value_float_message(1234, b"effort", 0.5),
    }
    return {name: codec.encode(msg) for name, msg in frames.items()}


GROUPS: dict[str, Callable[[], dict[str, bytes]]] = {
    "messages": message_examples,
    "mavlink": mavlink_examples,
}


def fixture_path(group: str) -> Path:
    return HERE / f"{group}.hex"


def read_fixture(group: str) -> dict[str, bytes]:
    out = {}
    for line in fixture_path(group).read_text().splitlines():
        if line and not line.startswith("#"):
            name, _, data = line.partition(" ")
            out[name] = bytes.fromhex(data)
    return out


def write_fixtures() -> None:
    for group, build in GROUPS.items():
        lines = [f"# {group}: name, then the encoded bytes in hex (written before the move)"]
        lines += [f"{name} {data.hex()}" for name, data in build().items()]
        fixture_path(group).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    if sys.argv[1:] == ["--write"]:
        write_fixtures()
