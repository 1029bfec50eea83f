"""k-means on eigenfunctions and stable set numbers (a set keeps its number over time)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from sklearn.metrics import adjusted_rand_score

from estimator import OnlineCoherentSets
from estimator.clustering import (
    RESTART_SAMPLE,
    cluster_eigenfunctions,
    kmeans_plusplus,
    label_mapping,
    lloyd,
)
from robots.flows import DoubleGyre, advect, uniform_particles

PERMUTATIONS = [np.array(p) for p in itertools.permutations(range(3))]
PERMUTATION_IDS = ["".join(map(str, p)) for p in PERMUTATIONS]


@pytest.fixture(scope="module")
def blobs():
    """Three well separated blobs in 3-D (stand-ins for eigenfunction values) and the
    blob of each point."""
    rng = np.random.default_rng(0)
    means = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 1.0], [0.0, 6.0, -2.0]])
    truth = rng.permutation(np.repeat(np.arange(3), [50, 80, 30]))
    return means[truth] + 0.3 * rng.normal(size=(truth.size, 3)), truth


def test_kmeans_finds_the_blobs(blobs):
    values, truth = blobs
    clustering = cluster_eigenfunctions(values, 3, np.random.default_rng(1))
    assert adjusted_rand_score(truth, clustering.labels) == 1.0
    assert clustering.centers.shape == (3, 3)


def test_kmeans_on_more_points_than_the_restart_sample():
    """Restarts run on a subsample, the winner is refined on all points: labels must
    still be nearest-centre labels of every point, centres their means."""
    rng = np.random.default_rng(2)
    means = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    truth = rng.integers(3, size=RESTART_SAMPLE + 1500)
    values = means[truth] + 0.5 * rng.normal(size=(truth.size, 2))
    clustering = cluster_eigenfunctions(values, 3, rng)
    assert adjusted_rand_score(truth, clustering.labels) > 0.99
    nearest = ((values[:, None] - clustering.centers[None]) ** 2).sum(axis=2).argmin(axis=1)
    np.testing.assert_array_equal(clustering.labels, nearest)
    for j in range(3):
        np.testing.assert_allclose(clustering.centers[j], values[clustering.labels == j].mean(0))


def test_lloyd_converges_to_a_fixed_point(blobs):
    """At convergence each centre is its cluster's mean and each point is nearest its centre."""
    values, _ = blobs
    start = kmeans_plusplus(values, 3, np.random.default_rng(3))
    run = lloyd(values, start)
    for j in range(3):
        np.testing.assert_allclose(run.centers[j], values[run.labels == j].mean(axis=0))
    nearest = ((values[:, None] - run.centers[None]) ** 2).sum(axis=2)
    np.testing.assert_array_equal(run.labels, nearest.argmin(axis=1))
    np.testing.assert_allclose(run.inertia, nearest.min(axis=1).sum())


def test_kmeans_plusplus_with_fewer_distinct_points_than_sets():
    """Identical points cannot give k distinct centres; the seeding must not divide by zero."""
    centers = kmeans_plusplus(np.ones((10, 2)), 3, np.random.default_rng(0))
    np.testing.assert_array_equal(centers, np.ones((3, 2)))


@pytest.mark.parametrize("permutation", PERMUTATIONS, ids=PERMUTATION_IDS)
def test_label_mapping_undoes_a_permutation(blobs, permutation):
    """A renumbered copy of a clustering maps back onto the original numbers."""
    _, previous = blobs
    renumbered = permutation[previous]
    mapping = label_mapping(renumbered, previous, 3)
    np.testing.assert_array_equal(mapping[renumbered], previous)


def test_label_mapping_maximises_total_overlap():
    """Overlap (new x previous) [[5, 4], [4, 0]]: matching the biggest cell first (0->0)
    keeps 5 particles' numbers, the one-to-one optimum (0->1, 1->0) keeps 8."""
    new = np.array([0] * 5 + [0] * 4 + [1] * 4)
    previous = np.array([0] * 5 + [1] * 4 + [0] * 4)
    mapping = label_mapping(new, previous, 2)
    np.testing.assert_array_equal(mapping, [1, 0])
    assert (mapping[new] == previous).sum() == 8


def test_label_mapping_is_one_to_one_with_an_empty_set():
    """A set with no members still receives a number, and no number is used twice."""
    new = np.array([0, 0, 1, 1, 1])
    previous = np.array([2, 2, 0, 0, 0])
    mapping = label_mapping(new, previous, 3)
    assert sorted(mapping) == [0, 1, 2]
    np.testing.assert_array_equal(mapping[new], previous)


@pytest.mark.parametrize("permutation", PERMUTATIONS, ids=PERMUTATION_IDS)
def test_cluster_eigenfunctions_keeps_previous_numbers(blobs, permutation):
    """Given a previous clustering numbered arbitrarily, the new one uses its numbers, and
    the centres are reordered with the labels."""
    values, truth = blobs
    previous = permutation[truth]
    clustering = cluster_eigenfunctions(values, 3, np.random.default_rng(4), previous=previous)
    np.testing.assert_array_equal(clustering.labels, previous)
    for j in range(3):
        np.testing.assert_allclose(clustering.centers[j], values[previous == j].mean(axis=0))


def test_cluster_eigenfunctions_follows_a_changed_previous(blobs):
    """When the previous clustering differs (10 particles were elsewhere), each set takes
    the number of the previous set it overlaps most."""
    values, truth = blobs
    previous = np.array([2, 0, 1])[truth]
    moved = np.flatnonzero(truth == 1)[:10]
    previous[moved] = 1  # noise in the previous sets
    clustering = cluster_eigenfunctions(values, 3, np.random.default_rng(5), previous=previous)
    np.testing.assert_array_equal(clustering.labels, np.array([2, 0, 1])[truth])


# ---------------------------------------------------------------- labels over time


@pytest.fixture(scope="module")
def gyre_label_history():
    """Labels after each of 10 online updates on 300 double-gyre particles (t = 2..20)."""
    flow = DoubleGyre()
    x0 = uniform_particles(flow, 300, np.random.default_rng(0))
    trajectory = advect(flow, x0, np.linspace(0.0, 20.0, 11))
    est = OnlineCoherentSets(3, sigma=0.75, random_state=0).partial_fit(trajectory[0])
    history = []
    for snapshot in trajectory[1:]:
        history.append(est.partial_fit(snapshot).labels_.copy())
    return history


def best_agreement(labels, previous):
    """Largest fraction of unchanged labels over every renumbering of ``labels``."""
    return max((p[labels] == previous).mean() for p in PERMUTATIONS)


def test_labels_are_numbered_like_the_previous_solve(gyre_label_history):
    """Each solve's numbering is the best match to the previous one: the fraction of
    particles keeping their number equals the best over all renumberings (it would drop
    to ~1/3 or below if the numbers were arbitrary)."""
    for previous, labels in itertools.pairwise(gyre_label_history):
        assert (labels == previous).mean() == pytest.approx(best_agreement(labels, previous))


def test_sets_keep_their_numbers_once_the_operator_settles(gyre_label_history):
    """Over the last updates the sets hardly change (ARI) and neither do their numbers."""
    for previous, labels in itertools.pairwise(gyre_label_history[-6:]):
        assert adjusted_rand_score(previous, labels) >= 0.8
        assert (labels == previous).mean() >= 0.9


@pytest.mark.parametrize("n", [1, 2, 3, 4, 7])
def test_a_handful_of_points_is_clustered_with_every_search_full(n):
    """Fewer points than it takes to keep a quarter apart (a crowd's window with few
    people): every search is full, and labels and centres are still Lloyd's."""
    rng = np.random.default_rng(n)
    values = rng.normal(size=(n, 2))
    previous = np.arange(n) % 2
    clustering = cluster_eigenfunctions(values, 2, rng, previous=previous)
    nearest = ((values[:, None] - clustering.centers[None]) ** 2).sum(axis=2).argmin(axis=1)
    np.testing.assert_array_equal(clustering.labels, nearest)


@pytest.mark.parametrize("seed", range(4))
def test_pruned_searches_give_every_point_its_nearest_centre(seed):
    """LocalPoints searches again only the points a move of the centres could relabel.
    Centres that wander away from and back towards the last full search's (distances that
    are not monotone, as Lloyd's early steps) must still give every point its nearest
    centre, and sums, counts and inertia equal to a direct computation."""
    from estimator.clustering import LocalPoints

    rng = np.random.default_rng(seed)
    k = 4
    points = rng.normal(size=(3000, 3))
    local = LocalPoints(points)
    start = points[rng.choice(points.shape[0], k, replace=False)]
    for step in range(40):
        size = (0.3, 0.02, 0.001, 0.05)[step % 4] * rng.random()
        centers = start + size * rng.normal(size=start.shape)
        assignment = local.assign(centers)
        squared = ((points[:, None, :] - centers[None]) ** 2).sum(axis=2)
        nearest = squared.argmin(axis=1)
        np.testing.assert_array_equal(local.nearest(centers), nearest)
        np.testing.assert_array_equal(assignment.counts, np.bincount(nearest, minlength=k))
        for j in range(k):
            np.testing.assert_allclose(assignment.sums[j], points[nearest == j].sum(axis=0))
        np.testing.assert_allclose(assignment.inertia, squared.min(axis=1).sum(), rtol=1e-9)


class _Generic:
    """A point set seen only through the PointSet protocol (as a shard's reducer sees
    them), so lloyd_on takes its generic loop, not LocalPoints' compiled run."""

    def __init__(self, points):
        self._points = points

    def __getattr__(self, name):
        return getattr(self._points, name)


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_lloyd_run_is_the_generic_loop(seed):
    """LocalPoints' whole-run Lloyd (bounded searches, compiled) ends where the protocol's
    step-by-step loop ends, to the last bit, and every label is its point's nearest centre
    by a brute-force search."""
    from estimator.clustering import LocalPoints, lloyd_on

    rng = np.random.default_rng(seed)
    k, n, d = int(rng.integers(2, 10)), int(rng.integers(50, 4000)), int(rng.integers(1, 5))
    points = rng.normal(size=(n, d)) * rng.uniform(0.1, 10.0) + 5.0 * rng.normal(size=d)
    start = points[rng.choice(n, k, replace=False)]
    compiled = lloyd_on(LocalPoints(points), start)
    generic = lloyd_on(_Generic(LocalPoints(points)), start)
    np.testing.assert_array_equal(compiled.centers, generic.centers)
    assert compiled.inertia == generic.inertia
    squared = ((points[:, None, :] - compiled.centers[None]) ** 2).sum(axis=2)
    labels = LocalPoints(points).nearest(compiled.centers)
    np.testing.assert_array_equal(labels, squared.argmin(axis=1))
    means = np.stack([points[labels == j].mean(axis=0) for j in np.unique(labels)])
    np.testing.assert_allclose(compiled.centers[np.unique(labels)], means, rtol=1e-9, atol=1e-12)


def test_read_only_inputs_use_the_warmed_up_compiled_passes():
    """A message's arrays are read-only, and numba compiles a pass again for every new
    argument type (seconds, in the middle of a service's update): after warm_up, clustering
    read-only values and labels adds no compiled version of any pass."""
    from estimator import lloyd_passes
    from estimator.clustering import LocalPoints, lloyd_on

    lloyd_passes.warm_up()
    passes = [lloyd_passes.nearest_into, lloyd_passes.label_sums, lloyd_passes.relabel,
              lloyd_passes.lloyd_run, lloyd_passes.lloyd_bounded]  # fmt: skip
    warmed = [len(compiled.signatures) for compiled in passes]
    rng = np.random.default_rng(5)
    values, previous = rng.normal(size=(3000, 3)), np.arange(3000) % 3
    values.flags.writeable = previous.flags.writeable = False
    clustering = cluster_eigenfunctions(values, 3, rng, previous=previous)
    centres = clustering.centers.copy()
    centres.flags.writeable = False
    points = LocalPoints(values, previous)
    lloyd_on(points, centres)
    points.assign(centres + 0.01, against=centres)
    assert [len(compiled.signatures) for compiled in passes] == warmed
