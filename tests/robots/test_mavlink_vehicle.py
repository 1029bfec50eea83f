"""The boat's MAVLink state machine, without a network: every message goes through real
MAVLink 2 bytes (``Codec``), so source ids, float32 params and integer coordinates are what
a ground station would see. Also the ground side's operations (planner.ground) against
the vehicle over a lossy in-memory link. Over 600 lines: the mission protocol's states,
one test each, over the same link helpers."""

from __future__ import annotations

import math
import random

import pytest

from planner import ground
from robots import boat, flows
from robots.boat import BoatState
from robots.boat_node import tick
from robots.mavlink_vehicle import MavlinkVehicle, VehicleConfig
from robots.mission_runner import GeoOrigin, Phase, item_target
from swarm.wire.links import Codec
from swarm.wire.mavlink import MissionItem, mavlink

GCS, OTHER_GCS = (255, 190), (250, 190)
TIMEOUT = 1.0
ORIGIN = GeoOrigin(39.9522, -75.1932)
STILL = flows.SingleGyre(amplitude=0.0)


class Gcs:
    """A scripted ground station: sends encoded messages to the vehicle, decodes replies."""

    def __init__(self, vehicle: MavlinkVehicle, ids: tuple[int, int] = GCS, link: str = "udp"):
        self.vehicle, self.link = vehicle, link
        self.up = Codec(*ids)
        self.down = Codec(vehicle.config.system_id, vehicle.config.component_id)

    def wire(self, outbound) -> list:
        return [m for o in outbound for m in self.down.decode(self.down.encode(o.message))]

    def send(self, msg, now: float = 0.0) -> list:
        (decoded,) = self.up.decode(self.up.encode(msg))
        replies = self.vehicle.handle(decoded, now, self.link)
        assert all(o.link in (self.link, None) for o in replies)
        return self.wire(replies)

    def poll(self, now: float) -> list:
        return self.wire(self.vehicle.poll(now))

    # Messages a ground station sends.
    def count(self, n: int, mission_type: int = 0):
        return mavlink.MAVLink_mission_count_message(1, 1, n, mission_type)

    def item(self, item: MissionItem):
        return item.to_message_int(1, 1)


def waypoints(n: int = 3, frame: int = 1) -> list[MissionItem]:
    """``n`` local-NED waypoints inside the tank (x north, y east, metres)."""
    return [MissionItem(i, frame, 16, (0, 0, 0, 0), 0.5 + 0.5 * i, 1.0 + i, 0) for i in range(n)]


def types(messages) -> list[str]:
    return [m.get_type() for m in messages]


def upload(gcs: Gcs, items: list[MissionItem], now: float = 0.0) -> list:
    """A clean upload; returns the final replies (the ACK)."""
    replies = gcs.send(gcs.count(len(items)), now)
    for item in items:
        (request,) = replies
        assert request.get_type() == "MISSION_REQUEST_INT" and request.seq == item.seq
        replies = gcs.send(gcs.item(item), now)
    return replies


@pytest.fixture
def vehicle() -> MavlinkVehicle:
    return MavlinkVehicle(VehicleConfig(system_id=1, origin=ORIGIN, item_timeout=TIMEOUT))


# --------------------------------------------------------------------------------------
# Upload


def test_upload_requests_each_item_then_acks(vehicle):
    gcs = Gcs(vehicle)
    items = waypoints(3)
    (ack,) = upload(gcs, items)
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert (ack.target_system, ack.target_component) == GCS
    assert ack.get_srcSystem() == 1 and ack.get_srcComponent() == 1
    assert all(a.close_to(b) for a, b in zip(vehicle.mission, items, strict=True))
    assert vehicle.current == 0 and not vehicle.uploading


def test_upload_accepts_global_frames_3_and_6_and_local_ned(vehicle):
    items = [
        MissionItem(0, 3, 16, (0, 0.2, 0, 0), 39.95221, -75.19318, 0),
        MissionItem(1, 6, 16, (0, 0, 0, 0), 39.952215, -75.193175, 0),
        MissionItem(2, 1, 16, (0, 0, 0, 0), 1.25, 2.5, 0),
    ]
    (ack,) = upload(Gcs(vehicle), items)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    targets = [item_target(item, ORIGIN) for item in vehicle.mission]
    east, north = ORIGIN.to_local(39.95221, -75.19318)
    assert targets[0] == pytest.approx((east, north), abs=1e-3)
    assert targets[2] == (2.5, 1.25)  # NED x is north = tank y
    assert all(0 < x < 4.5 and 0 < y < 3 for x, y in targets)


def test_older_float_mission_items_are_accepted(vehicle):
    gcs = Gcs(vehicle)
    gcs.send(gcs.count(1))
    (ack,) = gcs.send(waypoints(1)[0].to_message_float(1, 1))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert vehicle.mission[0].x == pytest.approx(0.5)


def test_a_lost_item_is_requested_again_after_the_timeout(vehicle):
    gcs = Gcs(vehicle)
    items = waypoints(3)
    gcs.send(gcs.count(3), 0.0)
    gcs.send(gcs.item(items[0]), 0.1)  # the vehicle now asks for item 1; say it is lost
    assert gcs.poll(0.1 + TIMEOUT * 0.9) == []
    (again,) = gcs.poll(0.1 + TIMEOUT)
    assert again.get_type() == "MISSION_REQUEST_INT" and again.seq == 1
    (request,) = gcs.send(gcs.item(items[1]), 1.2)
    assert request.seq == 2
    (ack,) = gcs.send(gcs.item(items[2]), 1.3)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and len(vehicle.mission) == 3


def test_an_upload_that_stops_answering_is_given_up_and_the_old_mission_kept(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    old = vehicle.mission
    new = waypoints(3, frame=3)
    gcs.send(gcs.count(3), 10.0)
    gcs.send(gcs.item(new[0]), 10.0)
    now, requests = 10.0, 0
    for _ in range(vehicle.config.max_retries):
        now += TIMEOUT
        (request,) = gcs.poll(now)
        assert request.get_type() == "MISSION_REQUEST_INT" and request.seq == 1
        requests += 1
        assert vehicle.mission == old  # never half-written
    (ack,) = gcs.poll(now + TIMEOUT)
    assert ack.get_type() == "MISSION_ACK"
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert vehicle.mission == old and not vehicle.uploading
    assert vehicle.rejections.counts["upload timeout"] == 1


def test_an_upload_silent_for_its_whole_budget_is_given_up_at_the_next_poll(vehicle):
    """However few times poll ran meanwhile (a stalled process): patience is time."""
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    old = vehicle.mission
    gcs.send(gcs.count(3), 10.0)
    patience = (vehicle.config.max_retries + 1) * TIMEOUT
    (request,) = gcs.poll(10.0 + patience - 0.01)  # one poll: a re-request
    assert request.get_type() == "MISSION_REQUEST_INT"
    (ack,) = gcs.poll(10.0 + patience)  # the next one, the budget spent: given up
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert vehicle.mission == old and not vehicle.uploading
    # Items, repeated ones too, are signs of life that restart the patience.
    gcs.send(gcs.count(2), 100.0)
    gcs.send(gcs.item(waypoints(2)[0]), 100.0)
    gcs.send(gcs.item(waypoints(2)[0]), 100.0 + patience - 0.5)  # repeated
    assert gcs.poll(100.0 + patience) == [] and vehicle.uploading  # not given up
    (request,) = gcs.poll(100.0 + patience + 0.5)  # re-requested a timeout after it
    assert request.get_type() == "MISSION_REQUEST_INT" and request.seq == 1


def test_out_of_sequence_items_are_refused_and_the_expected_one_requested(vehicle):
    gcs = Gcs(vehicle)
    items = waypoints(3)
    gcs.send(gcs.count(3))
    gcs.send(gcs.item(items[0]))
    (request,) = gcs.send(gcs.item(items[2]))  # skips item 1
    assert request.get_type() == "MISSION_REQUEST_INT" and request.seq == 1
    (request,) = gcs.send(gcs.item(items[0]))  # a repeat of item 0
    assert request.seq == 1
    assert vehicle.rejections.counts == {"out-of-sequence item": 1, "repeated item": 1}
    gcs.send(gcs.item(items[1]))
    (ack,) = gcs.send(gcs.item(items[2]))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert [item.seq for item in vehicle.mission] == [0, 1, 2]
    assert all(a.close_to(b) for a, b in zip(vehicle.mission, items, strict=True))


def test_no_half_written_mission_while_an_upload_runs(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    old = vehicle.mission
    new = waypoints(4, frame=3)
    gcs.send(gcs.count(4))
    for item in new[:3]:
        gcs.send(gcs.item(item))
        assert vehicle.mission == old
    # The ground station cancels: the old mission stays.
    cancel = mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0)
    assert gcs.send(cancel) == []
    assert vehicle.mission == old and not vehicle.uploading


@pytest.mark.parametrize(
    ("item", "result"),
    [
        (MissionItem(1, 8, 16, x=1.0, y=1.0), mavlink.MAV_MISSION_UNSUPPORTED_FRAME),  # body NED
        (MissionItem(1, 2, 16), mavlink.MAV_MISSION_UNSUPPORTED_FRAME),  # waypoint w/o position
        (MissionItem(1, 3, 16, x=91.0, y=0.5), mavlink.MAV_MISSION_INVALID_PARAM5_X),
        (MissionItem(1, 3, 16, x=40.0, y=-181.0), mavlink.MAV_MISSION_INVALID_PARAM6_Y),
        (MissionItem(1, 1, 19, (-5, 0, 0, 0), 1, 1), mavlink.MAV_MISSION_INVALID_PARAM1),
    ],
    ids=["body-frame", "no-position", "latitude", "longitude", "negative-time"],
)
def test_an_invalid_item_refuses_the_upload_and_keeps_the_old_mission(vehicle, item, result):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    old = vehicle.mission
    gcs.send(gcs.count(3))
    gcs.send(gcs.item(waypoints(1)[0]))
    if item.frame == 3 and abs(item.y) > 180:
        msg = item.to_message_float(1, 1)  # does not fit MISSION_ITEM_INT's int32 anyway
    else:
        msg = gcs.item(item)
    (ack,) = gcs.send(msg)
    assert ack.get_type() == "MISSION_ACK" and ack.type == result
    assert vehicle.mission == old and not vehicle.uploading


def test_a_lost_final_ack_is_sent_again(vehicle):
    gcs = Gcs(vehicle)
    items = waypoints(2)
    upload(gcs, items, now=5.0)
    (ack,) = gcs.send(gcs.item(items[-1]), 6.0)  # the ground station never saw the ACK
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert vehicle.uploads_completed == 1


def test_another_ground_station_is_denied_during_an_upload(vehicle):
    first, second = Gcs(vehicle), Gcs(vehicle, OTHER_GCS, link="zenoh")
    first.send(first.count(2))
    (ack,) = second.send(second.count(1))
    assert ack.type == mavlink.MAV_MISSION_DENIED
    assert (ack.target_system, ack.target_component) == OTHER_GCS
    # The first one goes on undisturbed.
    items = waypoints(2)
    first.send(first.item(items[0]))
    (done,) = first.send(first.item(items[1]))
    assert done.type == mavlink.MAV_MISSION_ACCEPTED


def test_an_answer_to_another_ground_station_does_not_end_ours(vehicle):
    """The boat answers every ground station on its link. When it gives up another one's
    upload, its MAV_MISSION_OPERATION_CANCELLED goes to that station: a ground station
    uploading meanwhile must not take it for its own refusal (the fuzz test of the running
    services failed so when the fuzzing's upload timed out during the valid one)."""
    other, ours = Gcs(vehicle, OTHER_GCS, link="zenoh"), Gcs(vehicle)
    other.send(other.count(3))  # and then nothing
    (denied,) = ours.send(ours.count(2))
    assert denied.type == mavlink.MAV_MISSION_DENIED
    patience = (vehicle.config.max_retries + 1) * vehicle.config.item_timeout
    (cancelled,) = ours.poll(patience + 0.1)  # what the shared link carries to every station
    assert cancelled.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert (cancelled.target_system, cancelled.target_component) == OTHER_GCS
    items = waypoints(2)
    operation = ground.Upload(items, 1, 1, own=GCS)
    operation.start(patience)
    assert operation.handle(cancelled, patience) == [] and not operation.done
    (request,) = ours.send(ours.count(2), patience)
    replies = operation.handle(request, patience)
    for _ in items:
        (reply,) = ours.send(replies[0], patience)
        replies = operation.handle(reply, patience)
    assert operation.done and operation.error is None and operation.result == 2
    assert len(vehicle.mission) == 2


def test_the_same_ground_station_restarts_its_upload(vehicle):
    gcs = Gcs(vehicle)
    gcs.send(gcs.count(3))
    gcs.send(gcs.item(waypoints(3)[0]))
    (ack,) = upload(gcs, waypoints(2))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and len(vehicle.mission) == 2


def test_count_zero_clears_and_too_many_items_do_not_fit(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    (ack,) = gcs.send(gcs.count(0))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED and vehicle.mission == ()
    (ack,) = gcs.send(gcs.count(vehicle.config.max_items + 1))
    assert ack.type == mavlink.MAV_MISSION_NO_SPACE


def test_fence_and_rally_are_not_kept(vehicle):
    gcs = Gcs(vehicle)
    (ack,) = gcs.send(gcs.count(3, mavlink.MAV_MISSION_TYPE_FENCE))
    assert ack.type == mavlink.MAV_MISSION_UNSUPPORTED
    assert ack.mission_type == mavlink.MAV_MISSION_TYPE_FENCE
    rally = mavlink.MAVLink_mission_request_list_message(1, 1, mavlink.MAV_MISSION_TYPE_RALLY)
    (count,) = gcs.send(rally)
    assert count.count == 0 and count.mission_type == mavlink.MAV_MISSION_TYPE_RALLY


def test_messages_for_another_vehicle_are_ignored(vehicle):
    gcs = Gcs(vehicle)
    assert gcs.send(mavlink.MAVLink_mission_count_message(2, 1, 3, 0)) == []
    assert gcs.send(mavlink.MAVLink_mission_count_message(1, 99, 3, 0)) == []
    assert not vehicle.uploading
    (request,) = gcs.send(mavlink.MAVLink_mission_count_message(0, 0, 1, 0))  # broadcast
    assert request.get_type() == "MISSION_REQUEST_INT"


def test_an_item_outside_an_upload_is_counted_not_stored(vehicle):
    gcs = Gcs(vehicle)
    assert gcs.send(gcs.item(waypoints(1)[0])) == []
    assert vehicle.mission == ()
    assert vehicle.rejections.counts == {"unexpected item": 1}


# --------------------------------------------------------------------------------------
# Download, clear, set current


def test_download_answers_count_then_each_item_without_a_final_ack(vehicle):
    gcs = Gcs(vehicle)
    items = [*waypoints(3), MissionItem(3, 3, 19, (4, 0, 0, 0), 39.95221, -75.19318, 0)]
    upload(gcs, items)
    (count,) = gcs.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    assert count.get_type() == "MISSION_COUNT" and count.count == 4
    got = []
    for seq in range(4):
        (item,) = gcs.send(mavlink.MAVLink_mission_request_int_message(1, 1, seq, 0))
        assert item.get_type() == "MISSION_ITEM_INT"
        got.append(MissionItem.from_message(item))
    assert all(a.close_to(b) for a, b in zip(got, items, strict=True))
    assert got[3].x == pytest.approx(39.95221, abs=1e-7)
    # The older MISSION_REQUEST gets the older MISSION_ITEM.
    (old_style,) = gcs.send(mavlink.MAVLink_mission_request_message(1, 1, 2, 0))
    assert old_style.get_type() == "MISSION_ITEM" and old_style.x == pytest.approx(items[2].x)
    # No ack came (as from MAVProxy): the vehicle takes the next upload all the same.
    (ack,) = upload(gcs, waypoints(1))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED


def test_download_serves_the_mission_as_it_was_at_the_list_request(vehicle):
    reader, writer = Gcs(vehicle), Gcs(vehicle, OTHER_GCS)
    upload(writer, waypoints(3))
    reader.send(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    upload(writer, waypoints(1, frame=3))
    (item,) = reader.send(mavlink.MAVLink_mission_request_int_message(1, 1, 2, 0))
    assert item.seq == 2 and item.frame == 1


def test_a_request_out_of_range_gets_invalid_sequence(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    (ack,) = gcs.send(mavlink.MAVLink_mission_request_int_message(1, 1, 5, 0))
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink.MAV_MISSION_INVALID_SEQUENCE


def test_clear_all(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    (ack,) = gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert ack.get_type() == "MISSION_ACK" and ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert vehicle.mission == () and vehicle.runner.phase is Phase.EMPTY
    _, out = vehicle.update(0.0, BoatState(1, 1))
    (current,) = [o.message for o in out if o.message.get_type() == "MISSION_CURRENT"]
    assert current.total == 0 and current.mission_state == mavlink.MISSION_STATE_NO_MISSION


def test_set_current(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(3))
    (current,) = gcs.send(mavlink.MAVLink_mission_set_current_message(1, 1, 2))
    assert current.get_type() == "MISSION_CURRENT" and current.seq == 2
    assert vehicle.current == 2
    text, unchanged = gcs.send(mavlink.MAVLink_mission_set_current_message(1, 1, 7))
    assert text.get_type() == "STATUSTEXT" and "7" in text.text
    assert unchanged.seq == 2 and vehicle.current == 2


def test_commands_set_current_or_are_unsupported(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(3))

    def command(cmd: int, param1: float = 0.0):
        return mavlink.MAVLink_command_long_message(1, 1, cmd, 0, param1, 0, 0, 0, 0, 0, 0)

    (ack,) = gcs.send(command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 1))
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED and vehicle.current == 1
    (ack,) = gcs.send(command(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 9))
    assert ack.result == mavlink.MAV_RESULT_DENIED and vehicle.current == 1
    (ack,) = gcs.send(command(mavlink.MAV_CMD_NAV_TAKEOFF))
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED


# --------------------------------------------------------------------------------------
# Telemetry and running the mission


def test_heartbeat_once_a_second_as_a_surface_boat(vehicle):
    gcs = Gcs(vehicle)
    beats = []
    for i in range(25):
        _, out = vehicle.update(i * 0.1, BoatState(1.0, 1.0))
        beats += [m for m in gcs.wire(out) if m.get_type() == "HEARTBEAT"]
    assert len(beats) == 3  # at 0, 1 and 2 s
    beat = beats[0]
    assert beat.type == mavlink.MAV_TYPE_SURFACE_BOAT
    assert beat.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    assert beat.get_srcComponent() == 1 and beat.get_srcSystem() == 1
    assert gcs.down.encode(beat)[0] == 0xFD  # MAVLink 2's start byte


def test_position_reports_map_the_tank_around_the_origin(vehicle):
    gcs = Gcs(vehicle)
    state = BoatState(2.0, 1.0, heading=0.0, vx=0.1, vy=-0.05)  # pointing east
    _, out = vehicle.update(3.0, state)
    by_type = {m.get_type(): m for m in gcs.wire(out)}
    local, glob = by_type["LOCAL_POSITION_NED"], by_type["GLOBAL_POSITION_INT"]
    assert (local.x, local.y, local.z) == pytest.approx((1.0, 2.0, 0.0))  # north, east, down
    assert (local.vx, local.vy) == pytest.approx((-0.05, 0.1))
    lat, lon = ORIGIN.to_global(2.0, 1.0)
    assert glob.lat == round(lat * 1e7) and glob.lon == round(lon * 1e7)
    assert ORIGIN.to_local(glob.lat / 1e7, glob.lon / 1e7) == pytest.approx((2.0, 1.0), abs=0.02)
    assert glob.hdg == 9000  # east
    assert (glob.vx, glob.vy) == (-5, 10)  # cm/s north, east
    assert "HOME_POSITION" in by_type


def run_mission(vehicle: MavlinkVehicle, state: BoatState, flow, seconds: float, dt: float = 0.1):
    """Ticks of the boat node's loop; returns the final state and the messages sent."""
    sent = []
    for _ in range(round(seconds / dt)):
        state, out = tick(vehicle, state, flow, state.t, dt)
        sent += [o.message for o in out]
    return state, sent


def test_the_boat_runs_its_mission_and_reports_progress(vehicle):
    gcs = Gcs(vehicle)
    items = [
        MissionItem(0, 1, 16, (0, 0.1, 0, 0), 1.0, 1.0, 0),  # 0.1 m radius
        MissionItem(1, 2, 178, (1, 0.1, -1, 0), 0, 0, 0),  # slow down to 0.1 m/s
        MissionItem(2, 1, 16, (0, 0, 0, 0), 1.0, 2.0, 0),
    ]
    upload(gcs, items)
    state, sent = run_mission(vehicle, BoatState(0.5, 0.5, 0.0), STILL, 40.0)
    reached = [m.seq for m in sent if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 2]
    assert vehicle.runner.phase is Phase.COMPLETE
    assert vehicle.runner.cruise_speed == pytest.approx(0.1)
    assert boat.distance(state, (2.0, 1.0)) <= boat.ACCEPTANCE_RADIUS + 0.05
    currents = [m for m in sent if m.get_type() == "MISSION_CURRENT"]
    assert {m.seq for m in currents} == {0, 2}  # the speed change passes in the same tick
    assert currents[-1].mission_state == mavlink.MISSION_STATE_COMPLETE
    # Done: motors off, the boat drifts and spends nothing more.
    effort = state.effort
    state, _ = run_mission(vehicle, state, STILL, 2.0)
    assert state.effort == effort


def test_loiter_time_is_a_drift_leg_with_the_motors_off(vehicle):
    gcs = Gcs(vehicle)
    items = [
        MissionItem(0, 1, 19, (3.0, 0, 0.15, 0), 1.0, 1.0, 0),  # go to (1, 1), drift 3 s
        MissionItem(1, 1, 16, (0, 0, 0, 0), 1.0, 1.8, 0),
    ]
    upload(gcs, items)
    state, sent = run_mission(vehicle, BoatState(0.6, 1.0, 0.0), flows.SingleGyre(), 60.0)
    assert [m.seq for m in sent if m.get_type() == "MISSION_ITEM_REACHED"] == [0, 1]
    assert vehicle.runner.phase is Phase.COMPLETE
    assert state.motor_time < state.t - 3.0 + 1e-6


def test_a_drift_from_here_in_a_global_frame(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, [MissionItem(0, 3, 19, (2.0, 0, 0, 0), 0.0, 0.0, 0)])  # lat = lon = 0
    state, _ = run_mission(vehicle, BoatState(2.0, 0.5), flows.SingleGyre(), 1.0)
    assert vehicle.runner.phase is Phase.DRIFTING and state.motor_time == 0.0
    state, _ = run_mission(vehicle, state, flows.SingleGyre(), 1.5)
    assert vehicle.runner.phase is Phase.COMPLETE and state.motor_time == 0.0


def test_unsupported_commands_are_skipped_when_run(vehicle, caplog):
    """An upload refuses them (tests/robots/test_mission_checks.py); a mission loaded
    into the runner directly skips them."""
    items = [
        MissionItem(0, 2, mavlink.MAV_CMD_DO_SET_SERVO, (1, 1500, 0, 0), 0, 0, 0),
        MissionItem(1, 1, 16, (0, 0, 0, 0), 1.0, 1.0, 0),
    ]
    vehicle.runner.load(items)
    _, sent = run_mission(vehicle, BoatState(1.0, 1.0), STILL, 0.2)
    assert [m.seq for m in sent if m.get_type() == "MISSION_ITEM_REACHED"] == [1]
    assert "command 183 is not supported" in caplog.text


# --------------------------------------------------------------------------------------
# The ground side against the vehicle, in memory


class LossyWire:
    """Runs a ground Operation against a vehicle on a fake clock, dropping messages."""

    def __init__(self, vehicle: MavlinkVehicle, drop: float, seed: int):
        self.vehicle = vehicle
        self.rng = random.Random(seed)
        self.drop = drop
        self.gcs = Gcs(vehicle)
        self.dropped = 0

    def _keep(self) -> bool:
        if self.rng.random() < self.drop:
            self.dropped += 1
            return False
        return True

    def run(self, operation: ground.Operation, limit: float = 120.0):
        now, step = 0.0, 0.05
        to_vehicle = operation.start(now)
        while not operation.done and now < limit:
            replies = []
            for msg in to_vehicle:
                if self._keep():
                    replies += self.gcs.send(msg, now)
            now += step
            replies += self.gcs.poll(now)
            to_vehicle = []
            for msg in replies:
                if self._keep():
                    (decoded,) = self.gcs.down.decode(self.gcs.down.encode(msg))
                    to_vehicle += operation.handle(decoded, now)
            to_vehicle += operation.poll(now)
        assert operation.done, "the operation neither finished nor failed"
        if operation.error is not None:
            raise operation.error
        return operation.result


@pytest.mark.parametrize("seed", range(4))
def test_ground_upload_and_download_survive_a_lossy_link(seed):
    vehicle = MavlinkVehicle(VehicleConfig(item_timeout=0.5, max_retries=10))
    wire = LossyWire(vehicle, drop=0.2, seed=seed)
    items = [*waypoints(6), MissionItem(6, 3, 16, (0, 0.15, 0, math.nan), 39.95221, -75.1932)]
    options = {"timeout": 0.3, "retries": 20}
    assert wire.run(ground.Upload(items, 1, 1, **options)) == len(items)
    assert all(a.close_to(b) for a, b in zip(vehicle.mission, items, strict=True))
    got = wire.run(ground.Download(1, 1, **options))
    assert all(a.close_to(b) for a, b in zip(got, items, strict=True))
    wire.run(ground.SetCurrent(3, 1, 1, **options))
    assert vehicle.current == 3
    wire.run(ground.Clear(1, 1, **options))
    assert vehicle.mission == ()
    assert wire.dropped > 0


def test_ground_timeout_names_what_it_waited_for():
    vehicle = MavlinkVehicle(VehicleConfig())
    wire = LossyWire(vehicle, drop=1.0, seed=0)  # nothing gets through
    with pytest.raises(ground.MissionTimeout) as info:
        wire.run(ground.Upload(waypoints(2), 1, 1, timeout=0.2, retries=3))
    assert str(info.value) == (
        "upload: no MISSION_REQUEST_INT for item 0 from system 1 after 4 tries (0.2 s each)"
    )
    with pytest.raises(ground.MissionTimeout, match="download: no MISSION_COUNT from system 1"):
        wire.run(ground.Download(1, 1, timeout=0.2, retries=1))


def test_ground_reports_a_refusal_by_name():
    vehicle = MavlinkVehicle(VehicleConfig())
    wire = LossyWire(vehicle, drop=0.0, seed=0)
    bad = [MissionItem(0, 8, 16, x=1.0, y=1.0)]
    with pytest.raises(ground.MissionRejected, match="MAV_MISSION_UNSUPPORTED_FRAME") as info:
        wire.run(ground.Upload(bad, 1, 1))
    assert info.value.result == mavlink.MAV_MISSION_UNSUPPORTED_FRAME
    with pytest.raises(ground.MissionRejected, match="set current 5: mission has 0 items"):
        wire.run(ground.SetCurrent(5, 1, 1))


def test_a_message_that_breaks_a_handler_is_counted_not_raised(vehicle):
    gcs = Gcs(vehicle)
    upload(gcs, waypoints(2))
    command = mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 1, 0, 0, 0, 0, 0, 0
    )
    (decoded,) = gcs.up.decode(gcs.up.encode(command))
    decoded.param1 = "one"  # as if a decoder let garbage through
    assert vehicle.handle(decoded, 0.0, "udp") == []
    assert vehicle.rejections.counts == {"error": 1}
    # The vehicle goes on.
    (current,) = gcs.send(mavlink.MAVLink_mission_set_current_message(1, 1, 1))
    assert current.seq == 1


def test_codec_skips_corrupt_frames_and_joins_split_ones():
    sender, receiver = Codec(1, 1), Codec(255, 190)
    data = sender.encode(MavlinkVehicle().heartbeat())
    corrupt = bytearray(data)
    corrupt[-3] ^= 0xFF  # breaks the checksum
    assert receiver.decode(bytes(corrupt)) == []
    assert receiver.bad_frames == 1
    assert receiver.decode(data[:5]) == []  # half a frame waits for the rest
    (beat,) = receiver.decode(data[5:])
    assert beat.get_type() == "HEARTBEAT"
    assert len(receiver.decode(data + data)) == 2


def test_codec_resynchronises_after_garbage():
    sender, receiver = Codec(255, 190), Codec(1, 1)
    good = sender.encode(mavlink.MAVLink_mission_request_list_message(1, 1, 0))
    # A stray start byte reads as a header declaring 253 bytes: it must not swallow the
    # good frames behind it.
    assert types(receiver.decode(b"\xfd" + good + good)) == ["MISSION_REQUEST_LIST"] * 2
    assert receiver.bad_frames == 1
    # A frame with a broken CRC costs one byte, not the frames after it.
    broken = bytearray(good)
    broken[-1] ^= 0xFF
    assert types(receiver.decode(bytes(broken) + good)) == ["MISSION_REQUEST_LIST"]
    assert receiver.bad_frames == 2
    # A real partial frame still waits for its end.
    assert receiver.decode(good[:7]) == []
    assert types(receiver.decode(good[7:] + good)) == ["MISSION_REQUEST_LIST"] * 2
    assert receiver.bad_frames == 2
