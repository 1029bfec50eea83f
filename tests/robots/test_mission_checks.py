"""Mission items the boat must refuse at upload, or run as the MAVLink spec says: every
message goes through real MAVLink 2 bytes (pymavlink, through ``Codec``), as a ground
station would send them."""

from __future__ import annotations

import math

import pytest

from robots import flows
from robots.boat import BoatState
from robots.boat_node import tick
from robots.mavlink_vehicle import MavlinkVehicle, VehicleConfig
from robots.mission_runner import GeoOrigin, Phase
from swarm.wire.links import Codec
from swarm.wire.mavlink import MissionItem, mavlink

GCS = (255, 190)
STILL = flows.SingleGyre(amplitude=0.0)


@pytest.fixture
def vehicle() -> MavlinkVehicle:
    return MavlinkVehicle(VehicleConfig(system_id=1, origin=GeoOrigin(39.9522, -75.1932)))


def exchange(vehicle: MavlinkVehicle, msg) -> list:
    """``msg`` to the vehicle as bytes, and its replies as a ground station decodes them."""
    up, down = Codec(*GCS), Codec(1, 1)
    (decoded,) = up.decode_sample(up.encode(msg))
    return [
        m
        for o in vehicle.handle(decoded, 0.0, "udp")
        for m in down.decode_sample(down.encode(o.message))
    ]


def upload_one(vehicle: MavlinkVehicle, item_message) -> int:
    """Upload a one-item mission whose item is ``item_message``; the MISSION_ACK's result."""
    (request,) = exchange(vehicle, mavlink.MAVLink_mission_count_message(1, 1, 1, 0))
    assert request.get_type() == "MISSION_REQUEST_INT"
    (ack,) = exchange(vehicle, item_message)
    assert ack.get_type() == "MISSION_ACK"
    return ack.type


def float_item(frame: int, command: int, x: float, y: float, params=(0, 0, 0, 0)):
    return mavlink.MAVLink_mission_item_message(1, 1, 0, frame, command, 0, 1, *params, x, y, 0, 0)


@pytest.mark.parametrize(
    ("frame", "x", "y", "result"),
    [
        (1, 3e38, 1.0, mavlink.MAV_MISSION_INVALID_PARAM5_X),  # x 1e4 overflows int32
        (1, 1.0, -3e38, mavlink.MAV_MISSION_INVALID_PARAM6_Y),
        (1, 214_748.4, 1.0, mavlink.MAV_MISSION_INVALID_PARAM5_X),  # just past 2^31 / 1e4
    ],
    ids=["local-x-3e38", "local-y--3e38", "local-x-just-over"],
)
def test_an_item_that_cannot_be_sent_back_is_refused(vehicle, frame, x, y, result):
    assert upload_one(vehicle, float_item(frame, 16, x, y)) == result
    assert vehicle.mission == ()  # nothing stored


def test_a_mission_frame_param_that_cannot_be_sent_back_is_refused(vehicle):
    item = float_item(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, 3e38, 0.0, (1, 0.12, -1, 0))
    assert upload_one(vehicle, item) == mavlink.MAV_MISSION_INVALID_PARAM5_X


def test_every_accepted_item_downloads_again(vehicle):
    item = float_item(1, 16, 214_748.3, -214_748.3)  # the largest local coordinates that fit
    assert upload_one(vehicle, item) == mavlink.MAV_MISSION_ACCEPTED
    exchange(vehicle, mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    (back,) = exchange(vehicle, mavlink.MAVLink_mission_request_int_message(1, 1, 0, 0))
    assert back.get_type() == "MISSION_ITEM_INT" and back.x == 2_147_483_000


@pytest.mark.parametrize("command", [31000, mavlink.MAV_CMD_DO_SET_SERVO, 65535])
def test_a_command_the_boat_does_not_run_is_unsupported(vehicle, command):
    item = MissionItem(0, 2, command, (1, 1500, 0, 0), 0, 0, 0).to_message_int(1, 1)
    assert upload_one(vehicle, item) == mavlink.MAV_MISSION_UNSUPPORTED
    assert vehicle.mission == ()


def run(vehicle: MavlinkVehicle, state: BoatState, seconds: float) -> BoatState:
    for _ in range(round(seconds / 0.1)):
        state, _ = tick(vehicle, state, STILL, 0.0, 0.1)
    return state


@pytest.mark.parametrize(
    ("command", "phase"),
    [(16, Phase.HOLDING), (19, Phase.DRIFTING)],
    ids=["waypoint-hold", "loiter-time"],
)
def test_an_infinite_hold_lasts_for_ever(vehicle, command, phase):
    """param1 = +inf seconds is a time (>= 0, the spec's minimum), not "unset" (NaN): the
    boat stays there until told otherwise, as with MAV_CMD_NAV_LOITER_UNLIM."""
    hold = MissionItem(0, 1, command, (math.inf, 0, 0, 0), 1.0, 1.0, 0)
    after = MissionItem(1, 1, 16, (0, 0, 0, 0), 2.0, 2.0, 0)
    assert exchange(vehicle, mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
    exchange(vehicle, hold.to_message_int(1, 1))
    (ack,) = exchange(vehicle, after.to_message_int(1, 1))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    run(vehicle, BoatState(1.0, 1.0), 60.0)
    assert vehicle.runner.current == 0 and vehicle.runner.phase is phase


def test_an_unset_hold_is_no_hold(vehicle):
    """NaN is MAVLink's "default": a waypoint with no hold time moves on at once."""
    items = [
        MissionItem(0, 1, 16, (math.nan, 0, 0, 0), 1.0, 1.0, 0),
        MissionItem(1, 1, 16, (0, 0, 0, 0), 1.0, 1.0, 0),
    ]
    exchange(vehicle, mavlink.MAVLink_mission_count_message(1, 1, 2, 0))
    exchange(vehicle, items[0].to_message_int(1, 1))
    exchange(vehicle, items[1].to_message_int(1, 1))
    run(vehicle, BoatState(1.0, 1.0), 0.3)
    assert vehicle.runner.phase is Phase.COMPLETE
