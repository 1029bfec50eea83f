"""Binning: observations in, one position per pedestrian per protocol step (bin) out.

A protocol step is a bin of ``stride`` annotation steps; a pedestrian's position in a bin
is the mean of its observations there (or the bin's first instant with
``aggregate="sample"``); a window is consecutive bins, NaN where a pedestrian was not seen.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from estimator.checks import positive_int, positive_number
from estimator.crowd.settings import AGGREGATES, CrowdSettings

_BIN_EPS = 1e-9  # a time on a bin edge belongs to the later bin despite rounding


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
    """The protocol's single window of a recording (swarm.wire.tracks.Tracks):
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
    for t, ids, positions in sequence.snapshots():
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
