"""k-means on the dominant eigenfunctions, with set numbers that stay put over time.

Cluster numbers from k-means are arbitrary per solve. A consumer that follows a coherent
set from one snapshot to the next needs the same set to keep its number, so every new
clustering is matched to the previous one (Hungarian assignment on the overlap of their
members) before it is returned.

Speed matters here (20,000 particles, an update every snapshot): Lloyd iterations are a
few numpy lines for the small k and dimension of this problem, and the restarts run on a
bounded subsample whose best centres are then refined on all points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

# k-means++ restarts look at this many points at most; the winner is refined on all.
RESTART_SAMPLE = 2000
# Once there is a previous clustering to start from, this many fresh restarts join it:
# the warm start follows the sets, the fresh ones keep a bad early start from sticking.
RESTARTS_WITH_PREVIOUS = 2
# A fresh run is refined on every point only when it beats the followed sets on the
# subsample by this fraction of their inertia there. Fitted to the subsample, it always wins
# there by a hair (the two optima differ by O(1 / sample size), ~5e-4 at 2,000 points):
# refining it then cost ten full Lloyd iterations per update to find the same sets.
FRESH_MARGIN = 0.01


@dataclass(frozen=True)
class Clustering:
    labels: np.ndarray
    centers: np.ndarray
    inertia: float


def _centroids(points: np.ndarray, labels: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Mean of each cluster; an empty cluster keeps its previous centre."""
    k = fallback.shape[0]
    counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, weights=col, minlength=k) for col in points.T], axis=1)
    centers = fallback.copy()
    filled = counts > 0
    centers[filled] = sums[filled] / counts[filled, None]
    return centers


def _nearest(points: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest centre and |p - c|^2 - |p|^2 for it (|p|^2 does not change which
    centre is nearest). A loop over the few centres beats a row-wise argmin by far."""
    partial = centers @ (-2.0 * points.T)
    partial += (centers * centers).sum(axis=1)[:, None]
    labels = np.zeros(points.shape[0], dtype=np.intp)
    best = partial[0].copy()
    for j in range(1, centers.shape[0]):
        closer = partial[j] < best
        labels[closer] = j
        np.minimum(best, partial[j], out=best)
    return labels, best


def _inertia(points: np.ndarray, centers: np.ndarray) -> float:
    _, best = _nearest(points, centers)
    return float(np.maximum(best + (points * points).sum(axis=1), 0.0).sum())


def lloyd(points: np.ndarray, centers: np.ndarray, max_iter: int = 100) -> Clustering:
    """Lloyd's k-means iterations from the given centres until no label changes."""
    labels, best = _nearest(points, centers)
    for _ in range(max_iter):
        centers = _centroids(points, labels, centers)
        new_labels, best = _nearest(points, centers)
        converged = np.array_equal(new_labels, labels)
        labels = new_labels
        if converged:
            break
    inertia = float(np.maximum(best + (points * points).sum(axis=1), 0.0).sum())
    return Clustering(labels, centers, inertia)


def kmeans_plusplus(points: np.ndarray, n_sets: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding: each next centre is the best of a few candidates drawn with
    probability proportional to the squared distance to the nearest centre so far (the
    greedy variant finds much better optima than plain k-means++ when some sets are small)."""
    n_trials = 2 + int(np.log(n_sets))
    centers = np.empty((n_sets, points.shape[1]))
    centers[0] = points[rng.integers(points.shape[0])]
    nearest = ((points - centers[0]) ** 2).sum(axis=1)
    for j in range(1, n_sets):
        total = nearest.sum()
        if total <= 0:  # fewer distinct points than sets: repeat one
            centers[j:] = centers[0]
            break
        candidates = rng.choice(points.shape[0], size=n_trials, p=nearest / total)
        distances = ((points[None, :, :] - points[candidates][:, None, :]) ** 2).sum(axis=2)
        potentials = np.minimum(nearest[None, :], distances)
        best = int(potentials.sum(axis=1).argmin())
        centers[j] = points[candidates[best]]
        nearest = potentials[best]
    return centers


def label_mapping(labels: np.ndarray, previous: np.ndarray, n_sets: int) -> np.ndarray:
    """``mapping[j]``: the number set j takes, that of the previous set it overlaps most
    (one-to-one, maximising the total overlap). ``previous`` may have had another number of
    sets: its numbers from ``n_sets`` up are not kept (every number stays below n_sets)."""
    overlap = np.zeros((n_sets, n_sets), dtype=np.int64)
    kept = previous < n_sets
    np.add.at(overlap, (labels[kept], previous[kept]), 1)
    rows, cols = linear_sum_assignment(overlap, maximize=True)
    mapping = np.empty(n_sets, dtype=np.intp)
    mapping[rows] = cols
    return mapping


def cluster_eigenfunctions(
    values: np.ndarray,
    n_sets: int,
    rng: np.random.Generator,
    *,
    previous: np.ndarray | None = None,
    previous_sets: int | None = None,
    n_init: int = 10,
) -> Clustering:
    """k-means on eigenfunction values (n x k).

    Without a previous clustering: the best of ``n_init`` greedy k-means++ runs on a
    subsample of at most ``RESTART_SAMPLE`` points, refined on every point.

    With one: Lloyd started from the previous sets' centroids in the new eigenfunction
    space (it follows each set as the eigenfunctions change), against the best of
    ``RESTARTS_WITH_PREVIOUS`` fresh runs. A fresh run that beats the followed sets on the
    subsample by ``FRESH_MARGIN`` (a different optimum, not the sample's own rounding of
    the same one) is refined on every point and compared there (with many sets, k-means
    has near-equal optima that a subsample cannot tell apart: choosing on the subsample
    made the sets flicker). Set numbers are then matched to ``previous``.

    ``previous_sets``: how many sets ``previous`` had (default ``n_sets``). When it differs
    (the count changed) there is nothing to follow: the fresh runs alone decide, and their
    numbers are then matched to ``previous`` as far as they go (all stay below n_sets).
    """
    n = values.shape[0]
    subsampled = n > RESTART_SAMPLE
    sample = values[rng.choice(n, RESTART_SAMPLE, replace=False)] if subsampled else values
    follow = previous is not None and previous_sets in (None, n_sets)
    restarts = min(n_init, RESTARTS_WITH_PREVIOUS) if follow else n_init
    starts = [kmeans_plusplus(sample, n_sets, rng) for _ in range(restarts)]
    fresh = min((lloyd(sample, start) for start in starts), key=lambda run: run.inertia)
    if previous is None or not follow:
        best = lloyd(values, fresh.centers) if subsampled else fresh
        return best if previous is None else _numbered_as(best, previous, n_sets)
    best = lloyd(values, _centroids(values, previous, fresh.centers))
    # Refining the fresh run on every point costs a full Lloyd: only when it may win.
    margin = FRESH_MARGIN if subsampled else 0.0  # on every point, the better one wins
    if fresh.inertia < (1.0 - margin) * _inertia(sample, best.centers):
        if subsampled:
            fresh = lloyd(values, fresh.centers)
        if fresh.inertia < best.inertia:
            best = fresh
    return _numbered_as(best, previous, n_sets)


def _numbered_as(best: Clustering, previous: np.ndarray, n_sets: int) -> Clustering:
    mapping = label_mapping(best.labels, previous, n_sets)
    centers = np.empty_like(best.centers)
    centers[mapping] = best.centers
    return Clustering(mapping[best.labels], centers, best.inertia)
