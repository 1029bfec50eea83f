"""Coherent sets of a crowd: the protocol that feeds pedestrian tracks to the estimator.

Pure functions and small state objects, no zenoh: ``swarm crowd`` (estimator.crowd_cli)
runs them on a recorded sequence, ``swarm crowd-live`` (estimator.services.crowd_live) on
observations arriving over zenoh, and both give the same sets for the same data.

The problem. The paper runs its pedestrian case on "116 pedestrians over 51 time steps"
of the ETH/BIWI hotel sequence (polynomial kernel of degree 2, 3 sets on 3
eigenvectors). The sequence is annotated every 0.4 s, and no window of 51 such steps holds
more than 38 distinct pedestrians: people cross the scene in about 6 s, so any window long
enough to hold 116 of them has each one present for a small part of it. The estimator
(:class:`~estimator.online.OnlineCoherentSets`) tracks a fixed set of particles, all seen
in its reference snapshot, and takes a NaN row for a particle not seen later.

The protocol (every choice is a :class:`CrowdSettings` field):

1. **Time steps are bins.** A protocol step is a bin of ``stride`` annotation steps
   (``bin_seconds = stride * dt``); bin k holds the times [k B, (k+1) B) from the
   sequence's first frame. A pedestrian's position in a bin is the mean of its
   observations there (``aggregate="mean"``), so everyone seen in the window is kept and
   a walker's 0.4 s jitter is averaged; ``aggregate="sample"`` keeps only the observation
   at the bin's first instant (plain sub-sampling, for comparison: most pedestrians are
   then seen in one step only). ``stride = 12`` (4.8 s) is the integer whose 51-step window
   from the start of hotel holds the paper's count most closely: 118 pedestrians (11
   gives 112, 13 gives 121; ``swarm crowd --stride N``). The paper's window is most
   likely the start of the sequence, sampled every 4.6 s or so.
2. **Outside its track a pedestrian is held** (``fill="hold"``, the default): before its
   first observation in the window it stands at its first position (it is about to come
   in there), after its last one at its last position (it left there), so every snapshot
   holds every tracked pedestrian. The alternative is the estimator's own missing data
   (``fill="missing"``: a NaN row, "says nothing at that step"). That convention keeps
   each snapshot's full weight while a pedestrian counts only in the snapshots that see
   it, so the dominant eigenfunctions favour whoever is seen longest; in a crowd those
   are the people waiting, seen many times longer than those walking through. Measured
   on a synthetic street with three obvious streams (tests/crowd/test_crowd_protocol.py):
   when the standing people stay twice as long as the walkers, missing data gives an ARI
   of 0.44 and hold 1.0; with equal presence both give 1.0. Hold adds no place that
   pedestrian was not seen at: only its own entry and exit points, at other times.
3. **The reference is each pedestrian's first position in the window.** The estimator
   needs every tracked pedestrian at the reference time, and most of them are not there
   yet at the window's first step. Extrapolating them backwards would put them outside
   the scene, where nobody saw them; their first observed position is the earliest fact
   about them. The coherent sets are therefore sets of *places where people appear*,
   grouped by where they go next: ``predict`` at a point answers "someone who appears
   here belongs to which set".
4. **Coordinates are metres, centred** (``centre_coordinates``) on the mean of the
   reference positions; the Gram matrices are not centred (``centre_gram=False``, the
   paper's formula). The kernel (x.y + coef0)^degree is not translation invariant, but
   the span of the degree-2 polynomials is, and with a small regulariser the operator
   depends on that span only: on hotel ``swarm crowd --no-centre-coordinates`` gives the
   same sets (its JSON's eigenvalues within 2e-3 of the default run's). Centring keeps
   the Gram matrices better conditioned (hotel's origin is 10 m from one end of the
   scene). Uncentred, the constant function lies in the span, and with every pedestrian
   in every snapshot (hold) it is an eigenfunction with rho^2 ~ 1: 3 sets on 3
   eigenvectors are 3 sets on the 2 others.
5. **Every bin is a snapshot**; with ``fill="missing"`` a bin nobody was annotated in is
   skipped (the estimator refuses a snapshot that sees nobody). The solver is the
   estimator's default, Nystrom: a degree-2 polynomial kernel in 2-D has a 6-dimensional
   feature space, so with at least 6 landmarks it is the exact operator (tested against
   ``solver="exact"``).

Online over a whole sequence (:class:`CrowdMonitor`): after every bin the estimate is
recomputed on the last ``window`` bins (the tracked pedestrians are those seen in them,
the reference their first positions there), with the estimator's exponential ``decay``
within the window (1.0 = the plain time average). The window is the forgetting: a
pedestrian gone for ``window`` bins is dropped. Set numbers follow from one estimate to
the next (Hungarian match on the pedestrians both share).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .checks import non_negative_number, positive_int, positive_number
from .clustering import label_mapping
from .online import OnlineCoherentSets
from .solvers import SOLVERS

AGGREGATES = ("mean", "sample")
FILLS = ("missing", "hold")
_BIN_EPS = 1e-9  # a time on a bin edge belongs to the later bin despite rounding


@dataclass(frozen=True)
class CrowdSettings:
    """Every parameter of the crowd protocol (see the module docstring)."""

    # Protocol steps.
    steps: int = 51
    stride: int = 12
    start: int = 0
    aggregate: str = "mean"
    fill: str = "hold"
    min_seen: int = 1
    # Estimator.
    n_sets: int = 3
    n_eigenvectors: int = 3
    degree: int = 2
    coef0: float = 1.0
    eps: float = 1e-3
    scale_eps: bool = True
    centre_gram: bool = False
    centre_coordinates: bool = True
    solver: str = "nystrom"
    n_features: int = 100
    n_init: int = 10
    seed: int = 0
    # Online: forgetting.
    window: int = 51
    decay: float = 1.0
    # Regions and kinds (estimator.regions).
    wait_speed: float = 0.3
    edge: float = 1.0
    majority: float = 0.5
    # Group agreement.
    chance_draws: int = 2000

    def __post_init__(self) -> None:
        for name in (
            "steps",
            "stride",
            "min_seen",
            "n_sets",
            "n_eigenvectors",
            "degree",
            "n_features",
            "n_init",
            "window",
            "chance_draws",
        ):
            positive_int(name, getattr(self, name))
        if not isinstance(self.start, int) or isinstance(self.start, bool) or self.start < 0:
            raise ValueError(f"start must be a non-negative integer, got {self.start!r}")
        if self.aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {AGGREGATES}, got {self.aggregate!r}")
        if self.fill not in FILLS:
            raise ValueError(f"fill must be one of {FILLS}, got {self.fill!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.n_eigenvectors > self.n_features:
            raise ValueError(
                f"n_eigenvectors ({self.n_eigenvectors}) exceeds n_features ({self.n_features})"
            )
        non_negative_number("coef0", self.coef0)
        positive_number("eps", self.eps)
        non_negative_number("wait_speed", self.wait_speed)
        non_negative_number("edge", self.edge)
        if not (0.0 < self.decay <= 1.0):
            raise ValueError(f"decay must be in (0, 1], got {self.decay!r}")
        if not (0.0 < self.majority <= 1.0):
            raise ValueError(f"majority must be in (0, 1], got {self.majority!r}")

    def bin_seconds(self, dt: float) -> float:
        return self.stride * dt

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def estimator(self) -> OnlineCoherentSets:
        """The estimator of one window (a fresh one each time)."""
        return OnlineCoherentSets(
            n_sets=self.n_sets,
            n_eigenvectors=self.n_eigenvectors,
            kernel="polynomial",
            degree=self.degree,
            coef0=self.coef0,
            eps=self.eps,
            scale_eps=self.scale_eps,
            centre=self.centre_gram,
            decay=self.decay,
            solver=self.solver,
            n_features=self.n_features,
            n_init=self.n_init,
            random_state=self.seed,
        )


# --------------------------------------------------------------------------------------
# Binning: observations in, one position per pedestrian per protocol step out.


def bin_of(t: float, bin_seconds: float) -> int:
    """The protocol step (bin) of time ``t``: floor(t / bin_seconds), edges to the later bin."""
    return math.floor(t / bin_seconds + _BIN_EPS)


@dataclass
class _Track:
    """What one bin knows of one pedestrian."""

    total: np.ndarray  # sum of positions
    count: int
    first_t: float
    first: np.ndarray
    last_t: float
    last: np.ndarray


@dataclass(frozen=True, eq=False)
class CrowdWindow:
    """Consecutive bins of observations: ``positions[k, j]`` is pedestrian ``ids[j]`` in
    bin ``bins[k]`` (NaN where not seen). ``first_*`` / ``last_*`` are each pedestrian's
    first and last raw observation in the window (time, position) and ``n_observations``
    how many raw observations it has; ``bin_seconds`` the bin length."""

    bins: np.ndarray  # (T,) int
    bin_seconds: float
    ids: np.ndarray  # (n,) int64, sorted
    positions: np.ndarray  # (T, n, 2)
    first_t: np.ndarray
    first: np.ndarray  # (n, 2)
    last_t: np.ndarray
    last: np.ndarray  # (n, 2)
    n_observations: np.ndarray  # (n,)

    @property
    def n_steps(self) -> int:
        return int(self.bins.size)

    @property
    def start_t(self) -> float:
        return float(self.bins[0] * self.bin_seconds) if self.bins.size else 0.0

    @property
    def end_t(self) -> float:
        return float((self.bins[-1] + 1) * self.bin_seconds) if self.bins.size else 0.0

    @property
    def seen(self) -> np.ndarray:
        """(T, n) bool: pedestrian j seen in bin k."""
        return np.isfinite(self.positions[..., 0])

    def select(self, keep: np.ndarray) -> CrowdWindow:
        """The same window with only the pedestrians ``keep`` (bool mask or indices)."""
        return dataclasses.replace(
            self,
            ids=self.ids[keep],
            positions=self.positions[:, keep],
            first_t=self.first_t[keep],
            first=self.first[keep],
            last_t=self.last_t[keep],
            last=self.last[keep],
            n_observations=self.n_observations[keep],
        )


class BinAccumulator:
    """Observations ``(t, ids, positions)`` in, closed bins kept for the last ``window`` bins.

    A bin closes when an observation of a later bin arrives (or on :meth:`flush`); an
    observation for a closed bin is late and refused (``add`` returns False, ``late``
    counts them). Observations within the open bin may come in any order; one pedestrian
    seen twice at one time (two observers) counts twice in its mean. ``aggregate="sample"``
    keeps only observations within ``sample_tolerance`` seconds of the bin's start.
    """

    def __init__(
        self,
        bin_seconds: float,
        window: int,
        *,
        aggregate: str = "mean",
        sample_tolerance: float = 0.0,
    ):
        positive_number("bin_seconds", bin_seconds)
        positive_int("window", window)
        if aggregate not in AGGREGATES:
            raise ValueError(f"aggregate must be one of {AGGREGATES}, got {aggregate!r}")
        self.bin_seconds = float(bin_seconds)
        self.window = window
        self.aggregate = aggregate
        self.sample_tolerance = float(sample_tolerance)
        self.closed: deque[tuple[int, dict[int, _Track]]] = deque()
        self.open_bin: int | None = None
        self.open: dict[int, _Track] = {}
        self.late = 0
        self.observations = 0
        self.last_closed: int | None = None

    def add(self, t: float, ids, positions) -> list[int]:
        """Absorb one observation batch; the bins it closed (possibly none). A late batch
        (for a bin already closed) is refused: returns [] and counts it in ``late``."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        positions = np.asarray(positions, dtype=float).reshape(-1, 2)
        if ids.size != positions.shape[0]:
            raise ValueError(f"{ids.size} ids for {positions.shape[0]} positions")
        if not (math.isfinite(t) and np.isfinite(positions).all()):
            raise ValueError("time and positions must be finite")
        k = bin_of(t, self.bin_seconds)
        if self.last_closed is not None and k <= self.last_closed:
            self.late += 1
            return []
        closed: list[int] = []
        if self.open_bin is not None and k > self.open_bin:
            closed = self._close()
        if self.open_bin is None:
            self.open_bin = k
        if self.aggregate == "sample" and t - k * self.bin_seconds > self.sample_tolerance:
            return closed
        self.observations += 1
        for pid, xy in zip(ids.tolist(), positions, strict=True):
            track = self.open.get(pid)
            if track is None:
                self.open[pid] = _Track(xy.copy(), 1, t, xy.copy(), t, xy.copy())
                continue
            track.total += xy
            track.count += 1
            if t < track.first_t:
                track.first_t, track.first = t, xy.copy()
            if t >= track.last_t:
                track.last_t, track.last = t, xy.copy()
        return closed

    def flush(self) -> list[int]:
        """Close the open bin (end of data); the bins closed."""
        return self._close() if self.open_bin is not None else []

    def _close(self) -> list[int]:
        assert self.open_bin is not None
        k = self.open_bin
        self.closed.append((k, self.open))
        self.last_closed = k
        self.open_bin, self.open = None, {}
        while self.closed and self.closed[0][0] <= k - self.window:
            self.closed.popleft()
        return [k]

    def current_window(self) -> CrowdWindow:
        """The closed bins of the last ``window`` bins (empty bins included as NaN rows)."""
        if not self.closed:
            raise ValueError("no closed bin yet")
        last = self.closed[-1][0]
        first = max(self.closed[0][0], last - self.window + 1)
        return window_from_bins([b for b in self.closed if b[0] >= first], self.bin_seconds)


def window_from_bins(bins: list[tuple[int, dict[int, _Track]]], bin_seconds: float) -> CrowdWindow:
    """Arrays of consecutive bins (gaps in the bin numbers become empty steps)."""
    first_bin, last_bin = bins[0][0], bins[-1][0]
    numbers = np.arange(first_bin, last_bin + 1)
    ids = np.array(sorted({pid for _, tracks in bins for pid in tracks}), dtype=np.int64)
    column = {pid: j for j, pid in enumerate(ids.tolist())}
    n, T = ids.size, numbers.size
    positions = np.full((T, n, 2), np.nan)
    first_t, last_t = np.full(n, np.inf), np.full(n, -np.inf)
    first, last = np.full((n, 2), np.nan), np.full((n, 2), np.nan)
    counts = np.zeros(n, dtype=np.int64)
    for k, tracks in bins:
        row = k - first_bin
        for pid, track in tracks.items():
            j = column[pid]
            positions[row, j] = track.total / track.count
            counts[j] += track.count
            if track.first_t < first_t[j]:
                first_t[j], first[j] = track.first_t, track.first
            if track.last_t >= last_t[j]:
                last_t[j], last[j] = track.last_t, track.last
    return CrowdWindow(numbers, bin_seconds, ids, positions, first_t, first, last_t, last, counts)


def sequence_window(sequence, settings: CrowdSettings) -> CrowdWindow:
    """The protocol's single window of a :class:`swarm.wire.pedestrians.PedestrianSequence`:
    ``settings.steps`` bins of ``settings.stride`` annotation steps from annotation step
    ``settings.start``."""
    if settings.start % settings.stride:
        raise ValueError(
            f"start ({settings.start}) must be a multiple of stride ({settings.stride}), "
            "so that the window's bins are the sequence's bins"
        )
    bin_seconds = settings.bin_seconds(sequence.dt)
    first = settings.start // settings.stride
    acc = BinAccumulator(
        bin_seconds,
        settings.steps,
        aggregate=settings.aggregate,
        sample_tolerance=0.5 * sequence.dt,
    )
    lo, hi = first * bin_seconds, (first + settings.steps) * bin_seconds
    for t, ids, positions in frames_of(sequence):
        if t < lo - _BIN_EPS * bin_seconds:
            continue
        if bin_of(t, bin_seconds) >= first + settings.steps:
            break
        acc.add(t, ids, positions)
    acc.flush()
    if not acc.closed:
        raise ValueError(f"no pedestrian in the window [{lo:g} s, {hi:g} s)")
    window = acc.current_window()
    # A window that starts or ends with empty bins still spans all its steps.
    return _pad_window(window, int(first), settings.steps)


def _pad_window(window: CrowdWindow, first_bin: int, steps: int) -> CrowdWindow:
    numbers = np.arange(first_bin, first_bin + steps)
    positions = np.full((steps, window.ids.size, 2), np.nan)
    offset = int(window.bins[0]) - first_bin
    positions[offset : offset + window.n_steps] = window.positions
    return dataclasses.replace(window, bins=numbers, positions=positions)


def frames_of(sequence):
    """``(t, ids, positions)`` of each annotated frame of a sequence, in time order."""
    for _, rows in sequence.frame_rows():
        yield float(sequence.times[rows[0]]), sequence.ids[rows], sequence.positions[rows]


# --------------------------------------------------------------------------------------
# One window's coherent sets.


@dataclass(frozen=True, eq=False)
class CrowdFit:
    """The coherent sets of one window: ``labels[j]`` is the set of pedestrian ``ids[j]``;
    ``reference`` their first positions in the window (metres), ``centre`` the origin the
    estimator saw, ``n_snapshots`` the bins absorbed."""

    window: CrowdWindow
    ids: np.ndarray
    labels: np.ndarray
    eigenvalues: np.ndarray
    reference: np.ndarray
    centre: np.ndarray
    n_snapshots: int
    estimator: OnlineCoherentSets = field(repr=False)

    @property
    def n_pedestrians(self) -> int:
        return int(self.ids.size)

    def members(self, label: int) -> np.ndarray:
        return self.ids[self.labels == label]

    def predict(self, points) -> np.ndarray:
        """The set of someone who appears at ``points`` (metres) in this window."""
        return self.estimator.predict(np.asarray(points, dtype=float) - self.centre)


def first_positions(positions: np.ndarray) -> np.ndarray:
    """Each column's first finite row: (T, n, 2) -> (n, 2); every column must have one."""
    seen = np.isfinite(positions[..., 0])
    if not seen.any(axis=0).all():
        raise ValueError("a pedestrian is never seen in the window")
    first = seen.argmax(axis=0)
    return positions[first, np.arange(positions.shape[1])]


def hold_filled(positions: np.ndarray) -> np.ndarray:
    """Each track padded with its first position before it and its last after it (and a
    gap inside held at the last position before it)."""
    out = positions.copy()
    T = out.shape[0]
    for k in range(1, T):  # forward: hold the last seen position
        missing = np.isnan(out[k, :, 0])
        out[k, missing] = out[k - 1, missing]
    for k in range(T - 2, -1, -1):  # backward: before the first sighting, the first position
        missing = np.isnan(out[k, :, 0])
        out[k, missing] = out[k + 1, missing]
    return out


def fit_window(
    window: CrowdWindow, settings: CrowdSettings, previous: CrowdFit | None = None
) -> CrowdFit | None:
    """The coherent sets of ``window`` (None when it tracks fewer pedestrians than sets).

    With ``previous``, set numbers are matched to it on the pedestrians both hold.
    """
    seen = window.seen
    keep = seen.sum(axis=0) >= settings.min_seen
    if keep.sum() < max(settings.n_sets, settings.n_eigenvectors):
        return None
    window = window.select(keep)
    positions = window.positions
    reference = first_positions(positions)
    if settings.fill == "hold":
        positions = hold_filled(positions)
    centre = reference.mean(axis=0) if settings.centre_coordinates else np.zeros(2)
    est = settings.estimator()
    est.partial_fit(reference - centre)
    used = 0
    for snapshot in positions:
        if np.isfinite(snapshot[:, 0]).any():
            est.partial_fit(snapshot - centre)
            used += 1
    if used == 0:
        return None
    labels = np.asarray(est.labels_, dtype=np.int64)
    if previous is not None:
        labels = matched_labels(window.ids, labels, previous.ids, previous.labels, settings.n_sets)
    return CrowdFit(
        window=window,
        ids=window.ids,
        labels=labels,
        eigenvalues=np.asarray(est.eigenvalues_, dtype=float),
        reference=reference,
        centre=centre,
        n_snapshots=used,
        estimator=est,
    )


def matched_labels(
    ids: np.ndarray, labels: np.ndarray, prev_ids: np.ndarray, prev_labels: np.ndarray, n_sets: int
) -> np.ndarray:
    """``labels`` renumbered so that each set takes the number of the previous set it shares
    most pedestrians with (one-to-one, Hungarian); without shared pedestrians, unchanged."""
    common, here, there = np.intersect1d(ids, prev_ids, return_indices=True)
    if common.size == 0:
        return labels
    return label_mapping(labels[here], prev_labels[there], n_sets)[labels]


# --------------------------------------------------------------------------------------
# Validation against groups.txt.


@dataclass(frozen=True)
class GroupAgreement:
    """How many of the annotated groups fall in one coherent set, and what chance gives.

    ``fraction``: of the groups with every member tracked (``considered``), those whose
    members all share a set. ``chance_*``: the same fraction when the same pedestrians are
    dealt at random into sets of the same sizes (a uniform random permutation of the
    labels): ``chance_exact`` its expectation, sum over groups of
    sum_k C(s_k, g) / C(n, g), divided by the number of groups; ``chance_mean`` /
    ``chance_std`` over ``draws`` seeded draws; ``p_value`` the share of draws at least as
    high as ``fraction`` (with the +1 correction). ``skipped``: groups with a member not
    tracked in the window (left out, not counted as failures).
    """

    fraction: float | None
    considered: int
    skipped: int
    chance_exact: float | None
    chance_mean: float | None
    chance_std: float | None
    p_value: float | None
    draws: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def group_agreement(
    ids: np.ndarray,
    labels: np.ndarray,
    groups,
    rng: np.random.Generator,
    draws: int = 2000,
) -> GroupAgreement:
    """Group agreement of ``labels`` (see :class:`GroupAgreement`)."""
    ids = np.asarray(ids)
    labels = np.asarray(labels)
    column = {int(pid): j for j, pid in enumerate(ids.tolist())}
    members = []
    skipped = 0
    for group in groups:
        if len(group) < 2:
            continue
        if all(int(pid) in column for pid in group):
            members.append(np.array([column[int(pid)] for pid in group]))
        else:
            skipped += 1
    if not members:
        return GroupAgreement(None, 0, skipped, None, None, None, None, draws)
    fraction = _together(labels, members)
    sizes = np.bincount(labels)
    n = labels.size
    exact = float(
        np.mean(
            [sum(math.comb(int(s), g.size) for s in sizes) / math.comb(n, g.size) for g in members]
        )
    )
    chance = np.array([_together(rng.permutation(labels), members) for _ in range(draws)])
    p_value = float((1 + np.count_nonzero(chance >= fraction - 1e-12)) / (draws + 1))
    return GroupAgreement(
        fraction=fraction,
        considered=len(members),
        skipped=skipped,
        chance_exact=exact,
        chance_mean=float(chance.mean()),
        chance_std=float(chance.std()),
        p_value=p_value,
        draws=draws,
    )


def _together(labels: np.ndarray, members: list[np.ndarray]) -> float:
    return float(np.mean([np.all(labels[g] == labels[g[0]]) for g in members]))


# --------------------------------------------------------------------------------------
# Online over a whole sequence, with forgetting.


@dataclass(frozen=True, eq=False)
class CrowdEstimate:
    """One online estimate: after bin ``bin`` (its end at ``t``), the sets of the last
    ``window`` bins and their regions (estimator.regions.Region)."""

    bin: int
    t: float
    fit: CrowdFit
    regions: tuple


class CrowdMonitor:
    """The online crowd estimate: observations in, an estimate per bin on demand.

    ``add`` is cheap (binning); ``estimate`` fits the current window and infers the regions.
    The service calls ``estimate`` once after draining its inbox, so it can fall behind by
    skipping estimates but never loses observations. ``scene`` (the hull of every position
    seen so far) is the boundary the regions' kinds refer to.
    """

    def __init__(self, settings: CrowdSettings, dt: float):
        positive_number("dt", dt)
        self.settings = settings
        self.dt = float(dt)
        self.bins = BinAccumulator(
            settings.bin_seconds(dt),
            settings.window,
            aggregate=settings.aggregate,
            sample_tolerance=0.5 * dt,
        )
        self.scene_points = np.empty((0, 2))
        self._pending = np.empty((0, 2))  # positions of the open bin, not yet in the scene
        self.previous: CrowdFit | None = None
        self.estimates = 0

    def add(self, t: float, ids, positions) -> list[int]:
        """Absorb one batch; the bins it closed. Refused (ValueError) if malformed; a late
        batch is counted in ``bins.late`` and ignored."""
        late = self.bins.late
        closed = self.bins.add(t, ids, positions)
        if self.bins.late != late:
            return closed
        if closed:
            self._merge_pending()
        points = np.asarray(positions, dtype=float).reshape(-1, 2)
        self._pending = scene_hull(np.vstack([self._pending, points]))
        return closed

    def flush(self) -> list[int]:
        closed = self.bins.flush()
        self._merge_pending()
        return closed

    def _merge_pending(self) -> None:
        """The scene grows by a bin's positions when that bin closes, so that an estimate
        depends only on closed bins, however the batches were grouped."""
        if self._pending.size:
            self.scene_points = scene_hull(np.vstack([self.scene_points, self._pending]))
            self._pending = np.empty((0, 2))

    def estimate(self) -> CrowdEstimate | None:
        """The sets and regions of the current window (None before a bin closed or when
        it tracks too few pedestrians)."""
        from .regions import infer_regions

        if not self.bins.closed:
            return None
        window = self.bins.current_window()
        fit = fit_window(window, self.settings, self.previous)
        if fit is None:
            return None
        self.previous = fit
        self.estimates += 1
        regions = infer_regions(fit, self.scene_points, self.settings)
        return CrowdEstimate(int(window.bins[-1]), window.end_t, fit, tuple(regions))


def scene_hull(points: np.ndarray) -> np.ndarray:
    """The vertices of the convex hull of ``points`` (all of them when degenerate): the
    scene's boundary that the regions' kinds refer to."""
    if points.shape[0] < 3:
        return points
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return np.unique(points, axis=0)


def online_estimates(sequence, settings: CrowdSettings) -> list[CrowdEstimate]:
    """The online estimate after every bin of a whole sequence (what the live service would
    publish if it never fell behind)."""
    monitor = CrowdMonitor(settings, sequence.dt)
    out: list[CrowdEstimate] = []
    for t, ids, positions in frames_of(sequence):
        if monitor.add(t, ids, positions):
            estimate = monitor.estimate()
            if estimate is not None:
                out.append(estimate)
    if monitor.flush():
        estimate = monitor.estimate()
        if estimate is not None:
            out.append(estimate)
    return out
