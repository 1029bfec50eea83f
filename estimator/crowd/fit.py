"""One window's coherent sets: the reference (each pedestrian's first position), the hold
fill, the estimator run over the window's bins, and set numbers matched to the last fit."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimator.clustering import label_mapping
from estimator.crowd.binning import CrowdWindow
from estimator.crowd.settings import CrowdSettings
from estimator.online import OnlineCoherentSets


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
