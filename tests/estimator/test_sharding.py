"""Sharded fusion equals the single estimator: the same eigenvalues (double precision, to
rounding) and the same labels, for 1, 2 and 4 shards split by id or by region, with and
without missing rows, on both of k-means' paths (below and above the restart subsample)."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator import OnlineCoherentSets
from estimator.clustering import RESTART_SAMPLE, Assignment
from estimator.sharding import (
    Moments,
    Reducer,
    fit_sharded,
    gather,
    split,
)
from robots.flows import DoubleGyre, advect, uniform_particles


def gyre(n: int, seed: int, missing: float) -> np.ndarray:
    """n double-gyre particles at t = 0, 2, ..., 10, a fraction unobserved in each later
    snapshot (a different random set each time)."""
    flow = DoubleGyre()
    rng = np.random.default_rng(seed)
    trajectory = advect(flow, uniform_particles(flow, n, rng), np.linspace(0.0, 10.0, 6))
    for t in range(1, len(trajectory)):
        trajectory[t, rng.choice(n, int(missing * n), replace=False)] = np.nan
    return trajectory


def single(params: dict, trajectory: np.ndarray) -> tuple[list, list]:
    est = OnlineCoherentSets(**params)
    est.partial_fit(trajectory[0])
    eigenvalues, labels = [], []
    for snapshot in trajectory[1:]:
        est.partial_fit(snapshot)
        eigenvalues.append(est.eigenvalues_)
        labels.append(est.labels_)
    return eigenvalues, labels


def compare(params: dict, trajectory: np.ndarray, n_shards: int, how: str):
    """Largest eigenvalue difference, smallest ARI, and whether every label was equal."""
    n = trajectory.shape[1]
    eigenvalues, labels = single(params, trajectory)
    shard_of = split(np.arange(n), trajectory[0], n_shards, how)
    updates, owned = fit_sharded(OnlineCoherentSets(**params), trajectory, shard_of)
    assert len(updates) == len(eigenvalues)
    gathered = [gather(u.labels, owned, n) for u in updates]
    worst = max(
        float(np.abs(u.eigenvalues - e).max()) for u, e in zip(updates, eigenvalues, strict=True)
    )
    ari = min(adjusted_rand_score(a, b) for a, b in zip(labels, gathered, strict=True))
    same = all(np.array_equal(a, b) for a, b in zip(labels, gathered, strict=True))
    return worst, ari, same


CASES = [  # (n, missing fraction, centre): 600 clusters every point, 3000 a subsample
    pytest.param(600, 0.0, False, id="600-full"),
    pytest.param(600, 0.15, False, id="600-missing"),
    pytest.param(3000, 0.1, False, id="3000-missing"),
    pytest.param(600, 0.1, True, id="600-missing-centred"),
]


@pytest.mark.parametrize("how", ["id", "region"])
@pytest.mark.parametrize("n_shards", [1, 2, 4])
@pytest.mark.parametrize(("n", "missing", "centre"), CASES)
def test_double_precision_equals_the_single_estimator(n, missing, centre, n_shards, how):
    assert (n > RESTART_SAMPLE) == (n == 3000)
    params = {
        "n_sets": 4,
        "sigma": 0.3,
        "n_features": 60,
        "precision": "double",
        "centre": centre,
        "random_state": 7,
    }
    worst, ari, same = compare(params, gyre(n, seed=n + n_shards, missing=missing), n_shards, how)
    assert worst < 1e-9
    assert ari == 1.0
    assert same  # the set numbers too, not only the partition


@pytest.mark.parametrize("n_shards", [2, 4])
def test_single_precision_within_float32_rounding(n_shards):
    """In single precision the shards' float32 sums are added in another order than the
    single estimator's: rho^2 moves by float32 rounding (a few 1e-7), not more."""
    params = {"n_sets": 3, "sigma": 0.3, "n_features": 60, "precision": "single"}
    worst, ari, _ = compare({**params, "random_state": 3}, gyre(800, 5, 0.1), n_shards, "id")
    assert worst < 5e-6
    assert ari > 0.99


def test_one_shard_in_single_precision_is_the_single_estimator_bit_for_bit():
    params = {"n_sets": 3, "sigma": 0.3, "n_features": 40, "precision": "single"}
    worst, _, same = compare({**params, "random_state": 1}, gyre(500, 2, 0.2), 1, "id")
    assert worst == 0.0 and same


def test_an_empty_shard_and_a_shard_that_sees_nothing():
    """A shard whose particles are all unobserved in a snapshot adds nothing."""
    n = 400
    trajectory = gyre(n, 9, 0.0)
    shard_of = split(np.arange(n), trajectory[0], 3, "region")
    trajectory[2, shard_of == 1] = np.nan
    params = {"n_sets": 3, "sigma": 0.3, "n_features": 40, "precision": "double"}
    eigenvalues, labels = single({**params, "random_state": 2}, trajectory)
    updates, owned = fit_sharded(OnlineCoherentSets(**params, random_state=2), trajectory, shard_of)
    assert updates[1].n_observed == n - np.count_nonzero(shard_of == 1)
    for update, e, lab in zip(updates, eigenvalues, labels, strict=True):
        assert np.abs(update.eigenvalues - e).max() < 1e-9
        assert np.array_equal(gather(update.labels, owned, n), lab)


def test_moments_combine_as_one_argmax():
    """The larger magnitude wins; a tie goes to the lower particle index, as argmax does."""
    a = Moments(2, np.array([1.0, 1.0]), np.array([-3.0, 2.0]), np.array([5, 1]))
    b = Moments(3, np.array([2.0, 2.0]), np.array([3.0, -2.5]), np.array([4, 9]))
    both = a + b
    assert both.count == 5
    assert both.peak.tolist() == [3.0, -2.5] and both.peak_index.tolist() == [4, 9]
    assert (b + a).peak_index.tolist() == [4, 9]


def test_assignments_add():
    a = Assignment(np.ones((2, 3)), np.array([1, 2]), 1.5, 1)
    total = a + a
    assert total.counts.tolist() == [2, 4] and total.inertia == 3.0 and total.changed == 2


def test_refusals():
    with pytest.raises(ValueError, match="nystrom"):
        Reducer(OnlineCoherentSets(solver="exact"), 10, 2)
    with pytest.raises(ValueError, match="unknown split"):
        split(np.arange(4), np.zeros((4, 2)), 2, "colour")
    with pytest.raises(ValueError, match="int random_state"):
        Reducer(OnlineCoherentSets(n_sets=2, n_features=4), 10, 2)
    reducer = Reducer(OnlineCoherentSets(n_sets=2, n_features=4, random_state=0), 10, 2)
    with pytest.raises(ValueError, match="ascending"):
        reducer.shard(np.array([3, 1]))
    shard = reducer.shard(np.arange(5))
    with pytest.raises(ValueError, match="every particle must be observed"):
        shard.observe(np.full((5, 2), np.nan))
    with pytest.raises(ValueError, match="shape"):
        shard.observe(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="no reference"):
        reducer.update([shard])
