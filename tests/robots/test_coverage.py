"""robots.coverage: the motion limits hold, claims push targets apart, the need map puts
need where it is."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robots import coverage

BOUNDS = ((0.0, 2.0), (0.0, 1.0))
MOTION = coverage.Motion(width=0.4, height=0.2, max_speed=0.5, max_turn_rate=math.pi)


@pytest.mark.parametrize("period_x", [None, 2.0], ids=["walls", "periodic_x"])
def test_random_flights_respect_speed_turn_and_the_domain(period_x):
    rng = np.random.default_rng(7)
    state = coverage.ViewState(1.0, 0.5, heading=0.3)
    dt = 0.1
    (xlo, xhi), (ylo, yhi) = coverage.centre_range(BOUNDS, MOTION)
    for _ in range(500):
        target = (rng.uniform(-1, 3), rng.uniform(-1, 2))  # some outside the domain
        new = coverage.step_towards(state, target, MOTION, dt, BOUNDS, period_x)
        dx, dy = coverage.displacement(state.centre, new.centre, period_x)
        assert math.hypot(dx, dy) <= MOTION.max_speed * dt + 1e-12
        turn = (new.heading - state.heading + math.pi) % (2 * math.pi) - math.pi
        assert abs(turn) <= MOTION.max_turn_rate * dt + 1e-12
        assert ylo - 1e-12 <= new.y <= yhi + 1e-12
        if period_x is None:
            assert xlo - 1e-12 <= new.x <= xhi + 1e-12
        else:
            assert 0.0 <= new.x < 2.0
        assert new.flown == pytest.approx(state.flown + dt)
        state = new


def test_it_reaches_a_target_and_stays():
    state = coverage.ViewState(0.3, 0.2, heading=math.pi)  # facing away
    for _ in range(200):
        state = coverage.step_towards(state, (1.5, 0.7), MOTION, 0.1, BOUNDS)
    assert state.centre == pytest.approx((1.5, 0.7), abs=1e-9)


def test_the_short_way_round_a_periodic_axis():
    state = coverage.ViewState(1.9, 0.5, heading=0.0)
    new = coverage.step_towards(state, (0.1, 0.5), MOTION, 0.1, BOUNDS, period_x=2.0)
    assert new.x == pytest.approx(1.95)  # east through the seam, not west across the domain


def test_out_of_battery_it_neither_moves_nor_sees():
    motion = coverage.Motion(0.4, 0.2, 0.5, math.pi, endurance=1.0)
    state = coverage.ViewState(1.0, 0.5)
    for _ in range(10):
        state = coverage.step_towards(state, (1.8, 0.8), motion, 0.1, BOUNDS)
    assert coverage.aloft(state, motion)  # exactly the endurance: still aloft
    state = coverage.step_towards(state, (1.8, 0.8), motion, 0.1, BOUNDS)
    assert not coverage.aloft(state, motion)
    assert coverage.step_towards(state, (0.2, 0.2), motion, 0.1, BOUNDS) == state


def test_bad_limits_and_steps_are_refused():
    with pytest.raises(ValueError, match="max_speed must be a positive number"):
        coverage.Motion(0.4, 0.2, 0.0, 1.0)
    with pytest.raises(ValueError, match="dt must be positive"):
        coverage.step_towards(coverage.ViewState(1, 0.5), (1, 0.5), MOTION, 0.0, BOUNDS)
    with pytest.raises(ValueError, match="age must be >= 0"):
        coverage.particle_need(None, np.array([-1.0]), None)


def test_inside_wraps_a_periodic_x():
    points = np.array([[0.05, 0.5], [1.95, 0.5], [1.0, 0.5], [np.nan, 0.5]])
    assert coverage.inside(points, (0.0, 0.5), MOTION, period_x=2.0).tolist() == [
        True, True, False, False,
    ]  # fmt: skip
    assert coverage.inside(points, (0.0, 0.5), MOTION).tolist() == [True, False, False, False]


def test_need_grows_with_age_uncertainty_and_boundary():
    age = np.array([0.0, 1.0, 10.0, np.inf])
    need = coverage.particle_need(None, age, None)
    assert need[0] == 0.0 and np.all(np.diff(need) > 0) and need[-1] == 1.0
    confident = coverage.particle_need(np.ones(4), age, None)
    unsure = coverage.particle_need(np.zeros(4), age, None)
    assert np.allclose(unsure - confident, 1.0)
    with_boundary = coverage.particle_need(np.ones(4), age, np.full(4, 0.5))
    assert np.allclose(with_boundary - confident, 0.5)


def test_boundary_fraction_is_high_only_between_sets():
    rng = np.random.default_rng(3)
    points = rng.uniform([0, 0], [2, 1], size=(2000, 2))
    labels = (points[:, 0] > 1.0).astype(int)
    fraction = coverage.boundary_fraction(labels, coverage.neighbour_index(points))
    near = np.abs(points[:, 0] - 1.0) < 0.01
    far = np.abs(points[:, 0] - 1.0) > 0.2
    assert fraction[near].mean() > 0.3 and fraction[far].max() == 0.0


def test_the_window_of_highest_need_is_where_the_needy_particles_are():
    rng = np.random.default_rng(5)
    grid = coverage.Grid(BOUNDS, 40, 20)
    positions = rng.uniform([0, 0], [2, 1], size=(3000, 2))
    need = np.where(
        (np.abs(positions[:, 0] - 1.6) < 0.1) & (np.abs(positions[:, 1] - 0.3) < 0.05), 1.0, 0.01
    )
    window = coverage.window_scores(coverage.need_map(positions, need, grid), grid, MOTION)
    assert coverage.need_map(positions, need, grid).sum() == pytest.approx(need.sum())
    target = coverage.choose_target(
        coverage.ViewState(1.6, 0.3), window, grid, MOTION, np.empty((0, 2))
    )
    assert target == pytest.approx((1.6, 0.3), abs=0.06)


def test_claim_overlap_is_the_shared_area_fraction():
    claims = np.array([[1.0, 0.5]])
    candidates = np.array([[1.0, 0.5], [1.2, 0.5], [1.0, 0.6], [1.5, 0.5], [0.1, 0.5]])
    overlap = coverage.claim_overlap(candidates, claims, MOTION)
    assert overlap.tolist() == pytest.approx([1.0, 0.5, 0.5, 0.0, 0.0])
    periodic = coverage.claim_overlap(np.array([[1.9, 0.5]]), np.array([[0.1, 0.5]]), MOTION, 2.0)
    assert periodic.tolist() == pytest.approx([0.5])
    assert coverage.claim_overlap(candidates, np.empty((0, 2)), MOTION).tolist() == [0.0] * 5


def test_a_claimed_target_sends_the_second_observer_elsewhere():
    grid = coverage.Grid(BOUNDS, 40, 20)
    rng = np.random.default_rng(11)
    positions = rng.uniform([0, 0], [2, 1], size=(4000, 2))

    def hot(cx: float, cy: float, weight: float) -> np.ndarray:
        return weight * (
            (np.abs(positions[:, 0] - cx) < 0.15) & (np.abs(positions[:, 1] - cy) < 0.08)
        )

    need = 0.01 + hot(0.6, 0.3, 1.0) + hot(1.4, 0.7, 0.8)  # the best spot, and a second one
    window = coverage.window_scores(coverage.need_map(positions, need, grid), grid, MOTION)
    state = coverage.ViewState(1.0, 0.5)
    alone = coverage.choose_target(state, window, grid, MOTION, np.empty((0, 2)))
    assert alone == pytest.approx((0.6, 0.3), abs=0.1)  # the window covers the spot
    second = coverage.choose_target(state, window, grid, MOTION, np.array([alone]))
    assert second == pytest.approx((1.4, 0.7), abs=0.1)
    no_penalty = coverage.Policy(penalty=0.0)
    same = coverage.choose_target(state, window, grid, MOTION, np.array([alone]), no_penalty)
    assert same == alone


def test_the_static_layout_is_one_centre_per_cell():
    assert coverage.static_layout(BOUNDS, MOTION, 2, 2) == [
        (0.5, 0.25), (1.5, 0.25), (0.5, 0.75), (1.5, 0.75),
    ]  # fmt: skip


def close(actual, expected) -> None:
    np.testing.assert_allclose(np.asarray(actual, float), np.asarray(expected, float), atol=1e-12)


def test_wrapped_difference_goes_the_short_way_round_and_into_domain_wraps_and_clips():
    a = np.array([[19.5, 0.0], [1.0, 0.0], [5.0, 1.0]])
    b = np.array([[0.5, 1.0], [19.0, -1.0], [7.0, 0.0]])
    close(coverage.wrapped_difference(a, b, 20.0), [[1.0, 1.0], [-2.0, -1.0], [2.0, -1.0]])
    close(coverage.wrapped_difference(a, b)[0], [-19.0, 1.0])
    bounds = ((0.0, 20.0), (-3.0, 3.0))
    moved = coverage.into_domain(np.array([[-0.5, 4.0], [41.0, -5.0], [20.0, 0.0]]), bounds, 20.0)
    close(moved, [[19.5, 3.0], [1.0, -3.0], [0.0, 0.0]])
    walls = coverage.into_domain(np.array([[-0.5, 0.5], [2.5, 1.5]]), BOUNDS)
    close(walls, [[0.0, 0.5], [2.0, 1.0]])


def test_observe_measures_a_velocity_only_along_a_track():
    tracks = coverage.seed_tracks(np.array([[1.9, 0.5], [1.0, 0.5], [0.5, 0.5]]))
    assert np.all(np.isinf(tracks.age(0.0))) and not tracks.seen.any()
    # At t = 0.1 the first two are seen: one crossed the periodic seam.
    now = np.array([[0.1, 0.6], [1.05, 0.5], [np.nan, np.nan]])
    tracks = coverage.observe(tracks, now, np.array([True, True, False]), 0.1, 0.1, 2.0)
    close(tracks.velocity[:2], [[2.0, 1.0], [0.5, 0.0]])
    assert np.isnan(tracks.velocity[2]).all()
    close(tracks.age(0.3), [0.2, 0.2, np.inf])
    # The second is seen again 0.3 later: a gap, no velocity until it is tracked again.
    later = np.array([[np.nan, np.nan], [1.2, 0.5], [np.nan, np.nan]])
    tracks = coverage.observe(tracks, later, np.array([False, True, False]), 0.4, 0.1, 2.0)
    assert np.isnan(tracks.velocity[1]).all() and tracks.position[1].tolist() == [1.2, 0.5]
    assert tracks.velocity[0].tolist() == pytest.approx([2.0, 1.0])
    with pytest.raises(ValueError, match="not after the last one"):
        coverage.observe(tracks, later, np.array([False, True, False]), 0.4, 0.1, 2.0)
    with pytest.raises(ValueError, match="seed positions must be finite"):
        coverage.seed_tracks(np.array([[np.nan, 0.0]]))


def test_the_reckoning_gain_is_learned_from_resightings():
    """Particles on a uniform drift hold their velocity: the gain is the age. Particles
    whose velocity turns round half way (a gyre) end where they started: the gain falls
    back to 0. Along a periodic axis a fast particle that went more than half round is
    not taken to have gone backwards."""
    rng = np.random.default_rng(2)
    bins = coverage.ReckoningGain.empty(0.5, 10.0, min_pairs=5)
    v = rng.normal(size=(50, 2))
    start = rng.uniform(0, 20, size=(50, 2))
    tracks = coverage.Tracks(start, np.zeros(50), np.ones(50, bool), v)
    held = bins.learn(tracks, start + 3.0 * v, np.ones(50, bool), 3.0)
    assert held.gain(np.array([3.0, 1.5, 0.0, 9.0])).tolist() == pytest.approx([3.0, 1.5, 0.0, 3.0])
    back = bins.learn(tracks, start, np.ones(50, bool), 3.0)
    assert back.gain(np.array([3.0])).tolist() == pytest.approx([0.0])
    assert bins.gain(np.array([3.0])).tolist() == [0.0]  # no data: held where last known
    fast = coverage.Tracks(np.array([[1.0, 0.0]] * 5), np.zeros(5), np.ones(5, bool),
                           np.array([[6.0, 0.0]] * 5))  # fmt: skip
    wound = bins.learn(fast, np.array([[13.0, 0.0]] * 5), np.ones(5, bool), 2.0, period_x=20.0)
    assert wound.gain(np.array([2.0])).tolist() == pytest.approx([2.0])  # 12 east, not 8 west
    expected = coverage.predicted_positions(fast, wound, 2.0, ((0.0, 20.0), (-3, 3)), 20.0)
    assert expected[0].tolist() == pytest.approx([13.0, 0.0])


def test_a_learned_field_carries_particles_as_the_flow_did():
    """Observed tracks in a uniform flow (0.3, -0.1): the field learns it where it saw them
    and carries particles along it; where nothing was seen it holds them."""
    grid = coverage.Grid(BOUNDS, 20, 10)
    rng = np.random.default_rng(4)
    start = rng.uniform([0.0, 0.3], [1.0, 0.9], size=(400, 2))  # the left half only
    velocity = np.array([0.3, -0.1])
    tracks = coverage.seed_tracks(start)
    field = coverage.VelocityField.empty(grid, memory=2.0)
    everyone = np.ones(400, bool)
    field = field.learn(tracks, start + 0.1 * velocity, everyone, 0.1, 0.1, 0.1)
    here = np.array([[0.5, 0.6], [1.8, 0.2]])
    close(field.velocity(here), [[0.3, -0.1], [0.0, 0.0]])
    carried = field.advance(here, 0.5, BOUNDS)
    close(carried, [[0.65, 0.55], [1.8, 0.2]])
    # An old sample weighs less than a new one: after 2 time units a new velocity dominates.
    later = coverage.observe(tracks, start + 0.1 * velocity, everyone, 0.1, 0.1)
    faded = field.learn(later, later.position, np.zeros(400, bool), 2.1, 2.0, 0.1)
    assert faded.sum_w.sum() == pytest.approx(400 * math.exp(-1.0))
    with pytest.raises(ValueError, match="memory must be positive"):
        coverage.VelocityField.empty(grid, 0.0)


def test_the_catch_rate_is_the_share_of_predictions_seen_and_places_the_trusted_need():
    rate = coverage.CatchRate.empty(1.0, 10.0, min_pairs=4)
    assert rate.rate(np.array([5.0])).tolist() == [1.0]  # nothing measured: trusted
    age = np.array([2.0] * 4 + [6.0] * 4 + [9.0])
    inside = np.array([True] * 8 + [False])  # the last was not expected in view
    seen = np.array([True, True, True, False, True, False, False, False, True])
    rate = rate.learn(age, inside, seen)
    assert rate.rate(np.array([2.0, 6.0, 4.0, 1.0, 8.0, np.inf])).tolist() == pytest.approx(
        [0.75, 0.25, 0.5, 0.875, 0.25, 0.25]
    )
    grid = coverage.Grid(BOUNDS, 4, 2)
    positions = np.array([[0.1, 0.1], [1.9, 0.9]])
    placed = coverage.trusted_need_map(positions, np.array([1.0, 2.0]), np.array([1.0, 0.5]), grid)
    assert placed.sum() == pytest.approx(3.0)
    assert placed[0, 0] == pytest.approx(1.0 + 1.0 / 8) and placed[3, 1] == pytest.approx(
        1.0 + 1.0 / 8
    )
    assert placed[1, 0] == pytest.approx(1.0 / 8)
