"""Membership confidence (estimator.confidence): soft assignments that agree with predict,
confidence_ in [0, 1] that survives a checkpoint, and calibration on small flows."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import OnlineCoherentSets
from estimator.calibration import decile_table, disagreement, run_case, small_case, summarise
from estimator.confidence import (
    boundary_margins,
    confidence_of,
    membership_confidence,
    soft_assignment,
)
from estimator.table1 import FULL_CASES
from robots.flows import DoubleGyre, advect, uniform_particles


@pytest.fixture(scope="module")
def fitted():
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 400, np.random.default_rng(3))
    trajectory = advect(flow, x0, np.linspace(0.0, 10.0, 21))
    est = OnlineCoherentSets(n_sets=3, sigma=0.75, n_features=60, eps=1e-5, random_state=0)
    return est.fit(trajectory)


def test_rows_sum_to_one_and_their_argmax_is_the_nearest_centre():
    rng = np.random.default_rng(0)
    for k in (2, 3, 9):
        values, centres = rng.normal(size=(500, k)), rng.normal(size=(k, k))
        proba = soft_assignment(values, centres)
        assert proba.shape == (500, k)
        np.testing.assert_allclose(proba.sum(axis=1), 1.0, atol=1e-12)
        nearest = ((values[:, None] - centres[None]) ** 2).sum(axis=2).argmin(axis=1)
        np.testing.assert_array_equal(proba.argmax(axis=1), nearest)
        confidence = membership_confidence(values, centres)
        np.testing.assert_allclose(confidence, confidence_of(proba), atol=1e-12)
        assert ((confidence >= 0) & (confidence <= 1)).all()


def test_the_margin_is_zero_on_the_boundary_and_one_at_the_centre():
    centres = np.array([[0.0, 0.0], [2.0, 0.0]])
    points = np.array([[0.0, 0.0], [1.0, 0.5], [0.5, 0.0], [2.0, 0.0]])
    margins = boundary_margins(points, centres)
    np.testing.assert_allclose(margins, [[0, 1], [0, 0], [0, 0.5], [1, 0]], atol=1e-12)
    confidence = membership_confidence(points, centres)
    assert confidence[1] == pytest.approx(0.0, abs=1e-12)  # on the boundary: either set
    assert confidence[0] == pytest.approx(confidence[3]) and confidence[0] > confidence[2] > 0
    # Scale-free: the same layout ten times larger is as sure.
    np.testing.assert_allclose(membership_confidence(10 * points, 10 * centres), confidence)


def test_coincident_centres_share_their_points_without_nan():
    centres = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]])
    proba = soft_assignment(np.array([[0.1, 0.0], [3.0, 0.1]]), centres)
    assert np.isfinite(proba).all()
    assert proba[0, 0] == pytest.approx(proba[0, 1]) and proba[1].argmax() == 2


def test_one_set_is_sure_everywhere():
    values = np.random.default_rng(1).normal(size=(5, 2))
    np.testing.assert_array_equal(soft_assignment(values, np.zeros((1, 2))), np.ones((5, 1)))
    np.testing.assert_array_equal(membership_confidence(values, np.zeros((1, 2))), np.ones(5))


def test_a_temperature_must_be_positive():
    with pytest.raises(ValueError, match="temperature must be positive"):
        soft_assignment(np.zeros((2, 2)), np.eye(2), temperature=0.0)


def test_the_estimator_gives_confidence_and_probabilities_that_agree_with_predict(fitted):
    est = fitted
    n = est.reference_.shape[0]
    assert est.confidence_.shape == (n,)
    assert ((est.confidence_ >= 0) & (est.confidence_ <= 1)).all()
    assert est.confidence_.std() > 0.05  # not a constant
    points = np.random.default_rng(5).uniform(0, 1, (3000, 2)) * [2, 1]
    proba = est.predict_proba(points)
    assert proba.shape == (3000, 3)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(proba.argmax(axis=1), est.predict(points))
    # At the particles' reference positions, the same as confidence_ (evaluated anew).
    np.testing.assert_allclose(
        confidence_of(est.predict_proba(est.reference_)), est.confidence_, atol=1e-3
    )
    with pytest.raises(ValueError, match="finite"):
        est.predict_proba([[np.nan, 0.0]])


def test_confidence_survives_a_checkpoint(fitted):
    again = OnlineCoherentSets.from_state(fitted.get_state())
    np.testing.assert_array_equal(again.confidence_, fitted.confidence_)


def test_disagreement_matches_sets_before_comparing():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert not disagreement(np.array([2, 2, 0, 0, 1, 1]), truth, 3).any()
    np.testing.assert_array_equal(
        disagreement(np.array([2, 2, 0, 1, 1, 1]), truth, 3), [0, 0, 0, 1, 0, 0]
    )


def test_a_confidence_that_knows_nothing_does_not_fall():
    rng = np.random.default_rng(0)
    wrong = rng.random(20_000) < 0.2
    table = decile_table(rng.random(20_000), wrong, rng)
    assert abs(table["disagreement"][0] - table["disagreement"][-1]) < 0.05
    assert 0.45 < table["auc"] < 0.55
    told = decile_table(np.where(wrong, 0.1, 0.9) + 0.01 * rng.random(20_000), wrong, rng)
    assert told["auc"] > 0.99 and told["disagreement"][0] == 1.0


def test_calibrated_on_a_small_double_gyre():
    """The least sure tenth of the labels holds most of the disagreement; the surest none."""
    case = small_case(FULL_CASES["double_gyre"])
    pooled, _ = run_case(case, progress=False)
    table = summarise(case, pooled)["offline_final_lag"]["scored"]["boundary_softmax"]
    lowest, highest = table["disagreement"][0], table["disagreement"][-1]
    assert lowest > 0.1 and lowest >= 20 * highest
    assert table["auc"] > 0.95
    # ... and better than the label's persistence, which barely knows.
    persistence = summarise(case, pooled)["offline_final_lag"]["scored"]["label_persistence"]
    assert table["auc"] > persistence["auc"] + 0.2


@pytest.mark.slow
def test_the_bickley_jet_falls_but_for_its_surest_decile():
    """As measured (docs/estimator.md): the lowest decile disagrees at least twice as often as
    the highest, and the middle deciles fall; the surest tenth holds sets that are wrong
    whole early in the run, which no margin can see."""
    case = small_case(FULL_CASES["bickley_jet"])
    pooled, _ = run_case(case, progress=False)
    table = summarise(case, pooled)["offline_final_lag"]["scored"]["boundary_softmax"]
    disagreement_ = table["disagreement"]
    assert disagreement_[0] >= 2 * disagreement_[-1]
    assert disagreement_[0] > disagreement_[2] > disagreement_[7]
    assert table["auc"] > 0.65


def test_with_an_automatic_set_count_the_columns_follow_the_count_in_force():
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 300, np.random.default_rng(4))
    trajectory = advect(flow, x0, np.linspace(0.0, 10.0, 11))
    est = OnlineCoherentSets(n_sets="auto", sigma=0.75, n_features=60, random_state=0)
    est.fit(trajectory)
    proba = est.predict_proba(x0[:50])
    assert proba.shape == (50, est.n_sets_)
    np.testing.assert_array_equal(proba.argmax(axis=1), est.predict(x0[:50]))
    assert est.confidence_.shape == (300,) and 0 <= est.confidence_.min() <= 1
