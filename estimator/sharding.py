"""Sharded fusion: the Nystrom solver's work split over shards that own parts of the particles.

With landmarks shared by every shard, everything the eigenproblem needs is a sum over
particles of m x m (or m-long) products, so a shard that holds some of the particles
sends those partial sums and a reducer adds them, solves, and sends back the
eigenfunction coefficients; each shard then evaluates the eigenfunctions at its own
particles and k-means runs as a distributed Lloyd iteration (per-set sums and counts,
reduced the same way) through the one clustering code path the single fuser uses
(estimator.clustering.cluster_points). What is not a plain sum is done at the reducer
after the sums are added: the Cholesky factor and inverse of each snapshot's m x m Gram
matrix, the centring corrections, the landmark map's eigendecomposition, k-means++ on the
subsample. docs/sharding.md.

One update, as the reducer drives it (``Reducer.update``): each shard's observed landmark
candidates -> the snapshot's landmarks and their map -> each shard's ``SnapshotSums`` ->
the term, the running mean, the eigenpairs -> each shard's ``Moments`` of its
eigenfunction values -> the value scale -> Lloyd rounds of ``Assignment`` sums -> the set
numbers -> each shard's labels. A shard is anything with ``Shard``'s methods: the object
itself in one process, a proxy over zenoh in the service.

Pure: no I/O, no clocks; seeded Generators only (the reducer's, drawn as the single
estimator draws them, so the same seed gives the same landmarks and k-means numbers).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import reduce
from operator import add
from typing import Any, Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from .accumulator import RunningMean
from .clustering import Assignment, LocalPoints, cluster_points
from .kernels import Kernel
from .online import OnlineCoherentSets, observed_rows, value_moments, value_scale_of
from .solvers import (
    PRECISIONS,
    NystromMap,
    Workspace,
    _regulariser,
    dominant_pencil,
    feature_products,
    term_of,
)

SPLITS = ("id", "region")
"""How particles are given to shards: by id modulo the shard count, or by strips of the
reference positions' first coordinate (equal counts)."""


def split(ids: np.ndarray, reference: np.ndarray, n_shards: int, how: str = "id") -> np.ndarray:
    """The shard (0 .. n_shards - 1) of each particle."""
    if n_shards < 1:
        raise ValueError(f"n_shards must be positive, got {n_shards}")
    if how == "id":
        return np.asarray(ids, dtype=np.int64) % n_shards
    if how == "region":
        order = np.argsort(reference[:, 0], kind="stable")
        shard = np.empty(order.size, dtype=np.int64)
        shard[order] = np.arange(order.size) * n_shards // max(order.size, 1)
        return shard
    raise ValueError(f"unknown split {how!r}; expected one of {', '.join(SPLITS)}")


def landmark_order(seed: int, n: int) -> np.ndarray:
    """The order landmarks are drawn in, as OnlineCoherentSets(random_state=seed) draws it
    for n particles (its first spawned stream; k-means has the second)."""
    rng_landmarks, _ = np.random.default_rng(seed).spawn(2)
    order: np.ndarray = rng_landmarks.permutation(n)
    return order


# ---------------------------------------------------------------------- messages


@dataclass(frozen=True)
class Candidates:
    """A shard's observed landmark candidates in one snapshot: the (at most m) observed
    particles it owns that come first in the landmark order, and how many it observed."""

    ranks: np.ndarray  # places in the landmark order, ascending
    positions: np.ndarray  # (len(ranks), d)
    n_observed: int


@dataclass(frozen=True)
class Landmarks:
    """The snapshot's landmarks and the map's projection (m x r): phi(x) = k(x, Z) R."""

    positions: np.ndarray
    projection: np.ndarray


@dataclass(frozen=True)
class ReferenceSums:
    """Sums over a shard's particles of the reference features phi_X: count, sum, phi^T phi."""

    count: int
    total: np.ndarray
    gram: np.ndarray

    def __add__(self, other: ReferenceSums) -> ReferenceSums:
        return ReferenceSums(
            self.count + other.count, self.total + other.total, self.gram + other.gram
        )


@dataclass(frozen=True)
class SnapshotSums:
    """Sums over a shard's observed particles of one snapshot: count, Phi_X^T Phi_Y (r x r_y),
    Phi_Y^T Phi_Y, and the column sums of Phi_X and Phi_Y (used only
    when centring). Phi_X is centred on the reference mean, Phi_Y not centred."""

    count: int
    cross: np.ndarray
    gram: np.ndarray
    sum_x: np.ndarray
    sum_y: np.ndarray

    def __add__(self, other: SnapshotSums) -> SnapshotSums:
        return SnapshotSums(
            self.count + other.count,
            self.cross + other.cross,
            self.gram + other.gram,
            self.sum_x + other.sum_x,
            self.sum_y + other.sum_y,
        )


@dataclass(frozen=True)
class Moments:
    """Per eigenfunction over a shard's particles: the sum of squares, the value of largest
    magnitude and the global index of the first particle holding it."""

    count: int
    sum_squares: np.ndarray
    peak: np.ndarray
    peak_index: np.ndarray

    def __add__(self, other: Moments) -> Moments:
        mine, theirs = np.abs(self.peak), np.abs(other.peak)
        take = (theirs > mine) | ((theirs == mine) & (other.peak_index < self.peak_index))
        return Moments(
            self.count + other.count,
            self.sum_squares + other.sum_squares,
            np.where(take, other.peak, self.peak),
            np.where(take, other.peak_index, self.peak_index),
        )


@dataclass(frozen=True)
class Rows:
    """Eigenfunction values of the requested particles a shard owns: where they sit in the
    request and their values."""

    where: np.ndarray
    values: np.ndarray


# ---------------------------------------------------------------------- the shard


class ShardLike(Protocol):
    """What the reducer asks of a shard (a ``Shard`` or a proxy to one)."""

    def candidates(self) -> Candidates: ...
    def reference_sums(self, landmarks: Landmarks) -> ReferenceSums: ...
    def centre(self, mean: np.ndarray) -> None: ...
    def snapshot_sums(self, landmarks: Landmarks) -> SnapshotSums: ...
    def moments(self, coefficients: np.ndarray) -> Moments: ...
    def scale(self, scale: np.ndarray) -> None: ...
    def rows(self, index: np.ndarray) -> Rows: ...
    def assign(self, centers: np.ndarray, against: np.ndarray | None) -> Assignment: ...
    def previous_sums(self, n_sets: int) -> Assignment: ...
    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray: ...
    def commit(self, found: np.ndarray, mapping: np.ndarray) -> np.ndarray: ...


class Shard:
    """The particles one shard owns (global row indices ``index``, ascending) and what it
    has derived from them. ``observe`` gives it their rows of the current snapshot (NaN
    rows: not observed); the reducer's calls do the rest."""

    def __init__(
        self,
        index: np.ndarray,
        kernel: Kernel,
        landmark_order: np.ndarray,
        *,
        n_features: int,
        precision: str = "single",
    ):
        index = np.asarray(index, dtype=np.int64)
        if index.ndim != 1 or np.any(np.diff(index) <= 0):
            raise ValueError("a shard's particle indices must be 1-D and strictly ascending")
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}")
        rank = np.empty(landmark_order.size, dtype=np.int64)
        rank[landmark_order] = np.arange(landmark_order.size)
        self.index = index
        self.kernel = kernel
        self.dtype = PRECISIONS[precision]
        self.n_features = int(n_features)
        self._rank = rank[index]
        self._positions: np.ndarray | None = None
        self._observed: np.ndarray | None = None
        self._reference: np.ndarray | None = None
        self._features: np.ndarray | None = None  # reference features, raw then centred
        self._blocks: np.ndarray | None = None  # the same in the snapshot precision
        self._values: np.ndarray | None = None
        self._points: LocalPoints | None = None
        self._workspace = Workspace()  # each snapshot's features, in the same memory
        self.labels: np.ndarray | None = None

    def observe(self, positions: np.ndarray) -> None:
        """This shard's rows of the next snapshot (the first one is the reference)."""
        positions = np.asarray(positions, dtype=float)
        if positions.ndim != 2 or positions.shape[0] != self.index.size:
            raise ValueError(
                f"a shard of {self.index.size} particles got rows of shape {positions.shape}"
            )
        self._positions = positions
        self._observed = observed_rows(positions)
        if self._reference is None:
            if not self._observed.all():
                raise ValueError("every particle must be observed at the reference time")
            self._reference = positions

    def _current(self) -> tuple[np.ndarray, np.ndarray]:
        if self._positions is None or self._observed is None:
            raise ValueError("the shard has observed no snapshot")
        return self._positions, self._observed

    def candidates(self) -> Candidates:
        positions, observed = self._current()
        seen = np.flatnonzero(observed)
        first = seen[np.argsort(self._rank[seen], kind="stable")[: self.n_features]]
        return Candidates(self._rank[first], positions[first], int(seen.size))

    def reference_sums(self, landmarks: Landmarks) -> ReferenceSums:
        if self._reference is None:
            raise ValueError("the shard has no reference")
        feature_map = NystromMap(self.kernel, landmarks.positions, landmarks.projection)
        features = feature_map(self._reference)
        self._features = features
        return ReferenceSums(features.shape[0], features.sum(axis=0), features.T @ features)

    def centre(self, mean: np.ndarray) -> None:
        if self._features is None:
            raise ValueError("the shard has no reference features")
        self._features = self._features - mean
        self._blocks = self._features.astype(self.dtype, copy=False)

    def snapshot_sums(self, landmarks: Landmarks) -> SnapshotSums:
        if self._blocks is None or self._features is None:
            raise ValueError("the shard has no reference features")
        positions, observed = self._current()
        feature_map = NystromMap(self.kernel, landmarks.positions, landmarks.projection)
        r, r_y = self._features.shape[1], landmarks.projection.shape[1]
        if not observed.any():
            zeros = np.zeros
            return SnapshotSums(0, zeros((r, r_y)), zeros((r_y, r_y)), zeros(r), zeros(r_y))
        every = observed.all()
        points = positions if every else positions[observed]
        features_y = feature_map(points, self.dtype, self._workspace)
        blocks = self._blocks if every else self._blocks[observed]
        cross, gram = feature_products(blocks, features_y)
        features_x = self._features if every else self._features[observed]
        return SnapshotSums(
            int(features_y.shape[0]),
            cross,
            gram,
            features_x.sum(axis=0),
            features_y.sum(axis=0, dtype=np.float64),
        )

    def moments(self, coefficients: np.ndarray) -> Moments:
        if self._features is None:
            raise ValueError("the shard has no reference features")
        values = self._features @ coefficients
        self._values = values
        if values.shape[0] == 0:
            k = coefficients.shape[1]
            return Moments(0, np.zeros(k), np.zeros(k), np.full(k, np.iinfo(np.int64).max))
        sum_squares, peak = value_moments(values)
        where = np.abs(values).argmax(axis=0)
        return Moments(values.shape[0], sum_squares, peak, self.index[where])

    def scale(self, scale: np.ndarray) -> None:
        if self._values is None:
            raise ValueError("the shard has no eigenfunction values")
        self._points = LocalPoints(self._values * scale, self.labels)

    def _ready(self) -> LocalPoints:
        if self._points is None:
            raise ValueError("the shard has no scaled eigenfunction values")
        return self._points

    def rows(self, index: np.ndarray) -> Rows:
        points = self._ready()
        where = np.flatnonzero(np.isin(index, self.index))
        local = np.searchsorted(self.index, index[where])
        return Rows(where, points.rows(local))

    def assign(self, centers: np.ndarray, against: np.ndarray | None) -> Assignment:
        return self._ready().assign(centers, against)

    def previous_sums(self, n_sets: int) -> Assignment:
        return self._ready().previous_sums(n_sets)

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        return self._ready().overlap(centers, n_sets)

    def commit(self, found: np.ndarray, mapping: np.ndarray) -> np.ndarray:
        """Label the shard's particles: the set number of their nearest found centre."""
        labels = self._ready().nearest(found)
        self.labels = mapping[labels]
        return self.labels


# ---------------------------------------------------------------------- the reducer

FanOut = Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]]
"""How the reducer asks every shard one question: ``fan_out(ask, shards)`` is the list of
``ask(shard)`` in shard order (``each`` asks one after the other; a service asks them all
at once). The answers are added in shard order either way."""


def each(ask: Callable[[Any], Any], shards: Sequence[Any]) -> list[Any]:
    return [ask(shard) for shard in shards]


class ShardedPoints:
    """The eigenfunction values spread over the shards, as k-means sees a point set: every
    question is asked of each shard and the answers added (in shard order)."""

    def __init__(self, shards: Sequence[ShardLike], n: int, fan_out: FanOut | None = None):
        self.shards = shards
        self._n = n
        self._each = fan_out or each

    @property
    def n(self) -> int:
        return self._n

    def rows(self, index: np.ndarray) -> np.ndarray:
        parts = self._each(lambda shard: shard.rows(index), self.shards)
        out = np.empty((index.size, parts[0].values.shape[1]))
        filled = np.zeros(index.size, dtype=bool)
        for part in parts:
            out[part.where] = part.values
            filled[part.where] = True
        if not filled.all():
            raise ValueError(f"no shard holds {np.count_nonzero(~filled)} of the rows asked")
        return out

    def assign(self, centers: np.ndarray, against: np.ndarray | None = None) -> Assignment:
        return reduce(add, self._each(lambda shard: shard.assign(centers, against), self.shards))

    def previous_sums(self, n_sets: int) -> Assignment:
        return reduce(add, self._each(lambda shard: shard.previous_sums(n_sets), self.shards))

    def overlap(self, centers: np.ndarray, n_sets: int) -> np.ndarray:
        return reduce(add, self._each(lambda shard: shard.overlap(centers, n_sets), self.shards))


@dataclass(frozen=True)
class Update:
    """The reducer's result for one snapshot: rho^2 descending, the eigenvectors of the
    pencil (r x k; a shard's eigenfunction values are its features times these, times
    ``scale``), the set centres in scaled eigenfunction space, and each shard's labels."""

    eigenvalues: np.ndarray
    coefficients: np.ndarray
    scale: np.ndarray
    centers: np.ndarray
    labels: list[np.ndarray]
    n_observed: int


class Reducer:
    """Adds the shards' sums, solves, and runs k-means over them, for n particles in d
    dimensions with the parameters (and seed) of an ``OnlineCoherentSets`` with the
    Nystrom solver: the same seed draws the same landmarks and k-means numbers as the
    single estimator."""

    def __init__(
        self, params: OnlineCoherentSets, n: int, n_dims: int, fan_out: FanOut | None = None
    ):
        if params.solver != "nystrom":
            raise ValueError("a sharded fusion needs the nystrom solver")
        if not isinstance(params.n_sets, int):
            raise ValueError(f"a sharded fusion needs a fixed n_sets, got {params.n_sets!r}")
        if type(params.random_state) is not int:
            raise ValueError("a sharded fusion needs an int random_state (shards draw alike)")
        self.params = params
        self.kernel, self.n_eigenvectors = params._check_params(n, n_dims)
        self.n = n
        self.dtype = PRECISIONS[params.precision]
        self.n_features = min(int(params.n_features), n)
        self.landmark_order = landmark_order(params.random_state, n)
        _, self._rng = np.random.default_rng(params.random_state).spawn(2)
        self.accumulator = RunningMean()
        self.n_snapshots = 0
        self._feature_mean: np.ndarray | None = None
        self._gram_features_x: np.ndarray | None = None
        # The reference's landmarks and feature mean: what a restarted shard is given back.
        self.reference: tuple[Landmarks, np.ndarray] | None = None
        self._labelled = False
        self._each: FanOut = fan_out or each

    def shard(self, index: np.ndarray) -> Shard:
        """A shard owning these particles, with this reducer's kernel and landmark order."""
        return Shard(
            index,
            self.kernel,
            self.landmark_order,
            n_features=self.n_features,
            precision=self.params.precision,
        )

    def landmarks(self, candidates: Sequence[Candidates], dtype: type) -> Landmarks:
        """The first m observed particles of the landmark order, over every shard."""
        ranks = np.concatenate([c.ranks for c in candidates])
        positions = np.concatenate([c.positions for c in candidates])
        first = np.argsort(ranks, kind="stable")[: self.n_features]
        chosen = positions[first]
        return Landmarks(chosen, NystromMap.build(self.kernel, chosen, dtype).projection)

    def start(self, shards: Sequence[ShardLike]) -> None:
        """The reference: every shard has observed it."""
        candidates = self._each(lambda shard: shard.candidates(), shards)
        if sum(c.n_observed for c in candidates) != self.n:
            raise ValueError("the shards' reference does not hold every particle")
        landmarks = self.landmarks(candidates, np.float64)
        sums = reduce(add, self._each(lambda shard: shard.reference_sums(landmarks), shards))
        centre = bool(self.params.centre)
        mean = sums.total / sums.count if centre else np.zeros(sums.total.size)
        reg = _regulariser(float(self.params.eps), self.n, bool(self.params.scale_eps))
        gram = sums.gram - sums.count * np.outer(mean, mean) if centre else sums.gram.copy()
        gram[np.diag_indices_from(gram)] += reg
        self._each(lambda shard: shard.centre(mean), shards)
        self._feature_mean, self._gram_features_x = mean, gram
        self.reference = (landmarks, mean)

    def update(self, shards: Sequence[ShardLike]) -> Update:
        """One later snapshot, which every shard has observed. If it fails half-way (a
        shard lost), the reducer is as before it, its random numbers included, so the
        same snapshot can be asked again."""
        if self._gram_features_x is None:
            raise ValueError("the reducer has no reference")
        state = self._rng.bit_generator.state
        try:
            return self._update(shards, self._gram_features_x)
        except BaseException:
            self._rng.bit_generator.state = state
            raise

    def _update(self, shards: Sequence[ShardLike], gram_features_x: np.ndarray) -> Update:
        params = self.params
        candidates = self._each(lambda shard: shard.candidates(), shards)
        n_observed = sum(c.n_observed for c in candidates)
        if n_observed == 0:
            raise ValueError("snapshot observes no particle (every row is NaN)")
        landmarks = self.landmarks(candidates, self.dtype)
        sums = reduce(add, self._each(lambda shard: shard.snapshot_sums(landmarks), shards))
        cross, gram = sums.cross, sums.gram.copy()
        if params.centre:  # sums over (phi_y - mean): corrections of the raw sums
            mean_y = sums.sum_y / sums.count
            cross = cross - np.outer(sums.sum_x, mean_y)
            gram -= sums.count * np.outer(mean_y, mean_y)
        reg = _regulariser(float(params.eps), sums.count, bool(params.scale_eps))
        term = term_of(cross, gram, reg)
        decay = 0.0 if params.operator == "offline" else float(params.decay)
        accumulator = self.accumulator.added(term, decay)
        eigenvalues, vectors = dominant_pencil(
            accumulator.mean, gram_features_x, self.n_eigenvectors
        )
        moments = reduce(add, self._each(lambda shard: shard.moments(vectors), shards))
        scale = value_scale_of(moments.sum_squares, moments.peak, moments.count)
        self._each(lambda shard: shard.scale(scale), shards)
        result = cluster_points(
            ShardedPoints(shards, self.n, self._each),
            int(params.n_sets),
            self._rng,
            has_previous=self._labelled,
            n_init=int(params.n_init),
        )
        labels = self._each(lambda shard: shard.commit(result.found, result.mapping), shards)
        self.accumulator = accumulator
        self.n_snapshots += 1
        self._labelled = True
        return Update(eigenvalues, vectors, scale, result.centers, labels, n_observed)


def fit_sharded(
    params: OnlineCoherentSets, trajectory: np.ndarray, shard_of: np.ndarray
) -> tuple[list[Update], list[np.ndarray]]:
    """Run a reducer and its shards in one process over a trajectory (n_snapshots, n, d),
    particle j owned by shard ``shard_of[j]``: every update, and each shard's particles."""
    trajectory = np.asarray(trajectory, dtype=float)
    n, d = trajectory.shape[1:]
    reducer = Reducer(params, n, d)
    owned = [np.flatnonzero(shard_of == s) for s in range(int(shard_of.max()) + 1)]
    owned = [index for index in owned if index.size]
    shards = [reducer.shard(index) for index in owned]
    updates = []
    with threadpool_limits(params.blas_threads, user_api="blas"):
        for step, snapshot in enumerate(trajectory):
            for shard, index in zip(shards, owned, strict=True):
                shard.observe(snapshot[index])
            if step == 0:
                reducer.start(shards)
            else:
                updates.append(reducer.update(shards))
    return updates, owned


def gather(labels: Sequence[np.ndarray], owned: Sequence[np.ndarray], n: int) -> np.ndarray:
    """Every particle's label from the shards' (``owned[s]``: shard s's particle indices)."""
    out = np.full(n, -1, dtype=np.int64)
    for part, index in zip(labels, owned, strict=True):
        out[index] = part
    return out
