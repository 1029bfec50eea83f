"""k-means on the dominant eigenfunctions, with set numbers that stay put over time.

Cluster numbers from k-means are arbitrary per solve. A consumer that follows a coherent
set from one snapshot to the next needs the same set to keep its number, so every new
clustering is matched to the previous one (Hungarian assignment on the overlap of their
members) before it is returned.

Speed matters here (20,000 particles, an update every snapshot): each pass of Lloyd's
iterations is one compiled call (estimator.lloyd_passes), and the restarts run on a
bounded subsample whose best centres are then refined on all points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

from .lloyd_passes import label_sums, lloyd_bounded, lloyd_run, nearest_into, relabel

# k-means++ restarts look at this many points at most; the winner is refined on all.
RESTART_SAMPLE = 2000
# Once there is a previous clustering to start from, this many fresh restarts join it:
# the warm start follows the sets, the fresh ones keep a bad early start from sticking.
RESTARTS_WITH_PREVIOUS = 2
# A refined restart replaces the followed sets only when its inertia is lower by more than
# this fraction. Below it the two are a tie the arithmetic cannot break: single-precision
# eigenfunction values differ from double ones by up to a few 1e-6, and that was enough to
# send the two precisions to different ones of two such fixed points (swarm bench
# estimator's worst snapshot); a tie keeps the followed sets, which also keeps them still.
INERTIA_TIE = 1e-6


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


# The compiled passes are compiled once per argument type, layout and writability (a
# message's arrays are read-only): these give each argument the one type the passes were
# warmed up with (lloyd_passes.warm_up), copying only when it has another.
def _as_passes_take(array: np.ndarray, dtype: type) -> np.ndarray:
    return np.require(array, dtype, ["C_CONTIGUOUS", "WRITEABLE"])


def _transposed(points: np.ndarray) -> np.ndarray:
    return _as_passes_take(points.T, np.float64)


def _centres(centers: np.ndarray) -> np.ndarray:
    return _as_passes_take(centers, np.float64)


def _sums(points_t: np.ndarray, labels: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each set's coordinate sums and count from the transposed points (d x n), its points
    added in point order: the same labels under other numbers give the same sums to the
    last bit (see ``lloyd``)."""
    sums, counts = label_sums(points_t, _as_passes_take(labels, np.intp), int(k))
    return sums, counts


def _nearest(points_t: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Index of each point's nearest centre (points transposed, d x n)."""
    labels = np.empty(points_t.shape[1], dtype=np.intp)
    nearest_into(points_t, _centres(centers), labels, np.empty(points_t.shape[1]))
    return labels


def inertia_of(
    total_norm: float, centers: np.ndarray, sums: np.ndarray, counts: np.ndarray
) -> float:
    """sum |p - c(p)|^2 = sum |p|^2 + sum_j (n_j |c_j|^2 - 2 c_j . s_j), from each set's sums.
    The terms are added exactly rounded (fsum), so renumbering the sets (k-means restarts
    that found the same sets) cannot change the result, hence which restart wins."""
    per_set = counts * (centers * centers).sum(axis=1) - 2.0 * (centers * sums).sum(axis=1)
    return max(math.fsum([total_norm, *per_set.tolist()]), 0.0)


def _inertia(points: np.ndarray, centers: np.ndarray) -> float:
    points_t = _transposed(points)
    sums, counts = _sums(points_t, _nearest(points_t, centers), centers.shape[0])
    return inertia_of(float((points * points).sum()), centers, sums, counts)


@dataclass(frozen=True)
class _Labelled:
    """Every point labelled by its nearest of ``centers``, with each set's sums."""

    centers: np.ndarray
    labels: np.ndarray
    sums: np.ndarray
    counts: np.ndarray


class LocalPoints:
    """A point set held in one array (optionally with the previous clustering's labels).

    Every label is the point's nearest centre (estimator.lloyd_passes). A search from the
    last one's labels changes the sums by the points that changed set instead of adding
    them all up again, and a whole Lloyd run (``lloyd``) is one compiled call that searches
    at each step only the points the centres' moves could relabel.
    """

    def __init__(self, points: np.ndarray, previous: np.ndarray | None = None):
        self.points = points
        self.previous = previous
        self._points_t = _transposed(points)
        norms = np.einsum("ij,ij->i", points, points)
        self.total_norm = float(norms.sum())
        # The bounds on distances are sums of rounded square roots: this covers their error.
        self._slack = 1e-9 * (1.0 + math.sqrt(float(norms.max(initial=0.0))))
        self._last: _Labelled | None = None

    @property
    def n(self) -> int:
        return int(self.points.shape[0])

    def rows(self, index: np.ndarray) -> np.ndarray:
        return self.points[index]

    def nearest(self, centers: np.ndarray) -> np.ndarray:
        """Each point's nearest of ``centers``."""
        return self._labelled(centers).labels

    def _labelled(self, centers: np.ndarray) -> _Labelled:
        last = self._last
        if last is not None and np.array_equal(last.centers, centers):
            return last
        labels = _nearest(self._points_t, centers)
        self._last = _Labelled(centers.copy(), labels, *_sums(self._points_t, labels, len(centers)))
        return self._last

    def _moved_from(self, before: _Labelled, centers: np.ndarray) -> tuple[_Labelled, int]:
        """The labelling for ``centers`` from ``before``'s, and how many labels changed."""
        labels, sums, counts = before.labels.copy(), before.sums.copy(), before.counts.copy()
        changed = relabel(self._points_t, _centres(centers), labels, sums, counts)
        self._last = _Labelled(centers.copy(), labels, sums, counts)
        return self._last, int(changed)

    def assign(self, centers: np.ndarray, against: np.ndarray | None = None) -> Assignment:
        changed = 0
        if against is None:
            labelled = self._labelled(centers)
        elif np.array_equal(against, centers):
            labelled = self._labelled(centers)
        else:
            labelled, changed = self._moved_from(self._labelled(against), centers)
        inertia = inertia_of(self.total_norm, centers, labelled.sums, labelled.counts)
        return Assignment(labelled.sums.copy(), labelled.counts.copy(), inertia, changed)

    def lloyd(self, centers: np.ndarray, max_iter: int) -> Centres:
        """``lloyd_on`` this point set, with the same result as its generic loop."""
        labels, found, sums, counts = lloyd_bounded(
            self._points_t, _centres(centers), int(max_iter), self._slack
        )
        self._last = _Labelled(found.copy(), labels, sums, counts)
        return Centres(found, inertia_of(self.total_norm, found, sums, counts))

    def previous_sums(self, n_sets: int) -> Assignment:
        if self.previous is None:
            raise ValueError("no previous clustering")
        return Assignment(*_sums(self._points_t, self.previous, n_sets))

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        if self.previous is None:
            raise ValueError("no previous clustering")
        return overlap_counts(self.nearest(centers), self.previous, n_sets)


@dataclass(frozen=True)
class Centres:
    """Lloyd's result on a point set: its centres (the labels are each point's nearest)."""

    centers: np.ndarray
    inertia: float


def lloyd_on(points: PointSet, centers: np.ndarray, max_iter: int = 100) -> Centres:
    """Lloyd's k-means iterations from the given centres until no label changes (a local
    array's run is compiled whole, ``LocalPoints.lloyd``)."""
    if isinstance(points, LocalPoints):
        return points.lloyd(centers, max_iter)
    assignment = points.assign(centers)
    for _ in range(max_iter):
        new_centers = centres_of(assignment, centers)
        assignment = points.assign(new_centers, against=centers)
        centers = new_centers
        if assignment.changed == 0:
            break
    return Centres(centers, assignment.inertia)


def lloyd(points: np.ndarray, centers: np.ndarray, max_iter: int = 100) -> Clustering:
    """Lloyd's k-means iterations on one array from the given centres until no label
    changes: the restarts' path (a subsample, from seeds far from the answer), the whole
    run one compiled call (estimator.lloyd_passes)."""
    points_t = _transposed(points)
    labels, centers = lloyd_run(points_t, _centres(centers), int(max_iter))
    # Centres and inertia from the sums in point order: restarts that found the same sets
    # under other numbers then tie exactly, and the first of them wins in every fusion,
    # single or sharded.
    sums, counts = _sums(points_t, labels, centers.shape[0])
    centers = centres_of(Assignment(sums, counts), centers)
    total_norm = float((points * points).sum())
    return Clustering(labels, centers, inertia_of(total_norm, centers, sums, counts))


def kmeans_plusplus(points: np.ndarray, n_sets: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding: each next centre is the best of a few candidates drawn with
    probability proportional to the squared distance to the nearest centre so far (the
    greedy variant finds much better optima than plain k-means++ when some sets are small)."""
    n_trials = 2 + int(np.log(n_sets))
    points_t = np.ascontiguousarray(points.T)  # squared distances by coordinate rows

    def squared_distances(to: np.ndarray) -> np.ndarray:  # (len(to), n)
        out = (points_t[0] - to[:, :1]) ** 2
        for axis in range(1, points_t.shape[0]):
            out += (points_t[axis] - to[:, axis : axis + 1]) ** 2
        return out

    centers = np.empty((n_sets, points.shape[1]))
    centers[0] = points[rng.integers(points.shape[0])]
    nearest = squared_distances(centers[:1])[0]
    for j in range(1, n_sets):
        total = nearest.sum()
        if total <= 0:  # fewer distinct points than sets: repeat one
            centers[j:] = centers[0]
            break
        candidates = rng.choice(points.shape[0], size=n_trials, p=nearest / total)
        potentials = np.minimum(nearest[None, :], squared_distances(points[candidates]))
        best = int(potentials.sum(axis=1).argmin())
        centers[j] = points[candidates[best]]
        nearest = potentials[best]
    return centers


def label_mapping(labels: np.ndarray, previous: np.ndarray, n_sets: int) -> np.ndarray:
    """``mapping[j]``: the number set j takes, that of the previous set it overlaps most
    (one-to-one, maximising the total overlap). ``previous`` may have had another number of
    sets: its numbers from ``n_sets`` up are not kept (every number stays below n_sets)."""
    return mapping_of(overlap_counts(labels, previous, n_sets))


def overlap_counts(labels: np.ndarray, previous: np.ndarray, n_sets: int) -> np.ndarray:
    """Counts [label, previous label] (n_sets x n_sets); a previous clustering with more
    sets has its numbers from n_sets up left out."""
    kept = previous < n_sets
    pairs = labels[kept] * n_sets + previous[kept]
    return np.bincount(pairs, minlength=n_sets * n_sets).reshape(n_sets, n_sets)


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
    labels = points.nearest(result.found)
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
    subsample is refined on every point and compared there (with many sets, k-means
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
        # k-means on eigenfunctions has many nearby fixed points: the refined run often ends
        # at another one, a little better, than the followed run.
        if fresh.inertia < _inertia(sample, best.centers):
            refined = (
                lloyd_on(points, fresh.centers)
                if subsampled
                else Centres(fresh.centers, fresh.inertia)
            )
            if refined.inertia < best.inertia * (1.0 - INERTIA_TIE):
                best = refined
    mapping = mapping_of(points.overlap(best.centers, n_sets))
    centers = np.empty_like(best.centers)
    centers[mapping] = best.centers
    return Result(best.centers, mapping, centers, best.inertia)
