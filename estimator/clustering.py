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
from typing import Protocol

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


class PointSet(Protocol):
    """The points k-means runs on, seen only through sums over them: a local array
    (``LocalPoints``) or points spread over several shards whose partial sums a reducer
    adds up (estimator.sharding). One clustering code path serves both, so a sharded
    fusion's sets are the single fuser's, not an approximation tuned to agree."""

    @property
    def n(self) -> int: ...

    def rows(self, index: np.ndarray) -> np.ndarray:
        """The points at these indices (in this order)."""
        ...

    def assign(self, centers: np.ndarray, against: np.ndarray | None = None) -> Assignment:
        """Sums over the points labelled by their nearest of ``centers``; ``changed`` counts
        the points whose nearest differs from their nearest of ``against``."""
        ...

    def previous_sums(self, n_sets: int) -> Assignment:
        """Sums over the points labelled by the previous clustering."""
        ...

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        """Counts [nearest of centers, previous label] (n_sets x n_sets)."""
        ...


@dataclass(frozen=True)
class Assignment:
    """What Lloyd needs from one labelling: per-set coordinate sums and counts, the
    inertia, and how many labels changed. Partial assignments of disjoint points add up."""

    sums: np.ndarray
    counts: np.ndarray
    inertia: float = 0.0
    changed: int = 0

    def __add__(self, other: Assignment) -> Assignment:
        return Assignment(
            self.sums + other.sums,
            self.counts + other.counts,
            self.inertia + other.inertia,
            self.changed + other.changed,
        )


def centres_of(assignment: Assignment, fallback: np.ndarray) -> np.ndarray:
    """Mean of each cluster; an empty cluster keeps its previous centre."""
    centers = fallback.copy()
    filled = assignment.counts > 0
    centers[filled] = assignment.sums[filled] / assignment.counts[filled, None]
    return centers


def _sums(points: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, weights=col, minlength=k) for col in points.T], axis=1)
    return sums, counts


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


class LocalPoints:
    """A point set held in one array (optionally with the previous clustering's labels).
    The last labelling is kept, so Lloyd's convergence test costs no second search."""

    def __init__(self, points: np.ndarray, previous: np.ndarray | None = None):
        self.points = points
        self.previous = previous
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._norms: np.ndarray | None = None  # |p|^2, once: every Lloyd step's inertia needs it

    @property
    def n(self) -> int:
        return int(self.points.shape[0])

    def rows(self, index: np.ndarray) -> np.ndarray:
        return self.points[index]

    def nearest(self, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        last = self._last
        if last is not None and np.array_equal(last[0], centers):
            return last[1], last[2]
        labels, best = _nearest(self.points, centers)
        self._last = (centers.copy(), labels, best)
        return labels, best

    def assign(self, centers: np.ndarray, against: np.ndarray | None = None) -> Assignment:
        changed = 0
        if against is not None:
            before, _ = self.nearest(against)
            labels, best = self.nearest(centers)
            changed = int(np.count_nonzero(labels != before))
        else:
            labels, best = self.nearest(centers)
        sums, counts = _sums(self.points, labels, centers.shape[0])
        if self._norms is None:
            self._norms = (self.points * self.points).sum(axis=1)
        inertia = float(np.maximum(best + self._norms, 0.0).sum())
        return Assignment(sums, counts, inertia, changed)

    def previous_sums(self, n_sets: int) -> Assignment:
        if self.previous is None:
            raise ValueError("no previous clustering")
        return Assignment(*_sums(self.points, self.previous, n_sets))

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        if self.previous is None:
            raise ValueError("no previous clustering")
        labels, _ = self.nearest(centers)
        counts = np.zeros((n_sets, n_sets), dtype=np.int64)
        kept = self.previous < n_sets  # a previous clustering with more sets: not kept
        np.add.at(counts, (labels[kept], self.previous[kept]), 1)
        return counts


@dataclass(frozen=True)
class Centres:
    """Lloyd's result on a point set: its centres (the labels are each point's nearest)."""

    centers: np.ndarray
    inertia: float


def lloyd_on(points: PointSet, centers: np.ndarray, max_iter: int = 100) -> Centres:
    """Lloyd's k-means iterations from the given centres until no label changes."""
    assignment = points.assign(centers)
    for _ in range(max_iter):
        new_centers = centres_of(assignment, centers)
        assignment = points.assign(new_centers, against=centers)
        centers = new_centers
        if assignment.changed == 0:
            break
    return Centres(centers, assignment.inertia)


def lloyd(points: np.ndarray, centers: np.ndarray, max_iter: int = 100) -> Clustering:
    """Lloyd's k-means iterations from the given centres until no label changes."""
    local = LocalPoints(points)
    run = lloyd_on(local, centers, max_iter)
    return Clustering(local.nearest(run.centers)[0], run.centers, run.inertia)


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
    return mapping_of(overlap)


def mapping_of(overlap: np.ndarray) -> np.ndarray:
    """The one-to-one renumbering that maximises the total overlap [new set, previous set]."""
    rows, cols = linear_sum_assignment(overlap, maximize=True)
    n_sets = overlap.shape[0]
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
    """k-means on eigenfunction values (n x k): ``cluster_points`` on a local array.
    ``previous_sets``: how many sets ``previous`` had (default ``n_sets``)."""
    points = LocalPoints(values, previous)
    result = cluster_points(
        points,
        n_sets,
        rng,
        has_previous=previous is not None,
        follow=previous is not None and previous_sets in (None, n_sets),
        n_init=n_init,
    )
    labels, _ = points.nearest(result.found)
    return Clustering(result.mapping[labels], result.centers, result.inertia)


@dataclass(frozen=True)
class Result:
    """A clustering of a point set: ``found`` the centres as k-means found them (each point
    takes the nearest), ``mapping`` their set numbers (``centers[mapping] = found``)."""

    found: np.ndarray
    mapping: np.ndarray
    centers: np.ndarray
    inertia: float


def cluster_points(
    points: PointSet,
    n_sets: int,
    rng: np.random.Generator,
    *,
    has_previous: bool,
    follow: bool | None = None,
    n_init: int = 10,
) -> Result:
    """k-means on a point set, set numbers matched to the previous clustering's.

    Without a previous clustering: the best of ``n_init`` greedy k-means++ runs on a
    subsample of at most ``RESTART_SAMPLE`` points, refined on every point.

    With one: Lloyd started from the previous sets' centroids in the new eigenfunction
    space (it follows each set as the eigenfunctions change), against the best of
    ``RESTARTS_WITH_PREVIOUS`` fresh runs. A fresh run that beats the followed sets on the
    subsample by ``FRESH_MARGIN`` (a different optimum, not the sample's own rounding of
    the same one) is refined on every point and compared there (with many sets, k-means
    has near-equal optima that a subsample cannot tell apart: choosing on the subsample
    made the sets flicker). Set numbers are then matched to the previous ones.

    ``follow`` (default ``has_previous``) False: the previous clustering had another number
    of sets (the count changed), so there is nothing to follow: the fresh runs alone
    decide, and their numbers are then matched to the previous ones as far as they go (all
    stay below n_sets).
    """
    follow = has_previous if follow is None else follow
    n = points.n
    subsampled = n > RESTART_SAMPLE
    index = rng.choice(n, RESTART_SAMPLE, replace=False) if subsampled else np.arange(n)
    sample = points.rows(index)
    restarts = min(n_init, RESTARTS_WITH_PREVIOUS) if follow else n_init
    starts = [kmeans_plusplus(sample, n_sets, rng) for _ in range(restarts)]
    fresh = min((lloyd(sample, start) for start in starts), key=lambda run: run.inertia)
    if not follow:
        best = (
            lloyd_on(points, fresh.centers) if subsampled else Centres(fresh.centers, fresh.inertia)
        )
        if not has_previous:
            return Result(best.centers, np.arange(n_sets), best.centers, best.inertia)
    else:
        best = lloyd_on(points, centres_of(points.previous_sums(n_sets), fresh.centers))
        # Refining the fresh run on every point costs a full Lloyd: only when it may win.
        margin = FRESH_MARGIN if subsampled else 0.0  # on every point, the better one wins
        if fresh.inertia < (1.0 - margin) * _inertia(sample, best.centers):
            refined = (
                lloyd_on(points, fresh.centers)
                if subsampled
                else Centres(fresh.centers, fresh.inertia)
            )
            if refined.inertia < best.inertia:
                best = refined
    mapping = mapping_of(points.overlap(best.centers, n_sets))
    centers = np.empty_like(best.centers)
    centers[mapping] = best.centers
    return Result(best.centers, mapping, centers, best.inertia)
