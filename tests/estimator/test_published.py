"""Queries are answered from what was published (estimator.published), not from the
estimator being updated. No zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import OnlineCoherentSets
from estimator.published import CHUNK, Published
from robots.flows import DoubleGyre, advect, uniform_particles
from swarm.wire.schemas import CoherentSets


def test_the_answer_is_the_published_estimators_even_after_later_updates():
    flow = DoubleGyre()
    trajectory = advect(
        flow, uniform_particles(flow, 120, np.random.default_rng(1)), np.arange(8.0)
    )
    est = OnlineCoherentSets(n_sets=3, sigma=0.75, n_features=30, random_state=0)
    for snapshot in trajectory[:3]:
        est.partial_fit(snapshot)
    points = np.random.default_rng(2).uniform(0, 1, (CHUNK + 100, 2)) * [2, 1]
    then = est.predict(points)
    sets = CoherentSets(
        t=2.0, step=3, ids=np.arange(120), labels=est.labels_, eigenvalues=est.eigenvalues_,
        n_sets=3, n_observed=120, stamp=1.0,
    )  # fmt: skip
    published = Published.of(sets, est)
    for snapshot in trajectory[3:]:  # the estimator goes on
        est.partial_fit(snapshot)
    reply = published.answer(points)
    assert reply.sets is sets
    np.testing.assert_array_equal(reply.labels, then)  # in chunks, as in one piece
    assert published.answer(None).labels is None


def test_nothing_published_answers_no_sets():
    assert Published().answer(np.zeros((3, 2))).sets is None


def test_probabilities_come_in_chunks_beside_labels_and_are_capped(monkeypatch):
    from estimator import published as module

    flow = DoubleGyre()
    trajectory = advect(
        flow, uniform_particles(flow, 120, np.random.default_rng(1)), np.arange(4.0)
    )
    est = OnlineCoherentSets(n_sets=3, sigma=0.75, n_features=30, random_state=0).fit(trajectory)
    sets = CoherentSets(
        t=3.0, step=4, ids=np.arange(120), labels=est.labels_, eigenvalues=est.eigenvalues_,
        n_sets=3, n_observed=120, stamp=1.0,
    )  # fmt: skip
    published = Published.of(sets, est)
    points = np.random.default_rng(2).uniform(0, 1, (CHUNK + 100, 2)) * [2, 1]
    reply = published.answer(points, probabilities=True)
    assert reply.probabilities.shape == (CHUNK + 100, 3)
    assert reply.probabilities.dtype == np.float32
    np.testing.assert_array_equal(reply.labels, est.predict(points))
    np.testing.assert_array_equal(reply.probabilities.argmax(axis=1), reply.labels)
    empty = published.answer(np.zeros((0, 2)), probabilities=True)
    assert empty.probabilities.shape == (0, 3) and empty.labels.shape == (0,)
    monkeypatch.setattr(module, "MAX_PROBABILITIES", 3 * 10)
    with pytest.raises(ValueError, match="11 points x 3 sets exceed 30 values"):
        published.answer(points[:11], probabilities=True)
    assert published.answer(points[:11]).labels.shape == (11,)  # labels alone still fit
