"""robots.mission_runner on its own: the boat's mission executor, no MAVLink transport (the
protocol around it is tested in test_mavlink_vehicle.py)."""

from __future__ import annotations

import pytest

from robots import boat, flows
from robots.boat import BoatLimits, BoatState
from robots.mavlink_vehicle import VehicleConfig
from robots.mission_runner import (
    DO_CHANGE_SPEED,
    NAV_WAYPOINT,
    GeoOrigin,
    MissionRunner,
    Phase,
    RunnerConfig,
)
from swarm.wire.mavlink import MISSION_FRAME, MissionItem, mavlink

ORIGIN = GeoOrigin(39.9522, -75.1932)
LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
STILL = flows.SingleGyre(amplitude=0.0)


def test_flat_earth_map_round_trips():
    for east, north in [(0.0, 0.0), (4.5, 3.0), (-1000.0, 2500.0)]:
        lat, lon = ORIGIN.to_global(east, north)
        assert ORIGIN.to_local(lat, lon) == pytest.approx((east, north), abs=1e-9)
    lat, _ = ORIGIN.to_global(0.0, 111.32)  # ~111 km per degree of latitude
    assert (lat - ORIGIN.lat) * 1e3 == pytest.approx(1.0, rel=0.01)
    with pytest.raises(ValueError, match="latitude"):
        GeoOrigin(95.0, 0.0)


def test_a_runner_flies_its_mission_without_a_vehicle():
    config = RunnerConfig(limits=BoatLimits(max_speed=0.15))
    runner = MissionRunner(config)
    runner.load(
        [
            MissionItem(0, MISSION_FRAME, DO_CHANGE_SPEED, (1, 0.5, -1, 0)),  # above the limit
            MissionItem(1, LOCAL_NED, NAV_WAYPOINT, (0, 0.1, 0, 0), 1.0, 1.0),  # x north
        ]
    )
    assert runner.phase is Phase.GOING
    state, reached = BoatState(0.5, 1.0), []
    for _ in range(200):
        command, now_reached = runner.update(state)
        reached += now_reached
        if runner.phase is Phase.COMPLETE:
            break
        state = boat.step(state, command, STILL, state.t, 0.1, config.limits)
    assert reached == [1] and runner.phase is Phase.COMPLETE
    assert runner.cruise_speed == 0.15  # the speed change, capped at the boat's top speed
    assert boat.distance(state, (1.0, 1.0)) <= 0.1
    assert runner.update(state) == (boat.DRIFT, [])  # done: motors off
    with pytest.raises(ValueError, match="outside the mission"):
        runner.jump(2)


def test_the_vehicle_config_is_a_runner_config_and_checks_its_fields():
    assert isinstance(VehicleConfig(), RunnerConfig)
    with pytest.raises(ValueError, match="acceptance_radius must be a positive number"):
        RunnerConfig(acceptance_radius=0.0)
    with pytest.raises(ValueError, match="cruise_speed must be a positive number"):
        VehicleConfig(cruise_speed=-1.0)
    with pytest.raises(ValueError, match="item_timeout must be a positive number"):
        VehicleConfig(item_timeout=0.0)
    with pytest.raises(TypeError):
        VehicleConfig(2)  # keywords only: its fields are not in their old order
