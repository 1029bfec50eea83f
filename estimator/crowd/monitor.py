"""The online crowd estimate with forgetting: after every bin, the sets and regions of the
last ``window`` bins (the window is the forgetting: a pedestrian gone that long is dropped)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError
from tqdm import tqdm

from estimator.checks import positive_number
from estimator.crowd.binning import BinAccumulator
from estimator.crowd.fit import CrowdFit, fit_window
from estimator.crowd.settings import CrowdSettings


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
        from estimator.crowd.regions import infer_regions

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
    # A whole recording takes a while: progress on stderr (off when it is not a terminal).
    steps = tqdm(sequence.snapshots(), desc="online estimate", unit="step", disable=None)
    for t, ids, positions in steps:
        if monitor.add(t, ids, positions):
            estimate = monitor.estimate()
            if estimate is not None:
                out.append(estimate)
    if monitor.flush():
        estimate = monitor.estimate()
        if estimate is not None:
            out.append(estimate)
    return out
