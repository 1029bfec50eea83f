"""Queries are answered from what was published (estimator.published), not from the
estimator being updated. No zenoh."""

from __future__ import annotations

import numpy as np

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
