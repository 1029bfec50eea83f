"""The coherent strategy: missions from coherent sets, as MAVLink items, and the escape rule.

The sets here are built from the true tank gyre (tracks by RK4, labels by stream-function
level: rings of the gyre), so the tests are fast and need no estimator fit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import strategy
from planner.strategy import EscapeRule, SetTracks, StrategyParams, choose_drift, plan_coherent
from robots import flows
from robots.boat import BoatState
from swarm.wire.mavlink import mavlink

WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
START, GOAL = (0.5, 0.3), (4.0, 0.3)


@pytest.fixture(scope="module")
def gyre() -> flows.SingleGyre:
    return flows.SingleGyre()


@pytest.fixture(scope="module")
def sets(gyre) -> SetTracks:
    particles = flows.grid_particles(gyre, 45, 30)
    positions = [particles]
    for k in range(150):
        positions.append(flows.step(gyre, positions[-1], float(k), 1.0))
    psi = gyre.stream_function(particles, 0.0)
    labels = np.digitize(psi / psi.max(), [0.35, 0.7])  # outer ring 0 ... core 2
    return SetTracks(labels, np.stack(positions), np.arange(151.0))


def test_wall_pair_mission_is_waypoint_drift_escape(sets):
    items = plan_coherent(sets, BoatState(*START), GOAL)
    assert [item.command for item in items] == [WAYPOINT, LOITER_TIME, WAYPOINT]
    assert all(item.frame == strategy.LOCAL_NED for item in items)
    assert [item.seq for item in items] == [0, 1, 2]
    entry, drift_at, goal = strategy.mission_positions(items)
    assert entry == drift_at
    assert goal == pytest.approx(GOAL)
    assert math.dist(entry, START) <= StrategyParams().reach
    # MAV_FRAME_LOCAL_NED: x is north (tank y), y is east (tank x).
    assert (items[2].x, items[2].y) == pytest.approx((GOAL[1], GOAL[0]))
    plan = choose_drift(sets, START, GOAL, StrategyParams())
    assert items[1].params[0] == pytest.approx(
        strategy.drift_timeout(plan.drift_time, StrategyParams())
    )
    assert plan.drift_time > 20.0  # the gyre carries the boat round the tank, not straight along
    # The predicted drift end is within the escape radius of the goal, on the chosen track.
    assert math.dist(plan.drift_end, GOAL) <= StrategyParams().escape_radius


def test_the_entry_lies_inside_its_set(sets):
    params = StrategyParams()
    plan = choose_drift(sets, START, GOAL, params)
    near = np.linalg.norm(sets.reference - np.asarray(plan.entry), axis=1) <= params.interior_radius
    assert np.mean(sets.labels[near] == plan.label) >= params.interior_fraction


def test_a_close_goal_is_a_single_escape_waypoint(sets):
    items = plan_coherent(sets, BoatState(2.0, 1.5), (2.2, 1.6))
    assert [item.command for item in items] == [WAYPOINT]
    assert items[0].current


def test_no_reachable_set_means_straight_at_the_goal(sets):
    plan = choose_drift(sets, START, GOAL, StrategyParams(reach=0.0))
    assert plan.particle is None and plan.entry is None


def test_unobserved_samples_never_end_a_drift(sets):
    positions = np.array(sets.positions)
    positions[1:, :, :] = np.nan  # nothing seen after the reference
    blind = SetTracks(sets.labels, positions, sets.times)
    assert choose_drift(blind, START, GOAL, StrategyParams()).particle is None


@pytest.mark.parametrize(
    ("labels", "positions", "times"),
    [
        pytest.param(np.zeros(3), np.zeros((2, 3, 3)), np.arange(2.0), id="3-d-points"),
        pytest.param(np.zeros(4), np.zeros((2, 3, 2)), np.arange(2.0), id="label-count"),
        pytest.param(np.zeros(3), np.zeros((2, 3, 2)), np.array([1.0, 0.0]), id="time-order"),
        pytest.param(np.zeros(3), np.full((2, 3, 2), np.nan), np.arange(2.0), id="nan-reference"),
    ],
)
def test_set_tracks_refuse_bad_input(labels, positions, times):
    with pytest.raises(ValueError):
        SetTracks(labels, positions, times)


def test_set_tracks_are_read_only(sets):
    with pytest.raises(ValueError):
        sets.positions[0, 0, 0] = 1.0


def test_params_are_checked():
    with pytest.raises(ValueError, match="reach"):
        StrategyParams(reach=-1.0)
    with pytest.raises(ValueError, match="speed"):
        StrategyParams(speed=0.0)


@pytest.mark.parametrize(
    ("position", "velocity", "expected"),
    [
        pytest.param((3.7, 0.3), (0.0, -0.2), False, id="too-far"),
        pytest.param((3.6, 0.3), (0.15, 0.0), True, id="upstream-within-radius"),
        pytest.param((4.3, 0.3), (0.25, 0.0), False, id="swept-past-against-current"),
        pytest.param((3.3, 0.6), (-0.05, -0.05), True, id="closest-approach-in-outer-ring"),
        pytest.param((3.3, 0.6), (0.1, -0.05), False, id="still-closing-in-outer-ring"),
        # Closing at ~0.03 m/s, under min_closing: the drift is mostly carrying it sideways.
        pytest.param((3.3, 0.6), (0.03, 0.0), True, id="closing-slowly-in-outer-ring"),
    ],
)
def test_escape_rule(position, velocity, expected):
    state = BoatState(*position, vx=velocity[0], vy=velocity[1])
    assert EscapeRule().should_escape(state, GOAL) is expected
