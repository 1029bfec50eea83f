"""planner.tracks: fused positions from sets messages, into the strategy's SetTracks."""

import numpy as np
import pytest

from planner.tracks import TrackBook
from swarm.wire.schemas import CoherentSets


def sets_at(t, ids, positions, labels=None):
    ids = np.asarray(ids)
    labels = np.zeros(ids.size, dtype=np.int64) if labels is None else np.asarray(labels)
    return CoherentSets(
        t=t,
        step=int(t),
        ids=ids,
        labels=labels,
        eigenvalues=np.array([1.0]),
        n_sets=int(labels.max()) + 1,
        n_observed=ids.size,
        stamp=0.0,
        positions=np.asarray(positions, dtype=float),
    )


def test_tracks_follow_ids_whatever_the_row_order():
    book = TrackBook()
    assert book.add(sets_at(1.0, [3, 5, 9], [[0, 0], [1, 1], [2, 2]]))
    assert book.add(sets_at(2.0, [9, 3, 5], [[2.5, 2], [0.5, 0], [1.5, 1]]))
    tracks = book.set_tracks(np.array([5, 9, 3]), np.array([1, 2, 0]))
    np.testing.assert_array_equal(tracks.labels, [0, 1, 2])  # in the book's order 3, 5, 9
    np.testing.assert_array_equal(tracks.times, [1.0, 2.0])
    np.testing.assert_array_equal(tracks.positions[1], [[0.5, 0], [1.5, 1], [2.5, 2]])


def test_unseen_at_the_first_sample_is_left_out_and_later_gaps_are_nan():
    book = TrackBook()
    book.add(sets_at(1.0, [1, 2], [[0, 0], [np.nan, np.nan]]))
    book.add(sets_at(2.0, [1, 2, 7], [[np.nan, np.nan], [1, 1], [3, 3]]))
    np.testing.assert_array_equal(book.ids, [1])
    tracks = book.set_tracks(np.array([1, 2]), np.array([0, 1]))
    assert tracks.positions.shape == (2, 1, 2)
    assert np.isnan(tracks.positions[1]).all()


def test_old_repeated_and_positionless_messages_are_ignored():
    book = TrackBook()
    book.add(sets_at(2.0, [1], [[0, 0]]))
    assert not book.add(sets_at(2.0, [1], [[5, 5]]))
    assert not book.add(sets_at(1.0, [1], [[5, 5]]))
    bare = sets_at(3.0, [1], [[0, 0]])
    object.__setattr__(bare, "positions", None)
    assert not book.add(bare)
    assert (book.samples, book.ignored) == (1, 3)


def test_memory_is_bounded_by_thinning_keeping_the_reference():
    book = TrackBook(max_samples=10)
    for k in range(100):
        book.add(sets_at(float(k + 1), [1], [[k, 0]]))
    assert book.samples <= 10
    tracks = book.set_tracks(np.array([1]), np.array([0]))
    assert tracks.times[0] == 1.0 and np.all(np.diff(tracks.times) > 0)


def test_errors_say_what_is_missing():
    book = TrackBook()
    with pytest.raises(ValueError, match="no fused positions"):
        book.set_tracks(np.array([1]), np.array([0]))
    book.add(sets_at(1.0, [1], [[0, 0]]))
    with pytest.raises(ValueError, match="label none"):
        book.set_tracks(np.array([2]), np.array([0]))
    with pytest.raises(ValueError, match="at least 2"):
        TrackBook(max_samples=1)
