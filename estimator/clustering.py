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

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import linear_sum_assignment

# k-means++ restarts look at this many points at most; the winner is refined on all.
RESTART_SAMPLE = 2000
# Once there is a previous clustering to start from, this many fresh restarts join it:
# the warm start follows the sets, the fresh ones keep a bad early start from sticking.
RESTARTS_WITH_PREVIOUS = 2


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
    """Each set's coordinate sums and count, one bincount per coordinate: the same labels
    under other numbers give the same sums to the last bit (see ``lloyd``)."""
    counts = np.bincount(labels, minlength=k)
    sums = np.stack([np.bincount(labels, weights=col, minlength=k) for col in points.T], axis=1)
    return sums, counts


def _partials(points_t: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """|p - c|^2 - |p|^2 for every centre (rows) and point (columns). The points come
    transposed (d x n, contiguous; LocalPoints makes the copy once): the product on them
    measured faster than on the transposed view of an n x d array, the more so the more
    points (tools/update_pieces.py)."""
    partial: np.ndarray = (-2.0 * centers) @ points_t
    partial += (centers * centers).sum(axis=1)[:, None]
    return partial


def _nearest(points_t: np.ndarray, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest centre and |p - c|^2 - |p|^2 for it (|p|^2 does not change which
    centre is nearest). A loop over the few centres beats a row-wise argmin by far."""
    partial = _partials(points_t, centers)
    labels = np.zeros(partial.shape[1], dtype=np.intp)
    best = partial[0].copy()
    for j in range(1, centers.shape[0]):
        closer = partial[j] < best
        labels[closer] = j
        np.minimum(best, partial[j], out=best)
    return labels, best


def _two_nearest(
    points_t: np.ndarray, centers: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``_nearest`` and the second-nearest centre's |p - c|^2 - |p|^2 (inf for one centre)."""
    partial = _partials(points_t, centers)
    labels = np.zeros(partial.shape[1], dtype=np.intp)
    best = partial[0].copy()
    second = np.full(partial.shape[1], np.inf)
    for j in range(1, centers.shape[0]):
        closer = partial[j] < best
        labels[closer] = j
        np.minimum(second, np.where(closer, best, partial[j]), out=second)
        np.minimum(best, partial[j], out=best)
    return labels, best, second


def inertia_of(
    total_norm: float, centers: np.ndarray, sums: np.ndarray, counts: np.ndarray
) -> float:
    """sum |p - c(p)|^2 = sum |p|^2 + sum_j (n_j |c_j|^2 - 2 c_j . s_j), from each set's sums.
    The terms are added exactly rounded (fsum), so renumbering the sets (k-means restarts
    that found the same sets) cannot change the result, hence which restart wins."""
    per_set = counts * (centers * centers).sum(axis=1) - 2.0 * (centers * sums).sum(axis=1)
    return max(math.fsum([total_norm, *per_set.tolist()]), 0.0)


def _inertia(points: np.ndarray, centers: np.ndarray) -> float:
    labels, _ = _nearest(np.ascontiguousarray(points.T), centers)
    sums, counts = _sums(points, labels, centers.shape[0])
    return inertia_of(float((points * points).sum()), centers, sums, counts)


@dataclass(frozen=True)
class _Bounds:
    """A full search, and the few points whose label later centres may change.

    A point whose nearest centre is nearer than any other by ``gap`` (in distance) keeps its
    label while no centre has moved more than gap / 2 from ``centers`` (the triangle
    inequality). Points with a gap up to 2 ``reach`` are kept apart (``index``, their gaps
    and coordinates), so that while the centres stay within ``reach`` a search and the sums
    touch only them, not all n points.
    """

    centers: np.ndarray
    labels: np.ndarray
    reach: float
    index: np.ndarray
    gaps: np.ndarray
    points: np.ndarray
    points_t: np.ndarray


@dataclass(frozen=True)
class _Labelled:
    """The points labelled by their nearest of ``centers``, with each set's sums: the
    labels of ``bounds.index`` in ``near``, every other point's as in ``bounds.labels``."""

    centers: np.ndarray
    bounds: _Bounds
    near: np.ndarray
    sums: np.ndarray
    counts: np.ndarray

    @property
    def labels(self) -> np.ndarray:
        labels = self.bounds.labels.copy()
        labels[self.bounds.index] = self.near
        return labels


# The points kept apart for later searches are at most this fraction of them; past it,
# searching them all costs no more.
_NEAR_FRACTION = 0.25
# Bounds taken after the centres moved by M cover moves up to this many times M: Lloyd's
# later steps are smaller, and their sum is what the bounds must cover.
_REACH_FACTOR = 3.0


class LocalPoints:
    """A point set held in one array (optionally with the previous clustering's labels).

    Lloyd's iterations late in a run move few labels, and an update's k-means runs them
    from centres near the answer: after a full search, later searches look only at the
    points whose label the centres' moves could change (``_Bounds``), and the sums change
    by the points that changed label. Labels are every point's nearest centre, as a full
    search gives.
    """

    def __init__(self, points: np.ndarray, previous: np.ndarray | None = None):
        self.points = points
        self.previous = previous
        self._points_t = np.ascontiguousarray(points.T)
        self._norms = (points * points).sum(axis=1)
        self.total_norm = float(self._norms.sum())
        # Distances come from |p|^2 - 2 p.c + |c|^2: rounding leaves them this uncertain.
        self._slack = 1e-6 * (1.0 + float(np.sqrt(self._norms.max(initial=0.0))))
        self._bounds: _Bounds | None = None
        self._last: _Labelled | None = None
        self._changes: tuple[_Labelled | None, int] = (None, 0)  # since which labelling

    @property
    def n(self) -> int:
        return int(self.points.shape[0])

    def rows(self, index: np.ndarray) -> np.ndarray:
        return self.points[index]

    def nearest(self, centers: np.ndarray) -> np.ndarray:
        """Each point's nearest of ``centers``."""
        return self._labelled(centers).labels

    def _full_search(self, centers: np.ndarray, moved: float) -> _Bounds:
        labels, best, second = _two_nearest(self._points_t, centers)
        distance = np.sqrt(np.maximum(best + self._norms, 0.0))
        gaps = np.sqrt(np.maximum(second + self._norms, 0.0)) - distance
        reach = _REACH_FACTOR * moved  # inf for the first search: the cap below decides
        near = np.flatnonzero(gaps <= 2.0 * reach + self._slack)
        limit = int(_NEAR_FRACTION * self.n)
        if near.size > limit and limit == 0:  # a handful of points: every search is full
            near, reach = near[:0], 0.0
        elif near.size > limit:  # too many to keep apart: the closest ones, a shorter reach
            near = np.argpartition(gaps, limit)[:limit]
            reach = max((float(gaps[near].max()) - self._slack) / 2.0, 0.0)
        rows = self.points[near]
        return _Bounds(centers.copy(), labels, reach, near, gaps[near], rows, rows.T.copy())

    def _labelled(self, centers: np.ndarray) -> _Labelled:
        last = self._last
        if last is not None and np.array_equal(last.centers, centers):
            return last
        bounds, k = self._bounds, centers.shape[0]
        self._changes = (None, 0)  # set again below when counted
        moved = np.inf
        if bounds is not None and bounds.centers.shape == centers.shape:
            moved = float(np.sqrt(((centers - bounds.centers) ** 2).sum(axis=1)).max())
        if bounds is None or not moved <= bounds.reach:
            bounds = self._bounds = self._full_search(centers, moved)
            sums, counts = _sums(self.points, bounds.labels, k)
            near = bounds.labels[bounds.index]
        else:
            # From the full search's labels, not the last search's: the centres' distance
            # from the bounds' is not monotone, so a point revisited before may not be now,
            # and then its label is the full search's again.
            near = bounds.labels[bounds.index]
            revisit = np.flatnonzero(bounds.gaps <= 2.0 * moved + self._slack)
            near[revisit] = _nearest(bounds.points_t[:, revisit], centers)[0]
            if last is not None and last.bounds is bounds:
                changed = np.flatnonzero(near != last.near)
                self._changes = (last, int(changed.size))
                new, old = near[changed], last.near[changed]
                index = np.arange(k)[:, None]
                step = (new == index).astype(float) - (old == index)  # +1 joined, -1 left
                sums = last.sums + step @ bounds.points[changed]
                counts = last.counts + np.bincount(new, minlength=k) - np.bincount(old, minlength=k)
            else:
                labels = bounds.labels.copy()
                labels[bounds.index] = near
                sums, counts = _sums(self.points, labels, k)
        self._last = _Labelled(centers.copy(), bounds, near, sums, counts)
        return self._last

    def assign(self, centers: np.ndarray, against: np.ndarray | None = None) -> Assignment:
        changed = 0
        if against is not None:
            before = self._labelled(against)
            labelled = self._labelled(centers)
            if self._changes[0] is before:  # counted as the labels were updated
                changed = self._changes[1]
            elif labelled.bounds is before.bounds:  # only the points kept apart can differ
                changed = int(np.count_nonzero(labelled.near != before.near))
            else:
                changed = int(np.count_nonzero(labelled.labels != before.labels))
        else:
            labelled = self._labelled(centers)
        inertia = inertia_of(self.total_norm, centers, labelled.sums, labelled.counts)
        return Assignment(labelled.sums, labelled.counts, inertia, changed)

    def previous_sums(self, n_sets: int) -> Assignment:
        if self.previous is None:
            raise ValueError("no previous clustering")
        return Assignment(*_sums(self.points, self.previous, n_sets))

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
    """Lloyd's k-means iterations on one array from the given centres until no label
    changes: the restarts' path (a subsample, from seeds far from the answer, so most
    labels move and bounds would not pay). Each iteration is a handful of whole-array
    operations: the search, and every set's sums and count as one product with the
    points' indicator matrix."""
    points_t = np.ascontiguousarray(points.T)
    augmented = np.hstack([points, np.ones((points.shape[0], 1))])
    k, d = centers.shape
    index = np.arange(k)[:, None]
    labels, _ = _nearest(points_t, centers)
    for _ in range(max_iter):
        totals = (labels == index).astype(float) @ augmented
        centers = centres_of(Assignment(totals[:, :d], totals[:, d]), centers)
        new_labels, _ = _nearest(points_t, centers)
        if np.array_equal(new_labels, labels):
            break
        labels = new_labels
    # The sums again by bincount: restarts that found the same sets under other numbers
    # then tie exactly, and the first of them wins in every fusion, single or sharded.
    sums, counts = _sums(points, labels, k)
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


def aligned(centers: np.ndarray, to: np.ndarray) -> np.ndarray:
    """``centers`` reordered so that row j is the one paired with ``to[j]`` (one-to-one,
    least total squared distance)."""
    cost = ((centers[:, None, :] - to[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty_like(centers)
    out[cols] = centers[rows]
    return out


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
                # In the followed sets' order (the numbers are matched to the previous
                # sets' at the end anyway), the search bounds of the followed run hold.
                lloyd_on(points, aligned(fresh.centers, best.centers))
                if subsampled
                else Centres(fresh.centers, fresh.inertia)
            )
            if refined.inertia < best.inertia:
                best = refined
    mapping = mapping_of(points.overlap(best.centers, n_sets))
    centers = np.empty_like(best.centers)
    centers[mapping] = best.centers
    return Result(best.centers, mapping, centers, best.inertia)
