"""The aerial observer without zenoh: field of view (still and moving), detection, noise,
misses, determinism, the per-truth step with its skips, and the truth queue."""

from __future__ import annotations

import argparse
import logging
import math
import threading

import numpy as np
import pytest

from robots import flows
from robots.observer import (
    TRUTH_QUEUE,
    Observer,
    ObserverSettings,
    add_arguments,
    field_of_view_at,
    in_field_of_view,
    observe,
    run,
    settings_from_args,
)
from robots.sensors import admit_truth, sensor_rng, truth_guard
from swarm.wire import schemas
from swarm.wire.mailbox import LatestPayload, PayloadQueue
from swarm.wire.rejects import RejectCounter

FOV = (0.5, 1.5, 0.25, 0.75)
BOX = ((0.0, 2.0), (0.0, 1.0))  # the double gyre's domain


def dense_particles(n: int = 20_000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """n particles all inside FOV, with ids in reverse order."""
    rng = np.random.default_rng(seed)
    xy = np.stack([rng.uniform(0.5, 1.5, n), rng.uniform(0.25, 0.75, n)], axis=1)
    return xy, np.arange(n)[::-1].copy()


# --------------------------------------------------------------------------------------
# Membership.


def test_field_of_view_includes_its_edges_and_corners():
    xmin, xmax, ymin, ymax = FOV
    on_edges = [(xmin, 0.5), (xmax, 0.5), (1.0, ymin), (1.0, ymax)]
    corners = [(xmin, ymin), (xmin, ymax), (xmax, ymin), (xmax, ymax)]
    assert in_field_of_view(on_edges + corners, FOV).all()
    just_outside = [
        (math.nextafter(xmin, -1), 0.5),
        (math.nextafter(xmax, 2), 0.5),
        (1.0, math.nextafter(ymin, -1)),
        (1.0, math.nextafter(ymax, 2)),
    ]
    assert not in_field_of_view(just_outside, FOV).any()


def test_a_degenerate_field_of_view_sees_only_its_line():
    fov = (1.0, 1.0, 0.0, 1.0)
    assert in_field_of_view([(1.0, 0.3), (1.0 + 1e-12, 0.3)], fov).tolist() == [True, False]


@pytest.mark.parametrize(
    "fov", [(1.0, 0.0, 0.0, 1.0), (0.0, 1.0, 1.0, 0.0), (0, 1, 0, math.nan), (0, 1, 0)]
)
def test_a_bad_field_of_view_is_refused(fov):
    with pytest.raises(ValueError, match="field of view"):
        in_field_of_view([(0.5, 0.5)], fov)


# --------------------------------------------------------------------------------------
# observe().


def test_observe_without_noise_or_misses_reports_exactly_the_particles_inside():
    xy = np.array([[0.6, 0.3], [0.1, 0.1], [1.5, 0.75], [1.9, 0.5], [1.0, 0.5]])
    ids = np.array([10, 11, 12, 13, 14])
    seen_ids, seen = observe(xy, ids, FOV, np.random.default_rng(0))
    assert seen_ids.tolist() == [10, 12, 14]
    assert seen_ids.dtype == np.int64
    np.testing.assert_array_equal(seen, xy[[0, 2, 4]])


def test_observe_noise_has_zero_mean_and_the_given_std():
    xy, ids = dense_particles()
    sigma = 0.05
    seen_ids, seen = observe(xy, ids, FOV, np.random.default_rng(1), noise=sigma)
    assert seen_ids.size == xy.shape[0]
    errors = seen - xy[ids.size - 1 - seen_ids]  # ids are reversed row numbers
    n = errors.shape[0]
    assert np.abs(errors.mean(axis=0)).max() < 4 * sigma / math.sqrt(n)
    np.testing.assert_allclose(errors.std(axis=0), sigma, rtol=0.03)
    assert abs(np.corrcoef(errors.T)[0, 1]) < 0.03  # independent coordinates


@pytest.mark.parametrize("miss", [0.1, 0.5, 0.9])
def test_observe_misses_at_the_given_rate(miss):
    xy, ids = dense_particles()
    seen_ids, _ = observe(xy, ids, FOV, np.random.default_rng(2), miss=miss)
    n = ids.size
    detected = seen_ids.size / n
    assert abs(detected - (1 - miss)) < 4 * math.sqrt(miss * (1 - miss) / n)
    assert np.isin(seen_ids, ids).all()
    assert (np.diff(np.searchsorted(-ids, -seen_ids)) > 0).all()  # truth order kept


def test_observe_with_certain_misses_sees_nothing():
    xy, ids = dense_particles(100)
    seen_ids, seen = observe(xy, ids, FOV, np.random.default_rng(0), noise=0.1, miss=1.0)
    assert seen_ids.shape == (0,)
    assert seen.shape == (0, 2)


def test_observe_is_reproducible_with_a_seed():
    xy, ids = dense_particles(2000)
    a = observe(xy, ids, FOV, np.random.default_rng(5), noise=0.02, miss=0.3)
    b = observe(xy, ids, FOV, np.random.default_rng(5), noise=0.02, miss=0.3)
    c = observe(xy, ids, FOV, np.random.default_rng(6), noise=0.02, miss=0.3)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize(
    ("noise", "miss", "message"),
    [(-0.1, 0.0, "noise must be"), (math.nan, 0.0, "noise must be"), (0.0, 1.5, "miss must be")],
)
def test_observe_refuses_bad_rates(noise, miss, message):
    with pytest.raises(ValueError, match=message):
        observe(np.zeros((1, 2)), [0], FOV, np.random.default_rng(0), noise, miss)


def test_observe_refuses_mismatched_ids():
    with pytest.raises(ValueError, match=r"ids must have shape \(2,\)"):
        observe(np.zeros((2, 2)), [0, 1, 2], FOV, np.random.default_rng(0))


# --------------------------------------------------------------------------------------
# Moving field of view.


def test_a_still_field_of_view_stays_put_anywhere():
    outside = (-5.0, 10.0, -1.0, 3.0)
    assert field_of_view_at(outside, (0.0, 0.0), 123.0, None) == outside
    assert field_of_view_at(FOV, (0.0, 0.0), 7.0, BOX) == FOV


def test_a_moving_field_of_view_travels_then_bounces_off_the_walls():
    fov0 = (0.0, 0.5, 0.0, 1.0)  # moves along x only; fills the domain in y
    corner = {t: field_of_view_at(fov0, (1.0, 0.0), t, BOX)[0] for t in (0.5, 1.5, 2.0, 3.0, 3.5)}
    assert corner == pytest.approx({0.5: 0.5, 1.5: 1.5, 2.0: 1.0, 3.0: 0.0, 3.5: 0.5})
    # Negative velocity and negative time are the same motion mirrored.
    assert field_of_view_at(fov0, (-1.0, 0.0), 0.5, BOX)[0] == pytest.approx(0.5)
    assert field_of_view_at(fov0, (1.0, 0.0), -0.5, BOX)[0] == pytest.approx(0.5)


@pytest.mark.parametrize(
    ("flow_name", "flow"),
    [("double_gyre", flows.DoubleGyre()), ("bickley_jet", flows.BickleyJet())],
)
def test_a_moving_field_of_view_stays_inside_the_domain_and_keeps_its_size(flow_name, flow):
    (xlo, xhi), (ylo, yhi) = flow.bounds
    w, h = 0.3 * (xhi - xlo), 0.4 * (yhi - ylo)
    fov0 = (xlo + 0.1 * w, xlo + 1.1 * w, ylo + 0.5 * h, ylo + 1.5 * h)
    velocity = (0.37 * (xhi - xlo), -0.23 * (yhi - ylo))
    times = np.linspace(-50.0, 50.0, 20_001)
    boxes = np.array([field_of_view_at(fov0, velocity, t, flow.bounds) for t in times])
    assert boxes[:, 0].min() >= xlo and boxes[:, 1].max() <= xhi
    assert boxes[:, 2].min() >= ylo and boxes[:, 3].max() <= yhi
    np.testing.assert_allclose(boxes[:, 1] - boxes[:, 0], w, rtol=1e-9)
    np.testing.assert_allclose(boxes[:, 3] - boxes[:, 2], h, rtol=1e-9)
    # Continuous in time, moving at |v| except for the bounce (speed never exceeds it).
    step = times[1] - times[0]
    jumps = np.abs(np.diff(boxes[:, [0, 2]], axis=0))
    assert (jumps <= np.abs(velocity) * step * (1 + 1e-6) + 1e-12).all()
    # It does sweep the whole domain: it reaches both walls on each axis (to within the
    # distance travelled between two samples).
    reach_x, reach_y = np.abs(velocity) * step
    assert boxes[:, 0].min() - xlo <= reach_x and xhi - boxes[:, 1].max() <= reach_x
    assert boxes[:, 2].min() - ylo <= reach_y and yhi - boxes[:, 3].max() <= reach_y
    assert field_of_view_at(fov0, velocity, 0.0, flow.bounds) == pytest.approx(fov0)


def test_a_field_of_view_as_wide_as_the_domain_cannot_move_along_it():
    fov0 = (0.0, 2.0, 0.0, 0.5)
    assert field_of_view_at(fov0, (1.0, 0.0), 3.3, BOX) == fov0


def test_a_moving_field_of_view_needs_the_domain_and_must_start_inside_it():
    with pytest.raises(ValueError, match="needs the domain's bounds"):
        field_of_view_at(FOV, (0.1, 0.0), 1.0, None)
    with pytest.raises(ValueError, match="must start inside the domain"):
        field_of_view_at((1.8, 2.2, 0.0, 0.5), (0.1, 0.0), 1.0, BOX)
    # Only the moving axis must fit: y is still and may stick out.
    assert field_of_view_at((0.0, 0.5, -1.0, 2.0), (0.1, 0.0), 1.0, BOX)[2:] == (-1.0, 2.0)


# --------------------------------------------------------------------------------------
# Observer.step().


def truth(step: int, positions, t: float | None = None) -> schemas.WorldTruth:
    positions = np.asarray(positions, dtype=float)
    return schemas.WorldTruth(
        t=step * 0.1 if t is None else t,
        step=step,
        ids=np.arange(positions.shape[0]),
        positions=positions,
    )


POINTS = [[0.6, 0.3], [0.1, 0.1], [1.4, 0.7]]


def test_observer_step_makes_a_batch_of_what_it_sees():
    observer = Observer(ObserverSettings("o1", FOV), np.random.default_rng(0))
    batch = observer.step(truth(0, POINTS), stamp=12.5)
    assert isinstance(batch, schemas.ObservationBatch)
    assert (batch.observer, batch.seq, batch.t, batch.stamp) == ("o1", 0, 0.0, 12.5)
    assert batch.ids.tolist() == [0, 2]
    assert batch.field_of_view == FOV
    assert schemas.ObservationBatch.from_bytes(batch.to_bytes()) == batch
    second = observer.step(truth(1, POINTS))
    assert second.seq == 1 and second.t == pytest.approx(0.1) and second.stamp > 1e9


def test_observer_step_reports_its_moving_field_of_view_at_the_truths_time():
    settings = ObserverSettings("o1", (0.0, 0.5, 0.0, 1.0), (1.0, 0.0), BOX)
    observer = Observer(settings, np.random.default_rng(0))
    batch = observer.step(truth(15, POINTS, t=1.5))
    assert batch.field_of_view == pytest.approx((1.5, 2.0, 0.0, 1.0))
    assert batch.ids.tolist() == []  # none of POINTS is in [1.5, 2]


def test_observer_observes_every_kth_step_and_skips_old_ones():
    observer = Observer(ObserverSettings("o1", FOV, every=3), np.random.default_rng(0))
    results = {step: observer.step(truth(step, POINTS)) for step in range(8)}
    assert [s for s, b in results.items() if b is not None] == [0, 3, 6]
    assert [results[s].seq for s in (0, 3, 6)] == [0, 1, 2]
    assert observer.skip_reason(truth(4, POINTS)) == "stale"
    assert observer.skip_reason(truth(6, POINTS)) == "stale"  # a duplicate
    assert observer.skip_reason(truth(7, POINTS)) == "not_every"
    assert observer.skip_reason(truth(9, POINTS)) is None


def test_observer_starts_again_when_the_world_restarts():
    observer = Observer(ObserverSettings("o1", FOV), np.random.default_rng(0))
    for step in (0, 1, 2):
        observer.step(truth(step, POINTS))
    assert observer.skip_reason(truth(0, POINTS)) is None
    batch = observer.step(truth(0, POINTS))
    assert (batch.seq, batch.t, observer.last_step) == (3, 0.0, 0)
    assert observer.skip_reason(truth(0, POINTS)) == "stale"


def observed_steps(observer, truths):
    """Steps the observer made a batch of, with the truth admission of its process."""
    guard, rejections = truth_guard(), RejectCounter(None, "rejected world truth")
    steps = []
    for t in truths:
        for admitted in admit_truth(guard, t, rejections):
            if observer.step(admitted) is not None:
                steps.append(admitted.step)
    return steps, rejections.counts


def test_a_forged_truth_step_is_refused_and_later_truths_are_observed():
    # Issue 15, defect 2: one truth of step 2**62 made every later truth "stale".
    observer = Observer(ObserverSettings("o1", FOV), np.random.default_rng(0))
    truths = [truth(s, POINTS) for s in range(10)]
    truths += [truth(2**62, POINTS, t=5.0), truth(3, POINTS, t=1e6)]
    truths += [truth(s, POINTS) for s in range(10, 20)]
    steps, rejected = observed_steps(observer, truths)
    assert steps == list(range(20))
    assert rejected == {"time_jump": 1}  # the stale step 3 is the observer's to skip


def test_a_real_jump_of_the_world_is_observed_after_two_more_truths():
    observer = Observer(ObserverSettings("o1", FOV), np.random.default_rng(0))
    truths = [truth(s, POINTS) for s in [*range(10), *range(500, 505), 0, 1]]
    steps, rejected = observed_steps(observer, truths)
    assert steps == [*range(10), *range(500, 505), 0, 1] and rejected == {}


# --------------------------------------------------------------------------------------
# The truth queue (swarm.wire.mailbox.PayloadQueue, as the observer's process uses it).


def test_a_burst_of_truths_is_observed_in_order_from_step_0():
    # The bug the queue fixes: step 1 arrived before the observer took step 0, and a
    # one-slot mailbox lost step 0 (the fusion's reference) for good.
    slot, queued = LatestPayload(), PayloadQueue(TRUTH_QUEUE)
    for step in range(3):
        slot.put(truth(step, POINTS).to_bytes())
        queued.put(truth(step, POINTS).to_bytes())
    assert schemas.WorldTruth.from_bytes(slot.take(0.0)).step == 2  # step 0 lost

    observer = Observer(ObserverSettings("o1", FOV), np.random.default_rng(0))
    batches = []
    while (payload := queued.take(0.0)) is not None:
        batches.append(observer.step(schemas.WorldTruth.from_bytes(payload), stamp=0.0))
    assert [(b.seq, b.t) for b in batches] == [(0, 0.0), (1, 0.1), (2, 0.2)]
    assert (queued.received, queued.dropped) == (3, 0)


def test_a_full_truth_queue_drops_the_oldest_and_counts_it():
    q = PayloadQueue(3)
    assert q.take(0.0) is None
    for payload in (b"0", b"1", b"2", b"3", b"4"):
        q.put(payload)
    assert len(q) == 3 and (q.received, q.dropped) == (5, 2)
    assert [q.take(0.0) for _ in range(4)] == [b"2", b"3", b"4", None]
    q.put(b"5")  # room again: nothing more dropped
    assert q.take(0.0) == b"5" and q.dropped == 2


def test_the_truth_queue_wakes_a_waiting_taker():
    q = PayloadQueue()
    got: list[bytes | None] = []
    taker = threading.Thread(target=lambda: got.append(q.take(10.0)))
    taker.start()
    q.put(b"x")
    taker.join(10.0)
    assert got == [b"x"]


@pytest.mark.parametrize("capacity", [0, -1, 2.5, True], ids=repr)
def test_the_truth_queue_refuses_a_bad_capacity(capacity):
    with pytest.raises(ValueError, match="capacity"):
        PayloadQueue(capacity)


def test_observers_are_reproducible_and_distinct_by_id():
    def run_observer(observer_id, seed):
        settings = ObserverSettings(observer_id, FOV, noise=0.01, miss=0.5)
        observer = Observer(settings, sensor_rng(observer_id, seed))
        xy, _ = dense_particles(500)
        return observer.step(truth(0, xy), stamp=0.0)

    assert run_observer("o1", None) == run_observer("o1", None) == run_observer("o1", 0)
    assert run_observer("o1", 1) != run_observer("o1", 0)
    assert run_observer("o2", 0).ids.tolist() != run_observer("o1", 0).ids.tolist()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"observer_id": "a b"}, "forbidden"),
        ({"fov": (1.0, 0.0, 0.0, 1.0)}, "--fov needs xmin <= xmax"),
        ({"noise": -1.0}, "noise must be"),
        ({"miss": 2.0}, "miss must be"),
        ({"every": 0}, "--every must be at least 1"),
        ({"fov_velocity": (0.1, 0.0)}, "needs the domain's bounds"),
    ],
    ids=["id", "fov", "noise", "miss", "every", "moving-without-domain"],
)
def test_observer_settings_are_checked(changes, message):
    values = dict(observer_id="o1", fov=FOV)
    values.update(changes)
    with pytest.raises(ValueError, match=message):
        ObserverSettings(**values)


# --------------------------------------------------------------------------------------
# Command line.


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_takes_the_domain_from_a_flow_or_explicitly():
    args = parse("--id", "o1", "--fov", "0", "1", "0", "1", "--fov-velocity", "0.1", "0")
    with pytest.raises(ValueError, match="needs the domain's bounds"):
        settings_from_args(args)
    args = parse(
        "--id", "o1", "--fov", "0", "1", "-3", "0", "--fov-velocity", "0.1", "0",
        "--flow", "bickley_jet",
    )  # fmt: skip
    assert settings_from_args(args).bounds == flows.BickleyJet().bounds
    args = parse("--id", "o1", "--fov", "0", "1", "0", "1", "--domain", "0", "4", "0", "2")
    assert settings_from_args(args).bounds == ((0.0, 4.0), (0.0, 2.0))
    defaults = settings_from_args(parse("--id", "o1", "--fov", "0", "1", "0", "1"))
    assert (defaults.noise, defaults.miss, defaults.every) == (0.0, 0.0, 1)


def test_run_refuses_bad_settings_with_exit_2_before_any_session(caplog):
    args = parse("--id", "o1", "--fov", "0", "1", "0", "1", "--miss", "1.5")
    with caplog.at_level(logging.ERROR):
        assert run(args) == 2
    assert "miss must be a probability" in caplog.text
