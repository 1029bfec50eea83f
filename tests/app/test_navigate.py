"""The navigation harness: missions flown in the true gyre, the baselines, and the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner import baselines, strategy
from planner.baselines import OracleParams, edge_cost, oracle_path, plan_oracle, plan_unaware
from robots import flows
from robots.boat import MAX_SPEED, BoatState
from swarm import cli
from swarm.app import navigate

START, GOAL = navigate.WALL_PAIR


@pytest.fixture(scope="module")
def gyre() -> flows.SingleGyre:
    return flows.SingleGyre()


def start_state() -> BoatState:
    return BoatState(*START, heading=0.0)


def test_unaware_boat_is_stuck_against_the_wall_current(gyre):
    run = navigate.execute(plan_unaware(start_state(), GOAL), start_state(), gyre, GOAL)
    assert not run.success
    assert run.time_s == pytest.approx(300.0, abs=0.3)
    assert math.dist(run.track[-1], GOAL) > 2.0  # it never got far along the wall
    assert run.motor_on_s == pytest.approx(run.time_s)


def test_oracle_path_respects_the_speed_cap(gyre):
    path = oracle_path(gyre, START, GOAL)
    assert math.isfinite(path.cost)
    assert math.dist(path.points[0], START) < 0.1 and math.dist(path.points[-1], GOAL) < 0.1
    delta = np.diff(path.points, axis=0)
    length = np.linalg.norm(delta, axis=1)
    direction = delta / length[:, None]
    flow = gyre.velocity(0.5 * (path.points[1:] + path.points[:-1]), 0.0)
    water = np.linalg.norm(path.speed[:, None] * direction - flow, axis=1)
    assert np.all(water <= MAX_SPEED + 1e-9)
    assert np.allclose(water, path.water_speed)
    # 16 neighbours: every step is a king or knight move of one 10 cm cell.
    steps = {tuple(s) for s in np.round(delta / 0.1).astype(int)}
    assert steps <= set(baselines.NEIGHBOURS)
    # It uses the flow: far less effort than motoring straight along at full speed.
    assert path.planned_effort < 0.1 * (math.dist(START, GOAL) / MAX_SPEED) * MAX_SPEED**2


def test_edge_cost_minimises_over_ground_speed():
    length = np.array([0.1, 0.1, 0.1])
    direction = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    flow = np.array([[0.1, 0.05], [-0.25, 0.0], [0.15, 0.0]])
    cost, speed, water = edge_cost(length, direction, flow, 0.002, MAX_SPEED)
    assert math.isinf(cost[1])  # 0.25 m/s head-on: no ground speed makes headway
    for k in (0, 2):
        s = np.linspace(1e-3, 0.6, 20001)
        w2 = (s * direction[k, 0] - flow[k, 0]) ** 2 + (s * direction[k, 1] - flow[k, 1]) ** 2
        brute = np.where(w2 <= MAX_SPEED**2, length[k] / s * (0.002 + w2), np.inf)
        assert cost[k] == pytest.approx(brute.min(), rel=1e-3)
        assert water[k] <= MAX_SPEED + 1e-12
        assert speed[k] == pytest.approx(s[np.argmin(brute)], abs=1e-3)


def test_oracle_and_coherent_missions_reach_the_wall_goal(gyre):
    state = start_state()
    oracle = navigate.execute(plan_oracle(gyre, state, GOAL, OracleParams()), state, gyre, GOAL)
    assert oracle.success
    particles = flows.grid_particles(gyre, 45, 30)
    positions = [particles]
    for k in range(150):
        positions.append(flows.step(gyre, positions[-1], float(k), 1.0))
    sets = strategy.SetTracks(np.zeros(len(particles), int), np.stack(positions), np.arange(151.0))
    mission = strategy.plan_coherent(sets, state, GOAL)
    coherent = navigate.execute(
        mission,
        state,
        gyre,
        GOAL,
        escape=strategy.EscapeRule.from_params(strategy.StrategyParams()),
    )
    assert coherent.success
    assert coherent.motor_on_s < 0.5 * coherent.time_s  # most of the way with the motors off
    assert coherent.energy < 0.1 * 12.0  # the stuck unaware boat spends ~12 m^2/s


def test_escape_rule_cuts_a_drift_short(gyre):
    # A drift of 200 s that passes the goal: without the rule the boat drifts past it.
    state = BoatState(0.5, 0.3)
    goal = (0.3, 1.5)  # up the left wall, where the current runs north
    drift = [
        strategy.local_item(0, strategy.NAV_LOITER_TIME, (0.5, 0.3), (200.0, 0, 0.25, 0)),
        strategy.local_item(1, strategy.NAV_WAYPOINT, goal, (0.0, 0.15, 0, 0)),
    ]
    rule = strategy.EscapeRule()
    with_rule = navigate.execute(drift, state, gyre, goal, escape=rule, deadline=150.0)
    without = navigate.execute(drift, state, gyre, goal, deadline=150.0)
    assert with_rule.success and with_rule.motor_on_s > 0
    assert with_rule.time_s < without.time_s


def test_make_pairs_are_seeded_and_spread(gyre):
    a = navigate.make_pairs(20, np.random.default_rng(1), gyre)
    b = navigate.make_pairs(20, np.random.default_rng(1), gyre)
    assert a == b and a[0] == navigate.WALL_PAIR
    for start, goal in a[1:]:
        assert math.dist(start, goal) >= 1.5
        for x, y in (start, goal):
            assert 0.3 <= x <= 4.2 and 0.3 <= y <= 2.7


def test_quick_cli_writes_results_and_figure(tmp_path, capsys):
    out, figure = tmp_path / "nav.json", tmp_path / "nav.png"
    code = cli.main(["navigate", "--quick", "--out", str(out), "--figure", str(figure)])
    assert code == 0
    printed = capsys.readouterr().out.splitlines()  # the README's table, rounded
    assert printed[0].startswith("| planner | success | median energy E (m^2/s) |")
    assert [line.split(" | ")[0] for line in printed[2:5]] == [
        "| coherent",
        "| unaware",
        "| oracle",
    ]
    assert all(len(cell.split(".")[-1]) <= 3 for cell in printed[2].split(" | ")[1:-1])
    assert printed[-2:] == [f"wrote {out}", f"wrote {figure}"]
    assert "{" not in "\n".join(printed)  # no Python reprs
    result = json.loads(out.read_text())
    assert result["pairs"] == 6 and len(result["per_pair"]) == 6
    assert set(result["planners"]) == {"coherent", "unaware", "oracle"}
    for stats in result["planners"].values():
        assert set(stats) == {"success_rate", "energy_median", "motor_on_s_median", "time_s_median"}
        assert 0.0 <= stats["success_rate"] <= 1.0
    wall = result["per_pair"][0]
    assert wall["start"] == list(START) and not wall["unaware"]["success"]
    assert wall["coherent"]["success"]  # where the unaware boat fails
    assert result["settings"]["sigma"] == 1.25 and result["settings"]["n_sets"] == 3
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_refuses_bad_counts(tmp_path):
    assert cli.main(["navigate", "--quick", "--pairs", "0", "--out", str(tmp_path / "x")]) == 2
