"""Lloyd's passes over the points, compiled (numba).

k-means on eigenfunction values has few centres (the sets) in few dimensions, but Lloyd's
iterations there take tens of small steps: with numpy each step is a dozen whole-array
calls whose overhead, not their arithmetic, was most of an update's clustering time
(tools/update_pieces.py). Compiled, one call does a whole pass, and a restart's whole run.

Points come transposed (d x n, contiguous): each pass runs along a coordinate row, which
the compiler turns into vector instructions. Distances are |p - c|^2 summed over the
coordinates in order, without fastmath, so every result is the same on every run and a
point's label depends only on its distances (ties go to the lower centre number).

The per-set sums add each set's points in point order (``label_sums``): the same partition
under other set numbers gives the same sums to the last bit, so k-means restarts that found
the same sets tie exactly on their inertia (estimator.clustering.lloyd).
"""

from __future__ import annotations

import numpy as np
from numba import njit

# cache=True: compiled once per machine into __pycache__, not at every process start.


@njit(cache=True, nogil=True)
def nearest_into(points_t, centers, labels, best):  # pragma: no cover - compiled
    """Each point's nearest centre into ``labels`` and its squared distance into ``best``."""
    d, n = points_t.shape
    distance = np.empty(n)
    for j in range(centers.shape[0]):
        distance[:] = 0.0
        for a in range(d):
            centre = centers[j, a]
            row = points_t[a]
            for i in range(n):
                gap = row[i] - centre
                distance[i] += gap * gap
        for i in range(n):
            if j == 0 or distance[i] < best[i]:
                best[i] = distance[i]
                labels[i] = j


@njit(cache=True, nogil=True)
def label_sums(points_t, labels, k):  # pragma: no cover - compiled
    """Each set's coordinate sums (k x d) and count, its points added in point order."""
    d, n = points_t.shape
    sums = np.zeros((k, d))
    counts = np.zeros(k, np.int64)
    for i in range(n):
        label = labels[i]
        counts[label] += 1
        for a in range(d):
            sums[label, a] += points_t[a, i]
    return sums, counts


@njit(cache=True, nogil=True)
def relabel(points_t, centers, labels, sums, counts):  # pragma: no cover - compiled
    """Give every point its nearest of ``centers``, in place: ``labels``, and the sums and
    counts those labels had, change by the points that changed set. Returns how many did."""
    n = points_t.shape[1]
    nearest = np.empty(n, labels.dtype)
    nearest_into(points_t, centers, nearest, np.empty(n))
    changed = 0
    for i in range(n):
        new, old = nearest[i], labels[i]
        if new != old:
            changed += 1
            labels[i] = new
            _move(points_t, i, new, old, sums, counts)
    return changed


@njit(cache=True, nogil=True)
def _move(points_t, i, new, old, sums, counts):  # pragma: no cover - compiled
    """Point i leaves set ``old`` for ``new``: the sets' sums and counts follow."""
    counts[new] += 1
    counts[old] -= 1
    for a in range(points_t.shape[0]):
        sums[new, a] += points_t[a, i]
        sums[old, a] -= points_t[a, i]


@njit(cache=True, nogil=True)
def lloyd_run(points_t, start, max_iter):  # pragma: no cover - compiled
    """Lloyd's iterations from ``start`` until no label changes (or ``max_iter``): the
    labels and the centres they were last assigned to. An empty set keeps its centre."""
    d, n = points_t.shape
    k = start.shape[0]
    centers = start.copy()
    labels = np.empty(n, np.intp)
    nearest = np.empty(n, np.intp)
    best = np.empty(n)
    nearest_into(points_t, centers, labels, best)
    for _ in range(max_iter):
        sums, counts = label_sums(points_t, labels, k)
        for j in range(k):
            if counts[j] > 0:
                for a in range(d):
                    centers[j, a] = sums[j, a] / counts[j]
        nearest_into(points_t, centers, nearest, best)
        if (nearest == labels).all():
            break
        labels[:] = nearest
    return labels, centers


@njit(cache=True, nogil=True)
def _two_nearest(points_t, centers, i):  # pragma: no cover - compiled
    """Point i's nearest centre and the distances (not squared) to it and the next."""
    best, second, label = np.inf, np.inf, 0
    for j in range(centers.shape[0]):
        distance = 0.0
        for a in range(points_t.shape[0]):
            gap = points_t[a, i] - centers[j, a]
            distance += gap * gap
        if distance < best:
            best, second, label = distance, best, j
        elif distance < second:
            second = distance
    return label, np.sqrt(best), np.sqrt(second)


@njit(cache=True, nogil=True)
def lloyd_bounded(points_t, start, max_iter, slack):  # pragma: no cover - compiled
    """Lloyd's iterations from ``start`` until no label changes (or ``max_iter``), each
    step searching only the points whose nearest centre the centres' moves could change
    (Hamerly, "Making k-means even faster", SDM 2010): a point keeps, with its label, an
    upper bound on the distance to its centre and a lower bound on the distance to any
    other; a centre's move widens both, and while the upper one stays below the lower (or
    below half the distance to the nearest other centre), the label stands. ``slack``
    covers the rounding of the bounds. Returns the labels, the centres they were assigned
    to, and each set's sums and count (changed by the points that changed set)."""
    d, n = points_t.shape
    k = start.shape[0]
    centers = start.copy()
    labels = np.empty(n, np.intp)
    upper = np.empty(n)
    lower = np.empty(n)
    for i in range(n):
        labels[i], upper[i], lower[i] = _two_nearest(points_t, centers, i)
    sums, counts = label_sums(points_t, labels, k)
    moved = np.empty(k)
    half_gap = np.empty(k)
    for _ in range(max_iter):
        for j in range(k):
            shift = 0.0
            for a in range(d):
                mean = sums[j, a] / counts[j] if counts[j] > 0 else centers[j, a]
                shift += (mean - centers[j, a]) ** 2
                centers[j, a] = mean
            moved[j] = np.sqrt(shift)
        for j in range(k):
            nearest_other = np.inf
            for other in range(k):
                if other != j:
                    gap = 0.0
                    for a in range(d):
                        gap += (centers[j, a] - centers[other, a]) ** 2
                    nearest_other = min(nearest_other, gap)
            half_gap[j] = 0.5 * np.sqrt(nearest_other)
        farthest = moved.max()
        changed = 0
        for i in range(n):
            old = labels[i]
            upper[i] += moved[old]
            lower[i] -= farthest
            bound = max(lower[i], half_gap[old])
            if upper[i] + slack < bound:
                continue
            distance = 0.0
            for a in range(d):
                distance += (points_t[a, i] - centers[old, a]) ** 2
            upper[i] = np.sqrt(distance)
            if upper[i] + slack < bound:
                continue
            new, upper[i], lower[i] = _two_nearest(points_t, centers, i)
            if new != old:
                changed += 1
                labels[i] = new
                _move(points_t, i, new, old, sums, counts)
        if changed == 0:
            break
    return labels, centers, sums, counts


def warm_up() -> None:
    """Compile (or load from the cache) every pass for the argument types the clustering
    gives them, so that a service's first update does not wait for the compiler (a few
    seconds the first time on a machine, a fraction of a second after)."""
    points_t = np.zeros((1, 2))
    centers = np.array([[0.0], [1.0]])
    labels = np.zeros(2, np.intp)
    nearest_into(points_t, centers, labels, np.empty(2))
    sums, counts = label_sums(points_t, labels, 2)
    relabel(points_t, centers, labels, sums, counts)
    lloyd_run(points_t, centers, 1)
    lloyd_bounded(points_t, centers, 1, 1e-9)
