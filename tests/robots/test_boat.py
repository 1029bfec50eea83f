"""The boat without MAVLink: speed and turn-rate caps, drifting with the water, the energy
integrals, the walls, and waypoint pursuit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots import boat, flows
from robots.boat import DRIFT, BoatLimits, BoatState, Command, Pursuit, pursue, step

STILL = flows.SingleGyre(amplitude=0.0)  # the tank with the cylinders off
TANK = flows.SingleGyre()
DT = 0.1


def run(state: BoatState, command: Command, flow: flows.Flow, steps: int, dt: float = DT):
    for _ in range(steps):
        state = step(state, command, flow, state.t, dt)
    return state


def test_in_still_water_the_boat_goes_straight_at_its_speed():
    state = run(BoatState(1.0, 1.0, heading=0.0), Command(0.1, 0.0), STILL, 20)
    assert state.x == pytest.approx(1.0 + 0.1 * 2.0, abs=1e-12)
    assert state.y == pytest.approx(1.0, abs=1e-12)
    assert state.t == pytest.approx(2.0)
    assert (state.vx, state.vy) == pytest.approx((0.1, 0.0))


@pytest.mark.parametrize(
    ("asked", "expected"),
    [(1.0, boat.MAX_SPEED), (0.2, 0.2), (-0.3, 0.0)],
    ids=["too-fast", "top-speed", "no-reverse"],
)
def test_forward_speed_is_capped_to_0_to_max(asked, expected):
    state = run(BoatState(1.0, 1.5, heading=math.pi / 2), Command(asked, 0.0), STILL, 10)
    assert state.y - 1.5 == pytest.approx(expected * 1.0, abs=1e-12)
    assert state.x == pytest.approx(1.0, abs=1e-12)


def test_turn_rate_is_capped():
    limits = BoatLimits(max_speed=0.2, max_turn_rate=0.5)
    state = step(BoatState(2.0, 1.5, heading=0.0), Command(0.0, 10.0), STILL, 0.0, 1.0, limits)
    assert state.heading == pytest.approx(0.5)
    state = step(state, Command(0.0, -10.0), STILL, 1.0, 0.4, limits)
    assert state.heading == pytest.approx(0.3)
    # Turning on the spot moves nothing but the heading.
    assert (state.x, state.y) == pytest.approx((2.0, 1.5))


def test_a_constant_turn_draws_a_circle():
    # speed u, turn rate w: a circle of radius u / w, back at the start after 2 pi / w.
    u, w = 0.2, 0.5
    period = 2 * math.pi / w
    steps = 400
    state = run(BoatState(2.25, 1.0, 0.0), Command(u, w), STILL, steps, period / steps)
    assert (state.x, state.y) == pytest.approx((2.25, 1.0), abs=1e-6)
    half = run(BoatState(2.25, 1.0, 0.0), Command(u, w), STILL, steps // 2, period / steps)
    assert (half.x, half.y) == pytest.approx((2.25, 1.0 + 2 * u / w), abs=1e-6)


@pytest.mark.parametrize("start", [(0.6, 0.4), (2.0, 2.5), (4.0, 1.5)], ids=str)
def test_motors_off_the_boat_drifts_exactly_with_the_water(start):
    state = BoatState(*start, heading=1.0)
    point = np.array([start])
    for i in range(30):
        state = step(state, DRIFT, TANK, i * DT, DT)
        point = flows.step(TANK, point, i * DT, DT)
    np.testing.assert_allclose(state.position, point[0], rtol=0, atol=1e-12)
    assert state.heading == pytest.approx(1.0)
    assert state.effort == state.drag_work == state.motor_time == 0.0
    # Asking for speed with the motors off changes nothing.
    ignored = step(BoatState(*start), Command(0.2, 1.0, motors=False), TANK, 0.0, DT)
    drifted = step(BoatState(*start), DRIFT, TANK, 0.0, DT)
    assert ignored == drifted


def test_velocity_adds_the_flow_to_the_boats_own():
    start = BoatState(2.25, 0.3, heading=math.pi / 2)  # near the bottom wall, pointing north
    flow_there = TANK.velocity([[2.25, 0.3]], 0.0)[0]
    moved = step(start, Command(0.1, 0.0), TANK, 0.0, 1e-3)
    assert (moved.vx, moved.vy) == pytest.approx((flow_there[0], flow_there[1] + 0.1), rel=1e-3)


def test_energy_integrals_count_speed_through_the_water_only():
    command = Command(0.15, 0.2)
    still = run(BoatState(1.0, 1.0), command, STILL, 50)
    moving = run(BoatState(1.0, 1.0), command, TANK, 50)
    duration = 50 * DT
    for state in (still, moving):
        assert state.effort == pytest.approx(0.15**2 * duration)
        assert state.drag_work == pytest.approx(0.15**3 * duration)
        assert state.motor_time == pytest.approx(duration)
    # Turning on the spot spends motor time but no effort through the water.
    spun = run(BoatState(1.0, 1.0), Command(0.0, 1.0), TANK, 10)
    assert spun.effort == 0.0 and spun.motor_time == pytest.approx(1.0)
    # The integral over a mixed run: 2 s at 0.2 m/s, 3 s drifting, 1 s at 0.1 m/s.
    state = run(BoatState(1.0, 1.0), Command(0.2), TANK, 20)
    state = run(state, DRIFT, TANK, 30)
    state = run(state, Command(0.1), TANK, 10)
    assert state.effort == pytest.approx(0.2**2 * 2 + 0.1**2 * 1)
    assert state.motor_time == pytest.approx(3.0)
    assert state.t == pytest.approx(6.0)


def test_the_walls_stop_the_boat():
    state = run(BoatState(4.4, 1.5, heading=0.0), Command(0.2), STILL, 20)
    assert state.x == 4.5
    state = run(BoatState(1.0, 0.05, heading=-math.pi / 2), Command(0.2), STILL, 5)
    assert state.y == 0.0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"speed": math.nan}, "speed must be finite"),
        ({"turn_rate": math.inf}, "turn_rate must be finite"),
    ],
)
def test_bad_commands_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Command(**kwargs)


def test_bad_states_and_steps_are_refused():
    with pytest.raises(ValueError, match="x must be finite"):
        BoatState(math.nan, 0.0)
    with pytest.raises(ValueError, match="dt must be non-negative"):
        step(BoatState(1.0, 1.0), DRIFT, STILL, 0.0, -0.1)
    with pytest.raises(ValueError, match="max_speed must be non-negative"):
        BoatLimits(max_speed=-1.0)
    with pytest.raises(ValueError, match="min_lookahead"):
        Pursuit(min_lookahead=2.0, max_lookahead=1.0)


def test_heading_is_kept_in_minus_pi_to_pi():
    state = run(BoatState(2.0, 1.5, heading=3.0), Command(0.0, 1.0), STILL, 10)
    assert -math.pi <= state.heading < math.pi
    assert state.heading == pytest.approx(4.0 - 2 * math.pi)


def test_pursuit_turns_first_when_pointing_away():
    state = BoatState(1.0, 1.0, heading=math.pi)  # pointing west, target east
    command = pursue(state, (3.0, 1.0))
    assert command.speed == pytest.approx(0.0, abs=1e-12)
    assert abs(command.turn_rate) == pytest.approx(boat.MAX_TURN_RATE)
    ahead = pursue(BoatState(1.0, 1.0, heading=0.0), (3.0, 1.0))
    assert ahead.speed == pytest.approx(boat.MAX_SPEED)
    assert ahead.turn_rate == pytest.approx(0.0)


def test_pursuit_steers_at_a_carrot_on_the_leg():
    # The boat is 0.5 m off the leg (1, 1) -> (4, 1): it aims back at the line, ahead.
    state = BoatState(2.0, 1.5, heading=0.0)
    point = boat.carrot(state, (4.0, 1.0), (1.0, 1.0), 0.3)
    assert point == pytest.approx((2.3, 1.0))
    assert pursue(state, (4.0, 1.0), previous=(1.0, 1.0)).turn_rate < 0  # clockwise, to the line
    # Within the lookahead of the target it aims at the target itself.
    assert boat.carrot(BoatState(3.9, 1.0), (4.0, 1.0), (1.0, 1.0), 0.3) == (4.0, 1.0)


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, math.pi, -2.0])
def test_pursuit_reaches_a_waypoint_in_still_water(heading):
    state, target = BoatState(0.5, 0.5, heading), (3.5, 2.5)
    for _ in range(600):
        if boat.distance(state, target) <= boat.ACCEPTANCE_RADIUS:
            break
        state = step(state, pursue(state, target, previous=(0.5, 0.5)), STILL, state.t, DT)
    assert boat.distance(state, target) <= boat.ACCEPTANCE_RADIUS
    # About the straight-line time at top speed, plus the turn.
    straight = math.hypot(3.0, 2.0) / boat.MAX_SPEED
    assert state.t < straight + math.pi / boat.MAX_TURN_RATE + 2.0


# --------------------------------------------------------------------------------------
# The pure parts of `swarm boat`


def test_system_id_defaults_to_a_numeric_boat_id():
    from swarm.wire.mavlink import default_system_id

    assert default_system_id("7") == 7
    assert default_system_id("north-1") == 1
    assert default_system_id("300") == 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--id", "a/b"], "forbidden characters"),
        (["--id", "1", "--system-id", "300"], "system_id must be an integer in"),
        (["--id", "1", "--dt", "0"], "--dt must be positive"),
        (["--id", "1", "--origin", "95", "0"], "latitude"),
        (["--id", "1", "--max-turn-rate", "-1"], "max_turn_rate must be non-negative"),
    ],
    ids=["bad-id", "system-id", "dt", "origin", "turn-rate"],
)
def test_swarm_boat_refuses_bad_arguments(argv, message, caplog):
    import argparse

    from robots.boat_node import add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert run(parser.parse_args(argv)) == 2
    assert message in caplog.text
