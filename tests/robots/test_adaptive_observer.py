"""The adaptive observer without zenoh: the claim message, the goal term of the need, which
claims and goals count, the particle memory, what the learned policy learns (the field, the
catch rate) and where its need goes, the pilot's phases (static, adaptive, landed), two
pilots that read each other's claims (both policies), and the link's refusals."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from robots import coverage
from robots.adaptive_observer import (
    FIRST_NEEDS,
    STALE_ONLY,
    AdaptiveLink,
    AdaptivePilot,
    AdaptiveSettings,
    Claimed,
    FieldOfView,
    Heard,
    LearnedExpectation,
    ParticleMemory,
    default_grid,
    give_way,
    goal_proximity,
    live_claims,
    live_goals,
    stray_flags,
)
from robots.flows import DoubleGyre, advect, make_flow, uniform_particles
from robots.observer import Observer, ObserverSettings, adaptive_from_args, add_arguments
from robots.observer import settings_from_args as observer_settings
from swarm.wire import keys, schemas
from swarm.wire.schemas import ObserverClaim, SchemaError

BOX = ((0.0, 2.0), (0.0, 1.0))  # the double gyre's domain
SIZE = (0.5, 0.3)
LIMITS = AdaptiveSettings(max_speed=0.5, max_turn_rate=math.pi)  # the default, learned policy
FIRST = AdaptiveSettings(  # the first policy
    max_speed=0.5, max_turn_rate=math.pi, flies="first", weights=FIRST_NEEDS
)


def claim(**overrides) -> ObserverClaim:
    fields = dict(observer="o2", seq=3, t=1.5, stamp=10.0, target=(1.0, 0.5))
    fields["rectangle"] = (0.75, 1.25, 0.35, 0.65)
    return ObserverClaim(**{**fields, **overrides})


def status(boat: str, goal, state: str = "running") -> schemas.MissionStatus:
    return schemas.MissionStatus(
        boat=boat, planner="coherent", state=state, t=1.0, stamp=1.0, start=(0.1, 0.1),
        goal=goal, waypoints=np.zeros((0, 2)), track=np.zeros((0, 2)), time_s=0.0,
        effort=0.0, motor_s=0.0,
    )  # fmt: skip


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


# --------------------------------------------------------------------------------------
# The claim message.


def test_a_claim_round_trips_and_is_plain_msgpack():
    message = claim()
    decoded = ObserverClaim.from_bytes(message.to_bytes())
    assert decoded == message
    assert schemas.decode("observer_claim", message.to_bytes()) == message
    raw = msgpack.unpackb(message.to_bytes())
    assert raw["kind"] == "observer_claim"
    assert raw["target"] == [1.0, 0.5] and raw["rectangle"] == [0.75, 1.25, 0.35, 0.65]


@pytest.mark.parametrize(
    "field, value, error",
    [
        ("rectangle", [1.25, 0.75, 0.35, 0.65], "needs xmin <= xmax"),
        ("target", [3.0, 0.5], "outside the rectangle"),
        ("target", [float("nan"), 0.5], "must be finite"),
        ("rectangle", [0.0, 1.0, 0.0], "expected 4 numbers"),
        ("observer", "a/b", "forbidden characters"),
        ("kind", "observation_batch", "expected 'observer_claim'"),
        ("seq", -1, "must be in"),
    ],
    ids=["disordered", "target-outside", "nan", "short", "bad-id", "wrong-kind", "seq"],
)
def test_a_malformed_claim_is_refused_naming_the_field(field, value, error):
    raw = claim().to_dict()
    raw[field] = value
    with pytest.raises(SchemaError, match=error) as exc:
        ObserverClaim.from_bytes(msgpack.packb(raw))
    assert exc.value.field.startswith("ObserverClaim")


def test_the_claim_key_is_the_observers_own():
    assert keys.observer_claim_key("o1") == "fleet/observer/o1/claim"
    assert keys.ALL_OBSERVER_CLAIMS == "fleet/observer/*/claim"
    assert keys.observer_from_claim_key("fleet/observer/o1/claim") == "o1"
    with pytest.raises(keys.KeyExprError):
        keys.observer_from_claim_key("fleet/observer/o1/observations")


# --------------------------------------------------------------------------------------
# The goal term, and which claims and goals count.


def test_goal_proximity_is_one_inside_falling_to_zero_at_twice_the_radius():
    positions = np.array([[1.0, 0.5], [1.1, 0.5], [1.3, 0.5], [1.5, 0.5], [np.nan, np.nan]])
    near = goal_proximity(positions, np.array([[1.0, 0.5]]), radius=0.2)
    np.testing.assert_allclose(near, [1.0, 1.0, 0.5, 0.0, 0.0])
    assert not goal_proximity(positions, np.zeros((0, 2)), 0.2).any()
    two = goal_proximity(positions, np.array([[1.0, 0.5], [1.5, 0.5]]), 0.2)
    np.testing.assert_allclose(two, [1.0, 1.0, 1.0, 1.0, 0.0])
    wrapped = goal_proximity(np.array([[19.9, 0.0]]), np.array([[0.05, 0.0]]), 0.2, period_x=20.0)
    assert wrapped[0] == 1.0
    with pytest.raises(ValueError, match="goal radius must be a positive number"):
        goal_proximity(positions, np.zeros((1, 2)), 0.0)


def test_with_only_the_goal_weighted_the_best_window_is_over_the_goal():
    flow = DoubleGyre()
    rng = np.random.default_rng(3)
    x = uniform_particles(flow, 3000, rng)
    goal = np.array([[1.6, 0.3]])
    adaptive = AdaptiveSettings(
        max_speed=0.5, max_turn_rate=math.pi, goal_radius=0.1,
        weights=coverage.NeedWeights(confidence=0.0, stale=0.0, boundary=0.0),
    )  # fmt: skip
    clock = Clock()
    pilot = AdaptivePilot("o1", SIZE, BOX, adaptive, clock)
    ids = np.arange(len(x))
    pilot.take_sets(sets_of(ids, x, t=0.0))
    assert not pilot.need(0.0).any()  # nothing needed before a goal is known
    pilot.take_status(status("1", tuple(goal[0])))
    scores = pilot.need(0.0)
    i, j = np.unravel_index(np.argmax(scores), scores.shape)
    centre = pilot.grid.centres()[i, j]
    assert abs(centre[0] - goal[0, 0]) <= 0.15 and abs(centre[1] - goal[0, 1]) <= 0.15
    pilot.take_status(status("1", tuple(goal[0]), state="reached"))
    assert not pilot.need(0.0).any()  # a mission that ended wants nothing


def test_only_fresh_claims_of_observers_still_present_count():
    claims = {
        "o2": Heard(claim(observer="o2", target=(1.0, 0.5)), received=99.0),
        "o3": Heard(claim(observer="o3", target=(1.1, 0.5), rectangle=(0.9, 1.3, 0.4, 0.6)), 90.0),
        "o4": Heard(claim(observer="o4", target=(1.05, 0.5), rectangle=(1, 1.1, 0.4, 0.6)), 99.5),
    }
    got = live_claims(claims, now=100.0, timeout=3.0, left=lambda o: o == "o4")
    assert got == {"o2": Claimed((1.0, 0.5))}  # o3 too old, o4 gone
    assert live_claims({}, 100.0, 3.0) == {}


MOTION = coverage.Motion(0.5, 0.3, 0.5, math.pi)


def test_a_place_goes_to_whoever_claimed_it_first_and_at_once_to_the_first_ranked():
    here, near, far = (1.0, 0.5), (1.1, 0.55), (0.3, 0.5)  # near: inside its rectangle
    stayed, moved = Claimed(here), Claimed(here, moved=True)
    # A claim that did not move counts, wherever it is; so does one that moved elsewhere.
    for own in (stayed, moved, None):
        got = give_way(own, "o2", {"o1": Claimed(near), "o3": Claimed(far, moved=True)}, MOTION)
        np.testing.assert_array_equal(got, [near, far])
    # One that moved onto its place while it stayed: that one gives way, not this one.
    assert give_way(stayed, "o2", {"o1": Claimed(near, moved=True)}, MOTION).shape == (0, 2)
    # Both moved onto each other at once: the first-ranked (o1 before o2) keeps the place.
    assert give_way(moved, "o1", {"o2": Claimed(near, moved=True)}, MOTION).shape == (0, 2)
    np.testing.assert_array_equal(
        give_way(moved, "o2", {"o1": Claimed(near, moved=True)}, MOTION), [near]
    )
    # Onto means its target inside this observer's field of view: one only overlapping counts.
    edge = (1.3, 0.5)  # overlaps half of the rectangle, its centre outside it
    np.testing.assert_array_equal(
        give_way(moved, "o1", {"o2": Claimed(edge, moved=True)}, MOTION), [edge]
    )


def test_a_claim_moved_if_its_target_differs_from_the_one_heard_before_it():
    pilot = AdaptivePilot("o1", SIZE, BOX, LIMITS, Clock())
    for seq, target, moved in [(0, (1.0, 0.5), False), (1, (1.0, 0.5), False),
                               (2, (1.2, 0.5), True), (2, (1.2, 0.5), True),
                               (3, (1.2, 0.5), False)]:  # fmt: skip
        rectangle = coverage.rectangle(target, pilot.motion)
        pilot.take_claim(claim(observer="o2", seq=seq, target=target, rectangle=rectangle))
        assert pilot.claims["o2"].moved is moved, seq
    assert pilot.claimed is None  # it has claimed nothing: every claim counts
    pilot.centre, pilot.last_t = (0.5, 0.5), 0.0
    pilot.claim()
    assert pilot.claimed == Claimed((0.5, 0.5))
    pilot.target = (0.7, 0.5)
    pilot.claim()
    assert pilot.claimed == Claimed((0.7, 0.5), moved=True)


def test_only_goals_of_missions_under_way_and_heard_lately_count():
    statuses = {
        "1": Heard(status("1", (4.0, 0.3)), 99.0),
        "2": Heard(status("2", (1.0, 1.0), state="failed"), 99.0),
        "3": Heard(status("3", (2.0, 2.0), state="lost"), 99.0),
        "4": Heard(status("4", (3.0, 3.0)), 50.0),
    }
    np.testing.assert_array_equal(live_goals(statuses, 100.0, 3.0), [[4.0, 0.3], [2.0, 2.0]])


# --------------------------------------------------------------------------------------
# The memory of particles.


def test_memory_keeps_the_latest_sighting_and_the_first_position():
    memory = ParticleMemory()
    memory.saw(np.array([5, 2]), np.array([[0.5, 0.5], [0.2, 0.2]]), t=1.0)
    memory.saw(np.array([9, 5]), np.array([[0.9, 0.9], [np.nan, np.nan]]), t=2.0)  # 5 unseen
    memory.saw(np.array([2]), np.array([[0.3, 0.3]]), t=3.0)
    memory.saw(np.array([2]), np.array([[0.1, 0.1]]), t=2.5)  # older news changes nothing
    age, last, first = memory.known(np.array([2, 5, 9, 7]), t=4.0)
    np.testing.assert_allclose(age, [1.0, 3.0, 2.0, np.inf])
    np.testing.assert_allclose(last[:3], [[0.3, 0.3], [0.5, 0.5], [0.9, 0.9]])
    np.testing.assert_allclose(first[:3], [[0.2, 0.2], [0.5, 0.5], [0.9, 0.9]])
    assert np.isnan(last[3]).all() and np.isnan(first[3]).all()
    assert len(memory) == 3


# --------------------------------------------------------------------------------------
# What the learned policy learns: the field from its batches and the fleet's sets, the
# catch rate in its own view.

V = np.array([0.5, 0.0])  # a uniform flow along +x, domain units per time unit
STEP = 0.1
GRID_40 = coverage.Grid(BOX, 40, 20)
WHOLE = ((1.0, 0.5), coverage.Motion(2.0, 1.0, 0.5, math.pi))  # a view of the whole domain
LEFT = ((0.5, 0.5), coverage.Motion(1.0, 1.0, 0.5, math.pi))  # of its left half


def drifting(n: int, seed: int) -> np.ndarray:
    """(n, 2) particles in x 0.1..1.2 (they stay in the domain for 1.5 time units of V)."""
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0.1, 1.2, n), rng.uniform(0.05, 0.95, n)])


def in_view(x: np.ndarray, view) -> np.ndarray:
    return coverage.inside(x, view[0], view[1])


def test_the_field_is_learned_from_its_batches_and_carries_the_unseen():
    # Tracers all over the domain teach it the field while it sees everything; then it sees
    # only the left half, and the particles that drift out of it are carried.
    rng = np.random.default_rng(31)
    tracers = np.column_stack([rng.uniform(0.0, 1.8, 6000), rng.uniform(0.0, 1.0, 6000)])
    x0 = np.vstack([tracers, drifting(300, 36)])
    ids, probes = np.arange(len(x0)), np.arange(6000, len(x0))
    learned = LearnedExpectation(GRID_40, memory=2.0, horizon=20.0)
    for k in range(11):
        t, x = k * STEP, x0 + V * k * STEP
        view = WHOLE if k < 4 else LEFT
        seen = in_view(x, view)
        learned.own(ids[seen], x[seen], t, *view)
        if k == 3:  # the midpoints of the last step: every one's cell has samples
            midpoints = x0[probes] + V * 0.25
            np.testing.assert_allclose(learned.field.velocity(midpoints), np.tile(V, (300, 1)))
    where, trust = learned.expectation(probes)
    assert (~in_view(x0[probes] + V * 1.0, LEFT)).sum() > 100  # carried, not seen
    np.testing.assert_allclose(where, x0[probes] + V * 1.0, atol=1e-9)
    assert learned.step == pytest.approx(STEP)
    np.testing.assert_allclose(trust, 1.0)  # every expectation in its view came true
    never = learned.expectation(np.array([99999]))
    assert np.isnan(never[0]).all() and never[1][0] == 0.0  # unknown: may be anywhere


def test_the_fleets_fused_positions_teach_the_field_and_are_carried_to_the_last_batch():
    x0, ids = drifting(400, 32), np.arange(400)
    alone = LearnedExpectation(GRID_40, memory=2.0, horizon=20.0)
    fleet = LearnedExpectation(GRID_40, memory=2.0, horizon=20.0)
    for k in range(6):  # its own view: the left half; the fleet's sets: every particle
        x = x0 + V * k * STEP
        seen = in_view(x, LEFT)
        for learned in (alone, fleet):
            learned.own(ids[seen], x[seen], k * STEP, *LEFT)
        fleet.fleet(ids, x, k * STEP)
    right = x0[x0[:, 0] + V[0] * 0.45 > 1.05] + V * 0.45  # the last step's midpoints there
    assert len(right) > 50
    np.testing.assert_allclose(fleet.field.velocity(right), np.tile(V, (len(right), 1)))
    assert not alone.field.velocity(right).any()  # it never saw there
    # A fused position older than its last batch (t = 0.5) is carried to it.
    late = np.array([[0.2, 0.5]])
    fleet.fleet(np.array([500]), late, 0.3)
    np.testing.assert_allclose(fleet.expectation(np.array([500]))[0], late + V * 0.2)
    # Its own sighting is not news again when the fusion sends it back.
    before = fleet.tracks.known_at.copy()
    fleet.fleet(ids, x0 + V * 0.5, 0.5)
    np.testing.assert_array_equal(fleet.tracks.known_at, before)


def test_the_catch_rate_is_the_share_of_the_expected_it_saw():
    # It misses a particle in its view with probability 0.3 (a sensor that misses): of the
    # particles expected in its view, about 70% are seen, at every age.
    x0, ids = drifting(600, 33), np.arange(600)
    rng = np.random.default_rng(34)
    learned = LearnedExpectation(GRID_40, memory=2.0, horizon=20.0)
    for k in range(15):
        x = x0 + V * k * STEP
        seen = in_view(x, WHOLE) & (rng.random(600) >= 0.3)
        learned.own(ids[seen], x[seen], k * STEP, *WHOLE)
    rates = learned.catch.rate(np.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(rates, 0.7, atol=0.05)
    _, trust = learned.expectation(ids[~seen])  # not seen at the last batch
    np.testing.assert_allclose(trust, 0.7, atol=0.1)  # older ages: bins of 20-40 samples


def learned_pilot(adaptive: AdaptiveSettings) -> AdaptivePilot:
    """A pilot whose sets track a blob at (0.3, 0.5) drifting along V with tracers over the
    domain: it sees everything up to t = 0.2, then only the top strip (y >= 0.6: tracers,
    never the blob) up to t = 1. The blob was last seen at x = 0.4 and is at 0.8 now."""
    rng = np.random.default_rng(35)
    tracers = np.column_stack([rng.uniform(0.0, 1.4, 800), rng.uniform(0.0, 1.0, 800)])
    blob = np.array([0.3, 0.5]) + rng.uniform(-0.05, 0.05, (50, 2))
    x0, ids = np.vstack([tracers, blob]), np.arange(850)
    pilot = AdaptivePilot("o1", SIZE, BOX, adaptive, Clock())
    strip = ((1.0, 0.8), coverage.Motion(2.0, 0.4, 0.5, math.pi))
    for k in range(11):
        t, x = k * STEP, x0 + V * k * STEP
        view = WHOLE if k <= 2 else strip
        seen = in_view(x, view) & ((ids < 800) | (k <= 2))
        pilot.memory.saw(ids[seen], x[seen], t)
        pilot.learned.own(ids[seen], x[seen], t, *view)
    pilot.take_sets(sets_of(ids[800:], np.full((50, 2), np.nan), t=1.0))
    return pilot


def plateau_x(scores: np.ndarray, grid: coverage.Grid) -> float:
    """The mean x of the candidate centres within 1% of the best score."""
    best = scores >= 0.99 * scores.max()
    return float(grid.centres()[best][:, 0].mean())


def test_the_learned_need_is_where_the_field_carried_the_unseen_the_first_where_last_seen():
    learned = learned_pilot(LIMITS)
    first = learned_pilot(replace(FIRST, weights=LIMITS.weights))  # staleness only, too
    assert plateau_x(learned.need(1.0), learned.grid) == pytest.approx(0.8, abs=0.1)
    assert plateau_x(first.need(1.0), first.grid) == pytest.approx(0.4, abs=0.1)


def test_with_the_learned_policy_the_goal_adds_need_near_the_goal():
    goal = (1.6, 0.3)
    only_goal = replace(LIMITS, weights=coverage.NeedWeights(0.0, 0.0, 0.0), goal_radius=0.1)
    pilot = learned_pilot(only_goal)
    assert not pilot.need(1.0).any()  # nothing needed before a goal is known
    # The blob is expected at (0.8, 0.5): a goal there draws the need, one elsewhere not.
    pilot.take_status(status("1", (0.8, 0.5)))
    assert plateau_x(pilot.need(1.0), pilot.grid) == pytest.approx(0.8, abs=0.1)
    pilot.take_status(status("1", goal))
    assert not pilot.need(1.0).any()  # no particle is expected near this goal
    stale = learned_pilot(replace(LIMITS, goal_radius=0.1))
    base = stale.need(1.0)
    stale.take_status(status("1", (0.8, 0.5)))
    near = stale.need(1.0) - base
    assert near.max() > 0 and near.min() >= -1e-12  # the goal's need comes on top


# --------------------------------------------------------------------------------------
# The pilot.


def sets_of(ids, positions, t, confidence=None) -> schemas.CoherentSets:
    labels = (positions[:, 0] > 1.0).astype(np.int64)
    return schemas.CoherentSets(
        t=t, step=1, ids=ids, labels=labels, eigenvalues=[1.0, 0.9], n_sets=2,
        n_observed=len(ids), stamp=0.0, positions=positions,
        confidence=None if confidence is None else np.asarray(confidence, np.float32),
    )  # fmt: skip


def truth_at(i, t, positions) -> schemas.WorldTruth:
    return schemas.WorldTruth(t=t, step=i, ids=np.arange(len(positions)), positions=positions)


@pytest.fixture(scope="module")
def gyre():
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 600, np.random.default_rng(11))  # not the seed tuned on
    times = np.round(np.arange(61) * 0.1, 10)
    return times, advect(flow, x0, times)


def make_observer(oid, fov, adaptive=LIMITS, clock=None):
    settings = ObserverSettings(oid, fov, bounds=BOX)
    size = (fov[1] - fov[0], fov[3] - fov[2])
    pilot = AdaptivePilot(oid, size, BOX, adaptive, clock or Clock())
    return Observer(settings, np.random.default_rng(0), pilot), pilot


# The learned policy moves less: most of a stale particle's need is spread over the domain
# (docs/coverage.md, "What the measured trust says"); the first policy's flies further.
@pytest.mark.parametrize(
    "adaptive, flown", [(LIMITS, 0.05), (FIRST, 0.2)], ids=["learned", "first"]
)
def test_it_keeps_its_static_field_of_view_until_the_first_sets(gyre, adaptive, flown):
    times, trajectory = gyre
    fov = (0.2, 0.7, 0.2, 0.5)
    observer, pilot = make_observer("o1", fov, adaptive)
    for i in range(5):
        batch = observer.step(truth_at(i, times[i], trajectory[i]))
        assert batch.field_of_view == fov
        assert pilot.claim().target == pytest.approx((0.45, 0.35))  # where it is
    pilot.take_sets(sets_of(np.arange(600), trajectory[4], times[4], np.full(600, 0.9)))
    centres = []
    for i in range(5, 30):
        batch = observer.step(truth_at(i, times[i], trajectory[i]))
        xmin, xmax, ymin, ymax = batch.field_of_view
        assert xmax - xmin == pytest.approx(0.5) and ymax - ymin == pytest.approx(0.3)
        assert 0.0 <= xmin and xmax <= 2.0 and 0.0 <= ymin and ymax <= 1.0
        centres.append(((xmin + xmax) / 2, (ymin + ymax) / 2))
        c = pilot.claim()
        assert c.rectangle == pytest.approx(coverage.rectangle(c.target, pilot.motion))
    steps = np.hypot(*np.diff(np.array(centres), axis=0).T)
    assert steps.max() <= 0.5 * 0.1 + 1e-9  # the speed limit, per 0.1 time unit
    assert steps.sum() > flown  # it did fly


def test_a_spent_battery_lands_it_it_sees_nothing_and_claims_nothing(gyre):
    times, trajectory = gyre
    adaptive = AdaptiveSettings(max_speed=0.5, max_turn_rate=math.pi, endurance=1.0)
    observer, pilot = make_observer("o1", (0.0, 2.0, 0.0, 1.0), adaptive)  # sees everything
    seen = [len(observer.step(truth_at(i, times[i], trajectory[i])).ids) for i in range(15)]
    assert seen[:11] == [600] * 11  # t = 0 .. 1.0: aloft
    assert seen[11:] == [0] * 4 and pilot.claim() is None
    observer.step(truth_at(0, 0.0, trajectory[0]))  # the world restarts: a fresh battery
    assert pilot.aloft and pilot.claim() is not None


def test_with_nothing_needed_anywhere_it_holds_where_it_is(gyre):
    times, trajectory = gyre
    nothing = AdaptiveSettings(
        max_speed=0.5, max_turn_rate=math.pi,
        weights=coverage.NeedWeights(confidence=0.0, stale=0.0, boundary=0.0),
    )  # fmt: skip
    observer, pilot = make_observer("o1", (1.2, 1.7, 0.5, 0.8), nothing)
    pilot.take_sets(sets_of(np.arange(600), trajectory[0], times[0]))
    views = {observer.step(truth_at(i, times[i], trajectory[i])).field_of_view for i in range(10)}
    assert views == {(1.2, 1.7, 0.5, 0.8)}  # not off to the first cell of the grid


def overlap(a, b) -> float:
    """Shared area of two rectangles over the area of the first."""
    w = max(0.0, min(a[1], b[1]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[2], b[2]))
    return w * h / ((a[1] - a[0]) * (a[3] - a[2]))


def fly_pair(
    seed: int,
    read_claims: bool,
    adaptive: AdaptiveSettings = LIMITS,
    fusion: bool = False,
    particles: int = 600,
    since: float = 1.5,
    fovs: tuple[FieldOfView, FieldOfView] = ((0.3, 0.8, 0.3, 0.6), (0.5, 1.0, 0.35, 0.65)),
) -> np.ndarray:
    """Two pilots over double-gyre ``particles`` for 6 time units, starting from ``fovs``
    (by default with more than half of o1's view shared), fed the sets of the step before
    from t = 0.3: the share of o1's field of view that o2 sees too, at every step from
    t = ``since``. Each reads the other's claim of the step before. The sets give every
    particle's position, or with ``fusion`` what the fusion gives: its particles are those
    seen at t = 0, their positions what the two saw (NaN for the rest)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, particles, np.random.default_rng(seed))
    times = np.round(np.arange(61) * 0.1, 10)
    trajectory = advect(flow, x0, times)
    clock = Clock()
    pair = [
        make_observer(oid, fov, adaptive, clock=clock)
        for oid, fov in zip(("o1", "o2"), fovs, strict=True)
    ]
    assert overlap(*fovs) > 0.5
    shared, fused, tracked = [], x0, np.arange(len(x0))
    for i, t in enumerate(times):
        if i >= 3:
            sets = sets_of(tracked, fused[tracked], times[i - 1], np.full(len(tracked), 0.5))
            for _, pilot in pair:
                pilot.take_sets(sets)
        batches = [observer.step(truth_at(i, t, trajectory[i])) for observer, _ in pair]
        fused = trajectory[i].copy()
        if fusion:
            fused[:] = np.nan
            for batch in batches:
                fused[batch.ids] = batch.positions
            if i == 0:
                tracked = np.flatnonzero(np.isfinite(fused[:, 0]))
        claims = [pilot.claim() for _, pilot in pair]
        if read_claims:
            assert pair[0][1].take_claim(claims[1]) and pair[1][1].take_claim(claims[0])
            assert not pair[0][1].take_claim(claims[0])  # its own is no claim
        if t >= since - 1e-9:
            shared.append(overlap(batches[0].field_of_view, batches[1].field_of_view))
    return np.array(shared)


# Seeds 11-13 chose the thresholds; these are others.
PAIR_SEEDS = (21, 22, 23)


@pytest.mark.parametrize("seed", PAIR_SEEDS)
def test_two_pilots_of_the_first_policy_that_read_each_others_claims_look_apart(seed):
    shared = fly_pair(seed, read_claims=True, adaptive=FIRST)
    assert np.mean(shared < 0.25) >= 0.9, shared


def test_without_the_claims_the_first_policys_pilots_often_look_at_the_same_place():
    # The control of the test above: the same runs without claims share far more.
    with_claims = np.mean([fly_pair(seed, True, FIRST).mean() for seed in PAIR_SEEDS])
    without = np.mean([fly_pair(seed, False, FIRST).mean() for seed in PAIR_SEEDS])
    assert without > 0.2 > 5 * with_claims, (without, with_claims)


# The learned policy's pilots, fed the sets as the fusion makes them (only what the two saw,
# a step late), in the integration test's run (800 particles, shares from t = 3): each
# counts the other's sightings on the fleet's clock, so the other's view does not look
# staler than its own and draw it there, and of two that chose the same place at once one
# gives way (give_way). The thresholds are the first policy's live ones
# (tests/integration/test_adaptive_observers.py); before both changes seed 21 shared 0.60.
@pytest.mark.parametrize("seed", PAIR_SEEDS)
def test_two_pilots_of_the_learned_policy_fed_as_by_the_fusion_look_apart(seed):
    with_claims = fly_pair(seed, True, fusion=True, particles=800, since=3.0)
    without = fly_pair(seed, False, fusion=True, particles=800, since=3.0)
    print(
        f"\nseed {seed}: shared {with_claims.mean():.2f} with claims, {without.mean():.2f} without"
    )
    assert np.mean(with_claims < 0.5) >= 0.9 and with_claims.mean() < 0.3, with_claims.round(2)
    assert without.mean() > with_claims.mean() + 0.1, (without.mean(), with_claims.mean())


def test_two_pilots_in_the_same_place_with_the_same_need_part():
    # The same view, the same data, each reading the other's claim of the step before: both
    # choose the same target; then both keep off it and both choose the next one, and so on,
    # unless one keeps the place they both moved onto (the first-ranked, o1).
    same = ((0.3, 0.8, 0.3, 0.6), (0.3, 0.8, 0.3, 0.6))
    for adaptive in (LIMITS, FIRST):
        shared = fly_pair(24, True, adaptive, fusion=True, since=3.0, fovs=same)
        print(f"\n{adaptive.flies} policy, the same start: shared {shared.mean():.2f}")
        assert np.mean(shared < 0.5) >= 0.9, shared.round(2)


LATTICE = GRID_40.centres().reshape(-1, 2)  # a particle at every cell's centre, held still


def test_what_the_fleet_saw_a_step_ago_counts_as_fresh_as_what_it_saw_itself():
    # Every particle known at t = 0 (the fusion's reference); then its own view A at every
    # step, and the fleet's sets a step late with the view B of another observer too: B's
    # particles, seen a step before A's last batch, are no staler than A's, so the window
    # over B scores as the one over A (the need is in the particles seen last at t = 0,
    # around them and elsewhere). Measured at the batch's time, B's would need
    # 1 - exp(-0.1 / 2) each more.
    a, b = ((0.5, 0.4), MOTION), ((1.5, 0.7), MOTION)  # rectangles on cell edges
    ids = np.arange(len(LATTICE))
    for adaptive in (LIMITS, replace(FIRST, weights=STALE_ONLY)):
        pilot = AdaptivePilot("o1", SIZE, BOX, adaptive, Clock())
        pilot.take_sets(sets_of(ids, LATTICE, 0.0))
        for k in range(11):
            t = k * STEP
            if k:
                fused = in_view(LATTICE, a) | in_view(LATTICE, b)
                positions = np.where(fused[:, None], LATTICE, np.nan)
                pilot.take_sets(sets_of(ids, positions, round(t - STEP, 6)))
            seen = in_view(LATTICE, a)
            pilot.memory.saw(ids[seen], LATTICE[seen], t)
            pilot.learned.own(ids[seen], LATTICE[seen], t, *a)
        scores = pilot.need(1.0)
        over_a, over_b = scores[9, 7], scores[29, 13]  # cells (0.475, 0.375), (1.475, 0.675)
        assert over_b == pytest.approx(over_a, rel=1e-9), (over_a, over_b)
        assert over_a < 0.5 * scores.max()  # the need is elsewhere


# --------------------------------------------------------------------------------------
# The link's refusals, and the flags.


def test_the_link_refuses_malformed_and_forged_claims_and_goes_on(caplog):
    _, pilot = make_observer("o1", (0.3, 0.8, 0.3, 0.6))
    link = AdaptiveLink(pilot)
    link.claims.put(keys.observer_claim_key("o2"), b"\x93not a claim")
    link.claims.put(keys.observer_claim_key("o3"), claim(observer="o2").to_bytes())  # forged
    link.claims.put("fleet/observer/o4/claim/x", claim(observer="o4").to_bytes())  # bad key
    link.sets.put(b"garbage")
    link.statuses.put(keys.mission_status_key("1"), status("1", (1.5, 0.5)).to_bytes())
    link.statuses.put(keys.mission_status_key("2"), b"\x01")
    with caplog.at_level("WARNING"):
        link.before()
    assert link.rejections.counts == {
        "malformed_claim": 3,
        "malformed_sets": 1,
        "malformed_status": 1,
    }
    assert set(pilot.statuses) == {"1"}
    assert "rejected message (malformed_claim" in caplog.text
    assert pilot.claims == {}
    link.claims.put(keys.observer_claim_key("o2"), claim(observer="o2").to_bytes())
    link.before()
    assert set(pilot.claims) == {"o2"} and link.heard == {"o2": 1}


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["--id", "o1", "--fov", "0.2", "0.7", "0.2", "0.5", *argv])


def test_the_flags_make_the_pilot_and_bad_ones_are_refused_by_name():
    args = parse("--adaptive", "--flow", "bickley_jet", "--max-speed", "2.5", "--endurance", "40")
    pilot, link = adaptive_from_args(args, observer_settings(args))
    assert pilot.motion.max_speed == 2.5 and pilot.motion.endurance == 40.0
    assert make_flow("bickley_jet").period[0] is not None
    assert pilot.adaptive.period_x is None and link.observer is pilot  # the seam is a wall
    assert pilot.grid.nx == 40 and default_grid(BOX) == (40, 20)
    with pytest.raises(ValueError, match="needs the domain"):
        args = parse("--adaptive")
        adaptive_from_args(args, observer_settings(args))
    args = parse("--adaptive", "--flow", "double_gyre", "--weights", "1", "-1", "0", "0")
    with pytest.raises(ValueError, match="--weights must be non-negative numbers"):
        adaptive_from_args(args, observer_settings(args))
    assert stray_flags(parse("--max-speed", "2", "--weights", "1", "0", "1", "1")) == [
        "--max-speed",
        "--weights",
    ]
    assert stray_flags(parse("--max-speed", "0.5")) == []  # the default: harmless
    for flag, value, error in [
        ("--max-speed", "0", "--max-speed must be a positive number"),
        ("--endurance", "-1", "--endurance must be a positive number"),
        ("--goal-radius", "0", "--goal-radius must be a positive number"),
        ("--stale-time", "nan", "--stale-time must be a positive number"),
        ("--claim-timeout", "-1", "--claim-timeout must be non-negative"),
    ]:
        args = parse("--adaptive", "--flow", "double_gyre", flag, value)
        with pytest.raises(ValueError, match=error):
            adaptive_from_args(args, observer_settings(args))
