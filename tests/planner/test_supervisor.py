"""planner.supervisor: a boat's telemetry, through real MAVLink bytes, judged as the
planner judges it (reached, failed, when to end a drift)."""

import math

import numpy as np
import pytest

from planner import baselines, strategy
from planner.supervisor import MissionSupervisor, Telemetry, TelemetryReader
from robots import flows
from robots.boat import BoatState
from robots.boat_node import tick
from robots.mavlink_vehicle import MavlinkVehicle, VehicleConfig
from swarm.app import navigate
from swarm.wire.links import Codec
from swarm.wire.mavlink import mavlink

DT = 0.2


class FlownBoat:
    """A simulated boat whose every outbound message goes through MAVLink bytes to a
    TelemetryReader; the vehicle's clock is the boat's simulated one."""

    def __init__(self, start: BoatState, mission, flow=None):
        # One position report per tick: the vehicle's timers run on the simulated clock.
        self.vehicle = MavlinkVehicle(VehicleConfig(system_id=1, position_period=DT / 2))
        self.vehicle.runner.load(mission)
        self.state, self.flow = start, flow or flows.SingleGyre()
        self.codec, self.ground = Codec(1, 1), Codec(255, 190)
        self.reader = TelemetryReader(system=1)

    def step(self) -> Telemetry | None:
        self.reported = self.state
        self.state, out = tick(self.vehicle, self.state, self.flow, self.state.t, DT)
        latest = None
        for msg in self.ground.decode(self.codec.encode_all([o.message for o in out])):
            latest = self.reader.feed(msg) or latest
        return latest

    def set_current(self, seq: int) -> None:
        self.vehicle.handle(
            mavlink.MAVLink_mission_set_current_message(1, 1, seq), self.state.t, "test"
        )


def fly(boat: FlownBoat, supervisor: MissionSupervisor, limit_s: float = 400.0) -> list[int]:
    jumps = []
    first = None
    while first is None:
        first = boat.step()
    supervisor.begin(boat.vehicle.mission, first)
    while not supervisor.final and boat.state.t < limit_s:
        telemetry = boat.step()
        if telemetry is not None and (jump := supervisor.observe(telemetry)) is not None:
            jumps.append(jump)
            boat.set_current(jump)
    return jumps


def test_reader_turns_mavlink_into_tank_coordinates_and_accounting():
    start = BoatState(1.0, 2.0, math.pi / 2)
    boat = FlownBoat(start, baselines.plan_unaware(start, (1.0, 2.8)))
    reports = [t for t in (boat.step() for _ in range(20)) if t is not None]
    assert len(reports) >= 10
    last, reported = reports[-1], boat.reported  # the state before the tick's step
    assert (last.t, last.x, last.y) == pytest.approx((reported.t, reported.x, reported.y))
    assert (last.vx, last.vy) == pytest.approx((reported.vx, reported.vy), abs=1e-6)
    assert last.y > 2.0  # it heads north (tank y), whatever the current does to x
    assert last.heading == pytest.approx(reported.heading, abs=0.01)
    assert last.effort > 0 and last.motor_s > 0
    assert last.current == 0 and last.mission_state == mavlink.MISSION_STATE_ACTIVE


def test_reader_waits_for_the_whole_group_and_ignores_other_systems():
    reader = TelemetryReader(system=1)
    position = mavlink.MAVLink_local_position_ned_message(0, 2.0, 1.0, 0, 0.1, 0.2, 0)
    position._header.srcSystem = 1
    assert reader.feed(position) is None
    effort = mavlink.MAVLink_named_value_float_message(0, b"effort", 0.5)
    effort._header.srcSystem = 1
    assert reader.feed(effort) is None
    other = mavlink.MAVLink_named_value_float_message(0, b"sim_t", 9.0)
    other._header.srcSystem = 2
    assert reader.feed(other) is None
    sim_t = mavlink.MAVLink_named_value_float_message(0, b"sim_t", 3.0)
    sim_t._header.srcSystem = 1
    telemetry = reader.feed(sim_t)
    assert telemetry == Telemetry(3.0, 1.0, 2.0, 0.2, 0.1, 0.0, 0.5, 0.0)


def test_coherent_mission_flown_through_mavlink_matches_the_benchmark_executor():
    """The supervisor's escape, fed by telemetry, does what navigate.execute does."""
    truth = flows.SingleGyre()
    model = truth.perturbed(np.random.default_rng(7))
    sets, _ = navigate.coherent_sets(model, np.random.default_rng(1), particles=1200, steps=60)
    start_xy, goal = navigate.WALL_PAIR
    start = BoatState(*start_xy, 0.0)
    mission = strategy.plan_coherent(sets, start, goal)
    rule = strategy.EscapeRule.from_params(strategy.StrategyParams())
    expected = navigate.execute(mission, start, truth, goal, escape=rule, dt=DT)
    assert expected.success  # the known outcome of this seeded pair

    boat = FlownBoat(start, mission, truth)
    supervisor = MissionSupervisor("1", "coherent", goal, escape=rule)
    jumps = fly(boat, supervisor)
    assert supervisor.state == "reached", supervisor.detail
    assert jumps == [2]  # the drift (item 1) ended once, to the escape (item 2)
    status = supervisor.status()
    assert status.time_s == pytest.approx(expected.time_s, abs=5.0)
    assert status.effort == pytest.approx(expected.energy, rel=0.3)
    assert status.motor_s < 0.25 * status.time_s
    np.testing.assert_allclose(status.waypoints[-1], goal)


def test_unaware_boat_against_the_wall_current_fails_at_the_deadline():
    start_xy, goal = navigate.WALL_PAIR
    start = BoatState(*start_xy, 0.0)
    boat = FlownBoat(start, baselines.plan_unaware(start, goal))
    supervisor = MissionSupervisor("2", "unaware", goal, deadline=60.0)
    assert fly(boat, supervisor) == []
    assert supervisor.state == "failed" and "60 s" in supervisor.detail
    status = supervisor.status()
    assert status.time_s == pytest.approx(60.0, abs=0.5)
    assert status.motor_s == pytest.approx(status.time_s, abs=0.5)


def telemetry(t, x=0.0, effort=0.0, motor=0.0, **kw):
    return Telemetry(t, x, 0.0, 0.0, 0.0, 0.0, effort, motor, **kw)


def test_a_restarted_boat_keeps_its_totals_and_lost_then_back_resumes():
    supervisor = MissionSupervisor("1", "unaware", (10.0, 0.0), deadline=100.0)
    mission = baselines.plan_unaware(BoatState(0, 0), (10.0, 0.0))
    supervisor.begin(mission, telemetry(5.0))
    supervisor.observe(telemetry(25.0, x=2.0, effort=1.0, motor=20.0))
    supervisor.lost("presence token gone")
    assert supervisor.state == "lost" and supervisor.observe(telemetry(26.0)) is None
    # Back, with its clock and counters from zero: the account carries on.
    supervisor.begin(mission, telemetry(0.0, x=2.0))
    supervisor.observe(telemetry(10.0, x=3.0, effort=0.5, motor=10.0))
    status = supervisor.status()
    assert (status.time_s, status.effort, status.motor_s) == pytest.approx((30.0, 1.5, 30.0))
    assert status.state == "running"
    supervisor.observe(telemetry(90.0, x=4.0, effort=4.0, motor=90.0))
    assert supervisor.state == "failed"  # 20 + 90 s > 100 s deadline
    supervisor.lost("gone again")
    assert supervisor.state == "failed"  # a final outcome stays


def test_give_up_ends_an_unfinished_mission_only():
    supervisor = MissionSupervisor("1", "unaware", (1.0, 0.0), radius=0.2)
    mission = baselines.plan_unaware(BoatState(0, 0), (1.0, 0.0))
    supervisor.begin(mission, telemetry(0.0, x=0.9))
    assert supervisor.state == "reached"
    supervisor.give_up("planner stopped")
    assert supervisor.state == "reached"
    other = MissionSupervisor("2", "unaware", (1.0, 0.0))
    other.give_up("planner stopped")
    assert (other.state, other.detail) == ("failed", "planner stopped")
    assert other.status().track.shape == (0, 2)
