"""The crowd protocol (estimator.crowd): binning, the reference, the fill, the online
estimate with forgetting, and the protocol end to end on the hotel data."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator.crowd import (
    BinAccumulator,
    CrowdMonitor,
    CrowdSettings,
    bin_of,
    first_positions,
    fit_window,
    hold_filled,
    matched_labels,
    online_estimates,
    sequence_window,
)
from estimator.crowd.regions import KINDS
from swarm.wire.tracks import load_tracks as load_sequence

from .synthetic import three_streams, write_sequence

STREET = dict(steps=60, stride=1, window=60)  # the synthetic street at full resolution


def stream_of(ids: np.ndarray) -> np.ndarray:
    return np.where(ids < 100, 0, np.where(ids < 200, 1, 2))


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    rows, _ = three_streams()
    return load_sequence(write_sequence(tmp_path_factory.mktemp("street") / "street", rows))


# --------------------------------------------------------------------------------------
# Binning.


def test_bins_average_each_pedestrian_and_close_when_a_later_bin_starts():
    acc = BinAccumulator(1.2, window=10)
    assert acc.add(0.0, [1, 2], [[0.0, 0.0], [5.0, 5.0]]) == []
    assert acc.add(0.4, [1], [[1.0, 0.0]]) == []
    assert acc.add(1.2, [1], [[2.0, 0.0]]) == [0]  # t = 1.2 is bin 1: bin 0 closes
    assert acc.add(3.6, [3], [[9.0, 9.0]]) == [1]  # bin 2 is empty, bin 3 opens
    acc.flush()
    w = acc.current_window()
    assert w.bins.tolist() == [0, 1, 2, 3] and w.ids.tolist() == [1, 2, 3]
    np.testing.assert_allclose(w.positions[0, 0], [0.5, 0.0])  # mean of two observations
    np.testing.assert_allclose(w.positions[1, 0], [2.0, 0.0])
    assert np.isnan(w.positions[2]).all()  # the empty bin
    assert w.n_observations.tolist() == [3, 1, 1]
    np.testing.assert_allclose(w.first[0], [0.0, 0.0])
    np.testing.assert_allclose(w.last[0], [2.0, 0.0])
    assert (w.first_t[0], w.last_t[0]) == (0.0, 1.2)
    assert (w.start_t, w.end_t) == (0.0, pytest.approx(4.8))


def test_a_batch_for_a_closed_bin_is_late_and_ignored():
    acc = BinAccumulator(1.0, window=5)
    acc.add(0.5, [1], [[0.0, 0.0]])
    acc.add(1.5, [1], [[1.0, 0.0]])
    assert acc.add(0.9, [2], [[7.0, 7.0]]) == [] and acc.late == 1
    acc.flush()
    assert 2 not in acc.current_window().ids.tolist()


def test_the_window_forgets_bins_older_than_its_length():
    acc = BinAccumulator(1.0, window=3)
    for k in range(6):
        acc.add(k + 0.5, [k], [[float(k), 0.0]])
    acc.flush()
    w = acc.current_window()
    assert w.bins.tolist() == [3, 4, 5] and w.ids.tolist() == [3, 4, 5]


def test_bin_edges_belong_to_the_later_bin_despite_rounding():
    assert bin_of(0.4 * 12, 0.4 * 12) == 1
    assert bin_of(12 * 0.4 - 1e-12, 4.8) == 1
    assert bin_of(4.79, 4.8) == 0


def test_sample_aggregate_keeps_only_the_bins_first_instant():
    acc = BinAccumulator(1.2, window=5, aggregate="sample", sample_tolerance=0.2)
    acc.add(0.0, [1], [[0.0, 0.0]])
    acc.add(0.4, [1, 2], [[1.0, 0.0], [3.0, 3.0]])
    acc.flush()
    w = acc.current_window()
    assert w.ids.tolist() == [1]
    np.testing.assert_allclose(w.positions[0, 0], [0.0, 0.0])


def test_reference_is_the_first_position_and_hold_pads_both_ends():
    nan = np.nan
    p = np.array(
        [
            [[nan, nan], [0.0, 0.0]],
            [[1.0, 1.0], [nan, nan]],
            [[2.0, 2.0], [nan, nan]],
            [[nan, nan], [5.0, 5.0]],
        ]
    )
    np.testing.assert_array_equal(first_positions(p), [[1.0, 1.0], [0.0, 0.0]])
    held = hold_filled(p)
    np.testing.assert_array_equal(held[:, 0], [[1, 1], [1, 1], [2, 2], [2, 2]])
    np.testing.assert_array_equal(held[:, 1], [[0, 0], [0, 0], [0, 0], [5, 5]])
    with pytest.raises(ValueError, match="never seen"):
        first_positions(np.full((2, 1, 2), np.nan))


def test_matched_labels_follow_the_shared_pedestrians():
    prev_ids, prev = np.array([1, 2, 3, 4]), np.array([0, 0, 1, 2])
    ids, labels = np.array([2, 3, 4, 9]), np.array([2, 0, 1, 1])
    assert matched_labels(ids, labels, prev_ids, prev, 3).tolist() == [0, 1, 2, 2]


# --------------------------------------------------------------------------------------
# The fit on a synthetic street with a known answer.


@pytest.mark.parametrize("fill", ["hold", "missing"])
def test_equal_presence_streams_are_recovered_with_either_fill(tmp_path, fill):
    rows, _ = three_streams(still_steps=9)  # everyone seen for 9 steps
    seq = load_sequence(write_sequence(tmp_path / "s", rows))
    settings = CrowdSettings(**STREET, fill=fill)
    fit = fit_window(sequence_window(seq, settings), settings)
    assert fit.n_pedestrians == 36
    assert adjusted_rand_score(stream_of(fit.ids), fit.labels) == pytest.approx(1.0)


def test_missing_data_weighs_pedestrians_by_presence_and_hold_does_not(street):
    # The reason for fill="hold" (see estimator.crowd): the standing people are seen
    # 20 steps, the walkers 9. With the estimator's missing-data convention the dominant
    # eigenfunctions follow who is seen longest and the three streams are lost.
    scores = {}
    for fill in ("hold", "missing"):
        settings = CrowdSettings(**STREET, fill=fill)
        fit = fit_window(sequence_window(street, settings), settings)
        scores[fill] = adjusted_rand_score(stream_of(fit.ids), fit.labels)
    assert scores["hold"] == pytest.approx(1.0)
    assert scores["missing"] < 0.6


def test_the_fit_is_deterministic_and_solvers_agree(hotel):
    settings = CrowdSettings()
    window = sequence_window(hotel, settings)
    a, b = fit_window(window, settings), fit_window(window, settings)
    np.testing.assert_array_equal(a.labels, b.labels)
    exact = fit_window(window, dataclasses.replace(settings, solver="exact"))
    # Degree 2 in 2-D: 6 features, so the Nystrom solver is the exact operator.
    np.testing.assert_allclose(exact.eigenvalues, a.eigenvalues, rtol=1e-6, atol=1e-9)
    assert adjusted_rand_score(exact.labels, a.labels) == pytest.approx(1.0)


def test_labels_depend_on_the_reference_position_only(tmp_path):
    # A pedestrian who walks exactly like another (same track, another id) is in its set.
    rows, _ = three_streams(per_stream=8)
    twins = [(f, i + 1000, x, y) for f, i, x, y in rows if i in (3, 104, 205)]
    seq = load_sequence(write_sequence(tmp_path / "twins", sorted(rows + twins)))
    settings = CrowdSettings(**STREET)
    fit = fit_window(sequence_window(seq, settings), settings)
    label = dict(zip(fit.ids.tolist(), fit.labels.tolist(), strict=True))
    for pid in (3, 104, 205):
        assert label[pid] == label[pid + 1000]
    np.testing.assert_array_equal(fit.predict(fit.reference), fit.labels)


def test_too_few_pedestrians_give_no_fit(tmp_path):
    rows = [(1, 1, 0.0, 0.0), (11, 1, 0.5, 0.0), (11, 2, 3.0, 3.0)]
    seq = load_sequence(write_sequence(tmp_path / "two", rows))
    settings = CrowdSettings(steps=5, stride=1)
    assert fit_window(sequence_window(seq, settings), settings) is None


def test_settings_are_checked_by_name():
    with pytest.raises(ValueError, match="stride"):
        CrowdSettings(stride=0)
    with pytest.raises(ValueError, match="fill"):
        CrowdSettings(fill="zero")
    with pytest.raises(ValueError, match="decay"):
        CrowdSettings(decay=0.0)
    with pytest.raises(ValueError, match="multiple of stride"):
        sequence_window(None, CrowdSettings(start=5))  # checked before the data is read


# --------------------------------------------------------------------------------------
# The protocol end to end on hotel.


def test_hotel_protocol_tracks_everyone_in_the_window(hotel, hotel_table):
    settings = CrowdSettings()
    window = sequence_window(hotel, settings)
    fit = fit_window(window, settings)
    # 51 bins of 12 annotation steps (4.8 s) from the start: t in [0, 244.8).
    assert window.n_steps == 51 and window.bin_seconds == pytest.approx(4.8)
    times = (hotel_table[:, 0] - 1) / 25.0
    expected = np.unique(hotel_table[times < 244.8 - 1e-9, 1]).astype(int)
    np.testing.assert_array_equal(fit.ids, expected)
    assert fit.n_pedestrians == 118
    assert fit.n_snapshots == 51  # held, even a bin nobody was annotated in is a snapshot
    missing = fit_window(window, dataclasses.replace(settings, fill="missing"))
    assert missing.n_snapshots == int(window.seen.any(axis=1).sum()) < 51  # ... else skipped
    # Every bin a pedestrian was annotated in holds its mean position there.
    pid = int(fit.ids[10])
    t, xy = hotel.trajectory(pid)
    k = np.floor(t / 4.8 + 1e-9).astype(int)
    for b in np.unique(k):
        np.testing.assert_allclose(window.positions[b, 10], xy[k == b].mean(axis=0))
    np.testing.assert_allclose(fit.reference[10], xy[k == k.min()].mean(axis=0))
    assert set(fit.labels.tolist()) == {0, 1, 2}
    assert fit.eigenvalues.shape == (3,) and (np.diff(fit.eigenvalues) <= 1e-12).all()


def test_online_estimate_forgets_and_equals_a_monitor_fed_at_once(hotel):
    settings = CrowdSettings(window=10)
    part = [f for f in hotel.snapshots() if f[0] < 120.0]
    monitor = CrowdMonitor(settings, hotel.dt)
    estimates = []
    for t, ids, positions in part:
        if monitor.add(t, ids, positions):
            estimates.append(monitor.estimate())
    monitor.flush()
    last = monitor.estimate()
    # The window holds the last 10 bins (48 s) only: nobody gone before them is tracked.
    assert last.fit.window.n_steps == 10
    assert last.fit.window.start_t == pytest.approx(last.t - 48.0)
    gone = [pid for pid in np.unique(hotel.ids[hotel.times < last.t - 48.0 - 1e-9])
            if hotel.times[hotel.ids == pid].max() < last.t - 48.0 - 1e-9]  # fmt: skip
    assert gone and not set(gone) & set(last.fit.ids.tolist())
    # A monitor that skips every intermediate estimate (a live service behind) ends with
    # the same sets.
    skipping = CrowdMonitor(settings, hotel.dt)
    for t, ids, positions in part:
        skipping.add(t, ids, positions)
    skipping.flush()
    other = skipping.estimate()
    assert {frozenset(r.members): r.kind for r in other.regions} == {
        frozenset(r.members): r.kind for r in last.regions
    }
    # Set numbers follow from one estimate to the next: most pedestrians keep theirs.
    a, b = estimates[-2].fit, estimates[-1].fit
    common, i, j = np.intersect1d(a.ids, b.ids, return_indices=True)
    assert common.size > 10 and (a.labels[i] == b.labels[j]).mean() > 0.5


def test_decay_weighs_recent_bins_more(hotel):
    base = CrowdSettings(steps=20)
    window = sequence_window(hotel, base)
    flat = fit_window(window, base)
    decayed = fit_window(window, dataclasses.replace(base, decay=0.5))
    assert decayed.ids.tolist() == flat.ids.tolist()
    assert not np.allclose(decayed.eigenvalues, flat.eigenvalues, rtol=1e-3)


def test_online_over_a_sequence_with_gaps_and_people_standing_still(tmp_path):
    rows, _ = three_streams()
    rows = [r for r in rows if not 101 <= r[0] <= 171]  # 8 annotation steps nobody annotated
    seq = load_sequence(write_sequence(tmp_path / "gaps", rows))
    assert seq.annotated_steps.size < seq.n_steps
    estimates = online_estimates(seq, CrowdSettings(stride=2, window=8))
    assert len(estimates) > 10
    assert [e.bin for e in estimates] == sorted({e.bin for e in estimates})
    for e in estimates:
        assert all(r.kind in KINDS for r in e.regions)
        assert sum(len(r.members) for r in e.regions) == e.fit.n_pedestrians
    assert any(r.kind == "waiting" for e in estimates for r in e.regions)
